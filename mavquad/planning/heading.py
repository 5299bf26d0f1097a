"""Trajectories whose heading moves: a pattern turned to a start heading, a heading that spins,
a nose that points along the path.  Each wraps another trajectory (`sample(t)` ->
`TrajectorySample`) and changes only what its name says."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mavquad.core.frames import turn_xy_pairs
from mavquad.planning.trajectories import TrajectorySample, ramped_phase


class Turned:
    """`trajectory`'s path turned about the vertical through its start by heading_rad: the
    pattern as seen from a vehicle armed at that heading.  Its yaw is left as it is: a
    `Sequence` adds the heading to every segment's yaw."""

    def __init__(self, trajectory, heading_rad: float):
        self.trajectory, self.heading_rad = trajectory, heading_rad
        self.start_ned = trajectory.sample(np.zeros(1)).pos[0]

    def sample(self, t) -> TrajectorySample:
        s = self.trajectory.sample(t)
        turn = self.heading_rad
        return replace(
            s,
            pos=turn_xy_pairs(s.pos - self.start_ned, (0,), turn) + self.start_ned,
            vel=turn_xy_pairs(s.vel, (0,), turn),
            acc=turn_xy_pairs(s.acc, (0,), turn),
            jerk=turn_xy_pairs(s.jerk, (0,), turn),
        )


def turned_pattern(segments, heading_rad: float) -> list:
    """Pattern segments (`mavquad.planning.trajectories.Segment`) with each path turned to the
    heading, for `mavquad fly --pattern-frame heading`."""
    return [replace(s, trajectory=Turned(s.trajectory, heading_rad)) for s in segments]


class Spinning:
    """`trajectory` with its heading turning a full circle every turn_period_s, the turn rate
    ramped up over ramp_s so that the yaw torque it takes stays small."""

    def __init__(self, trajectory, turn_period_s: float, ramp_s: float = 1.0):
        if not turn_period_s > 0:
            raise ValueError(f"turn_period_s must be > 0, got {turn_period_s}")
        self.trajectory, self.omega, self.ramp_s = trajectory, 2 * math.pi / turn_period_s, ramp_s

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        s = self.trajectory.sample(t)
        phase, rate, *_ = ramped_phase(t, self.omega, self.ramp_s)
        return replace(s, yaw=s.yaw + phase, yaw_rate=s.yaw_rate + rate)


class NoseAlongPath:
    """`trajectory` flown nose first: yaw along the horizontal velocity.  Where the vehicle is at
    rest (speed below min_speed_mps) the direction it is about to move in, its acceleration's
    or else its jerk's, holds the heading, so a start from rest already faces the path."""

    def __init__(self, trajectory, min_speed_mps: float = 0.05):
        self.trajectory, self.min_speed_mps = trajectory, min_speed_mps

    def sample(self, t) -> TrajectorySample:
        s = self.trajectory.sample(t)
        vn, ve, an, ae = s.vel[:, 0], s.vel[:, 1], s.acc[:, 0], s.acc[:, 1]
        speed2 = vn * vn + ve * ve
        moving = speed2 > self.min_speed_mps**2
        direction = s.jerk[:, :2].copy()
        accelerating = np.hypot(an, ae) > 1e-9
        direction[accelerating] = s.acc[accelerating, :2]
        direction[moving] = s.vel[moving, :2]
        defined = np.flatnonzero(np.hypot(direction[:, 0], direction[:, 1]) > 1e-12)
        if not len(defined):
            return s  # it never moves horizontally: the heading stays
        # exactly at rest (all derivatives zero): the nearest sample's direction
        nearest = defined[np.abs(defined[None, :] - np.arange(len(vn))[:, None]).argmin(axis=1)]
        direction = direction[nearest]
        yaw = np.unwrap(np.arctan2(direction[:, 1], direction[:, 0]))
        yaw_rate = np.where(moving, (vn * ae - ve * an) / np.where(moving, speed2, 1.0), 0.0)
        return replace(s, yaw=yaw, yaw_rate=yaw_rate)
