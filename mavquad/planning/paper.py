"""The paper's set-ups, shared by the in-process experiments and `mavquad fly`: its step and
its Table II."""

from __future__ import annotations

import numpy as np

from mavquad.core.frames import paper_to_ned
from mavquad.core.vehicle import Vehicle
from mavquad.planning.feasibility import Limits, fastest_feasible_duration
from mavquad.planning.trajectories import SCurveProfile, SmoothMove

PAPER_TABLE_II = {  # axis: (rise s, settle s, overshoot %), the paper's MPC step to (1, 1, 1) m
    "x": (0.72, 2.091, 4.143),
    "y": (0.72, 2.063, 3.9725),
    "z": (0.77, 1.745, 2.1275),
}
STEP_TARGET_PAPER = (1.0, 1.0, 1.0)
STEP_PROFILE = SCurveProfile(0.2)


def step_trajectory(
    vehicle: Vehicle, limits: Limits, yaw_return_s: float | None = 2.0
) -> SmoothMove:
    """The paper's step from rest to (1, 1, 1) m, as fast as the vehicle and `limits` allow
    (its reference's heading returning with yaw_return_s, as flown)."""
    start, end = np.zeros(3), paper_to_ned(STEP_TARGET_PAPER)
    duration = fastest_feasible_duration(vehicle, start, end, limits, STEP_PROFILE, yaw_return_s)
    return SmoothMove(start, end, duration, profile=STEP_PROFILE)
