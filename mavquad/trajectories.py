"""Reference trajectories: position and its first three derivatives, and yaw, over time (NED).

Every trajectory answers `sample(t)` for an array of times with a `TrajectorySample`; the
flatness module turns that into attitude, rate, thrust and torque references.  Built-ins:
hover, step (shaped to what the vehicle can fly), line, helix, figure-eight, and waypoints
from a file.  Positions given "in the paper's frame" go through `frames.paper_to_ned`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class TrajectorySample:
    """Arrays over K times: pos, vel, acc, jerk (K, 3) in NED; yaw, yaw_rate (K,)."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray


def _still(t: np.ndarray, pos: np.ndarray, yaw: float = 0.0) -> TrajectorySample:
    k = len(t)
    zeros = np.zeros((k, 3))
    return TrajectorySample(
        np.tile(pos, (k, 1)), zeros, zeros.copy(), zeros.copy(), np.full(k, yaw), np.zeros(k)
    )


def smoothstep7(tau: np.ndarray) -> tuple[np.ndarray, ...]:
    """s(τ) = 35τ⁴ - 84τ⁵ + 70τ⁶ - 20τ⁷ and its first three derivatives, τ clipped to [0, 1].

    The lowest-order polynomial that starts and ends with zero velocity, acceleration and jerk,
    so the attitude and rate references it implies are continuous.
    """
    tau = np.clip(tau, 0.0, 1.0)
    s = tau**4 * (35 - 84 * tau + 70 * tau**2 - 20 * tau**3)
    ds = 140 * tau**3 * (1 - tau) ** 3
    dds = 420 * tau**2 * (1 - tau) ** 2 * (1 - 2 * tau)
    ddds = 840 * tau * (1 - tau) * (5 * tau**2 - 5 * tau + 1)
    return s, ds, dds, ddds


class SCurveProfile:
    """Rest-to-rest profile on τ ∈ [0, 1] with acceleration plateaus: a smoothed bang-bang.

    The acceleration rises to +A, switches to -A around the middle and returns to 0, each
    transition a `smoothstep7` over `transition` (a share of the duration, ≤ 0.25), so jerk
    and snap stay continuous.  Closer to time-optimal than one polynomial: for the same peak
    acceleration it arrives sooner.  Position and velocity are integrated once on a fine table.
    """

    def __init__(self, transition: float = 0.2, table_points: int = 20001):
        if not 0.0 < transition <= 0.25:
            raise ValueError(f"transition must be in (0, 0.25], got {transition}")
        self.transition = transition
        tau = np.linspace(0.0, 1.0, table_points)
        acc, _ = self._acceleration(tau)
        step = np.diff(tau)
        vel = np.concatenate([[0.0], np.cumsum(0.5 * (acc[1:] + acc[:-1]) * step)])
        pos = np.concatenate([[0.0], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * step)])
        self._scale = 1.0 / pos[-1]
        self._tau, self._vel, self._pos = tau, vel * self._scale, pos * self._scale

    def _acceleration(self, tau):
        r = self.transition
        up, d_up = smoothstep7(tau / r)[:2]
        mid, d_mid = smoothstep7((tau - 0.5 + r) / (2 * r))[:2]
        down, d_down = smoothstep7((tau - 1.0 + r) / r)[:2]
        return up - 2 * mid + down, d_up / r - d_mid / r + d_down / r

    def __call__(self, tau) -> tuple[np.ndarray, ...]:
        tau = np.clip(tau, 0.0, 1.0)
        acc, jerk = self._acceleration(tau)
        return (
            np.interp(tau, self._tau, self._pos),
            np.interp(tau, self._tau, self._vel),
            acc * self._scale,
            jerk * self._scale,
        )


def ramped_phase(t: np.ndarray, omega: float, ramp_s: float) -> tuple[np.ndarray, ...]:
    """Phase whose speed ramps from 0 to omega as omega s(t/ramp), with its 3 derivatives."""
    s, ds, dds, _ = smoothstep7(t / ramp_s)
    tau = np.clip(t / ramp_s, 0, 1)
    integral = tau**5 * (7 - 14 * tau + 10 * tau**2 - 2.5 * tau**3)  # ∫₀^τ s
    phase = np.where(t < ramp_s, omega * ramp_s * integral, omega * (ramp_s * 0.5 + (t - ramp_s)))
    return phase, omega * s, omega * ds / ramp_s, omega * dds / ramp_s**2


class Hover:
    """Hold one NED position and heading."""

    def __init__(self, position_ned, yaw: float = 0.0):
        self.position_ned = np.asarray(position_ned, dtype=float)
        self.yaw = yaw

    @property
    def start_ned(self) -> np.ndarray:
        return self.position_ned

    def sample(self, t) -> TrajectorySample:
        return _still(np.asarray(t, dtype=float), self.position_ned, self.yaw)


class SmoothMove:
    """Rest at `start`, move to `end` along a straight line in `duration_s`, rest there.

    `profile` maps τ ∈ [0, 1] to (s, ds/dτ, d²s/dτ², d³s/dτ³), s from 0 to 1: `smoothstep7`
    or an `SCurveProfile`.  With the duration chosen from the vehicle's limits
    (`mavquad.reference.fastest_feasible_duration`) it is a step shaped to be flyable; slower,
    it is the paper's line experiment.
    """

    def __init__(
        self, start_ned, end_ned, duration_s: float, t_start_s: float = 0.0, profile=smoothstep7
    ):
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        self.start_ned = np.asarray(start_ned, dtype=float)
        self.end_ned = np.asarray(end_ned, dtype=float)
        self.duration_s = duration_s
        self.t_start_s = t_start_s
        self.profile = profile

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        s, ds, dds, ddds = self.profile((t - self.t_start_s) / self.duration_s)
        delta = self.end_ned - self.start_ned
        d = self.duration_s
        k = len(t)
        return TrajectorySample(
            self.start_ned + np.outer(s, delta),
            np.outer(ds / d, delta),
            np.outer(dds / d**2, delta),
            np.outer(ddds / d**3, delta),
            np.zeros(k),
            np.zeros(k),
        )


class Helix:
    """Circle of `radius_m` about `center_ned` with `period_s`, climbing at `climb_rate_mps`.

    Starts at rest on the circle at (center + radius north); the angular speed ramps up with
    `smoothstep7` over `ramp_s` so the reference itself is flyable from rest.
    """

    def __init__(self, center_ned, radius_m=1.0, period_s=8.0, climb_rate_mps=0.1, ramp_s=None):
        self.center_ned = np.asarray(center_ned, dtype=float)
        self.radius_m = radius_m
        self.omega = 2 * math.pi / period_s
        self.climb_rate_mps = climb_rate_mps
        self.ramp_s = period_s / 2 if ramp_s is None else ramp_s

    @property
    def start_ned(self) -> np.ndarray:
        return self.center_ned + np.array([self.radius_m, 0.0, 0.0])

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        phase, w1, w2, w3 = ramped_phase(np.maximum(t, 0.0), self.omega, self.ramp_s)
        r = self.radius_m
        c, s = np.cos(phase), np.sin(phase)
        k = len(t)
        pos = np.column_stack([r * c, r * s, -self.climb_rate_mps * np.maximum(t, 0.0)])
        # derivatives of (r cos φ, r sin φ) by the chain rule
        vel = np.column_stack([-r * s * w1, r * c * w1, np.full(k, -self.climb_rate_mps)])
        acc = np.column_stack([-r * (c * w1**2 + s * w2), r * (-s * w1**2 + c * w2), np.zeros(k)])
        jerk = np.column_stack(
            [
                -r * (-s * w1**3 + 3 * c * w1 * w2 + s * w3),
                r * (-c * w1**3 - 3 * s * w1 * w2 + c * w3),
                np.zeros(k),
            ]
        )
        vel[t < 0, 2] = 0.0
        return TrajectorySample(pos + self.center_ned, vel, acc, jerk, np.zeros(k), np.zeros(k))


class FigureEight:
    """Lemniscate of Gerono in the horizontal plane: x = a sin φ, y = a sin φ cos φ."""

    def __init__(self, center_ned, size_m=1.5, period_s=10.0, ramp_s=None):
        self.omega = 2 * math.pi / period_s
        self.ramp_s = period_s / 2 if ramp_s is None else ramp_s
        self.center_ned = np.asarray(center_ned, dtype=float)
        self.size_m = size_m

    @property
    def start_ned(self) -> np.ndarray:
        return self.center_ned

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        phase, w1, w2, w3 = ramped_phase(np.maximum(t, 0.0), self.omega, self.ramp_s)
        a = self.size_m
        s1, c1 = np.sin(phase), np.cos(phase)
        s2, c2 = np.sin(2 * phase), np.cos(2 * phase)
        k = len(t)

        # x = a sin φ ; y = (a/2) sin 2φ ; derivatives by the chain rule (Faà di Bruno)
        def chain(f1, f2, f3):
            return f1 * w1, f2 * w1**2 + f1 * w2, f3 * w1**3 + 3 * f2 * w1 * w2 + f1 * w3

        xv, xa, xj = chain(a * c1, -a * s1, -a * c1)
        yv, ya, yj = chain(a * c2, -2 * a * s2, -4 * a * c2)
        zeros = np.zeros(k)
        return TrajectorySample(
            self.center_ned + np.column_stack([a * s1, 0.5 * a * s2, zeros]),
            np.column_stack([xv, yv, zeros]),
            np.column_stack([xa, ya, zeros]),
            np.column_stack([xj, yj, zeros]),
            zeros,
            zeros.copy(),
        )


class Waypoints:
    """Rest-to-rest smooth moves through a list of NED points at a cruise speed."""

    def __init__(self, points_ned, speed_mps: float = 1.0, dwell_s: float = 1.0):
        points = np.asarray(points_ned, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise ValueError("waypoints need at least two points of three coordinates")
        if speed_mps <= 0 or dwell_s < 0:
            raise ValueError("waypoint speed must be > 0 and dwell >= 0")
        self.points = points
        self.segments = []
        t = dwell_s
        for a, b in zip(points[:-1], points[1:], strict=True):
            # smoothstep7 peaks at 35/16 of the mean speed: pick the duration for the cruise speed
            duration = max(0.5, 35 / 16 * float(np.linalg.norm(b - a)) / speed_mps)
            self.segments.append(SmoothMove(a, b, duration, t))
            t += duration + dwell_s
        self.duration_s = t

    @property
    def start_ned(self) -> np.ndarray:
        return self.points[0]

    @classmethod
    def from_file(cls, path: str | Path) -> Waypoints:
        """TOML: `points_ned = [[x, y, z], ...]`, optional `speed_mps`, `dwell_s`."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"waypoint file {path}: {exc}") from None
        if "points_ned" not in data:
            raise ValueError(f"waypoint file {path}: missing points_ned")
        return cls(data["points_ned"], data.get("speed_mps", 1.0), data.get("dwell_s", 1.0))

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        out = _still(t, self.points[0])
        for seg in self.segments:
            active = t >= seg.t_start_s
            part = seg.sample(t[active])
            for name in ("pos", "vel", "acc", "jerk"):
                getattr(out, name)[active] = getattr(part, name)
        return out
