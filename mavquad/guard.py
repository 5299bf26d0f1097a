"""The flight-envelope guard: each tick, is this flight still one the controller can answer for?

It trips on a position error beyond a bound for longer than a grace time, a tilt beyond the
controller's limit by a margin, a non-finite estimate or command, repeated solver failures, and
a measurement far from where the estimator had the vehicle (a jump the plan cannot explain: an
estimator reset, a wrong vehicle file, another pilot).  A trip is a reason string; what follows
(hand the vehicle to the autopilot, land, exit with its own status) is the caller's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavquad.control.qp import TIMED_OUT
from mavquad.core.frames import tilt_rad


@dataclass(frozen=True)
class GuardLimits:
    """Where a flight stops being the controller's; every bound is checked each tick."""

    position_error_m: float = 1.0  # |estimate - reference| beyond this ...
    position_error_s: float = 0.5  # ... for longer than this trips
    tilt_margin_deg: float = 20.0  # beyond the controller's tilt limit (its soft constraint)
    solver_failures_s: float = 0.25  # MPC failing (not timing out) this long in a row
    jump_m: float = 1.0  # a measurement this far from the estimator's prediction

    def __post_init__(self):
        for name, value in vars(self).items():
            if not value > 0:
                raise ValueError(f"guard {name} must be > 0, got {value}")


class Guard:
    """Checks each tick against GuardLimits; `trip` holds the first reason, once tripped."""

    def __init__(self, limits: GuardLimits, tilt_max_rad: float, dt_s: float):
        self.limits = limits
        self.tilt_trip_rad = tilt_max_rad + math.radians(limits.tilt_margin_deg)
        self._error_ticks_max = max(1, round(limits.position_error_s / dt_s))
        self._failure_ticks_max = max(1, round(limits.solver_failures_s / dt_s))
        self._error_ticks = 0
        self._failure_ticks = 0
        self.trip: str | None = None

    def check_estimate(self, state, force_ned, innovation_m: float) -> str | None:
        """Before the controller: a non-finite estimate, or a measurement that jumped."""
        if not (np.isfinite(state).all() and np.isfinite(force_ned).all()):
            return self._tripped("the state estimate is not finite")
        if innovation_m > self.limits.jump_m:
            return self._tripped(
                f"the measured position jumped {innovation_m:.2f} m from the estimator's "
                f"prediction (limit {self.limits.jump_m:g} m)"
            )
        return None

    def check_flight(self, state, ref_state, output) -> str | None:
        """After the controller: its command, the tilt, the tracking error, the solver."""
        limits = self.limits
        if not np.isfinite(output.wrench).all():
            return self._tripped("the controller's command is not finite")
        tilt = tilt_rad(state[3], state[4])
        if tilt > self.tilt_trip_rad:
            return self._tripped(
                f"tilt {math.degrees(tilt):.0f} deg beyond {math.degrees(self.tilt_trip_rad):.0f}"
                " deg (the tilt limit and its margin)"
            )
        error_m = math.hypot(*(state[:3] - ref_state[:3]).tolist())
        self._error_ticks = self._error_ticks + 1 if error_m > limits.position_error_m else 0
        if self._error_ticks > self._error_ticks_max:
            return self._tripped(
                f"position error {error_m:.2f} m beyond {limits.position_error_m:g} m for more "
                f"than {limits.position_error_s:g} s"
            )
        # a solve cut at its time limit is no failure: the LQR flies that tick by design
        failed = output.fallback and output.info.get("status") != TIMED_OUT
        self._failure_ticks = self._failure_ticks + 1 if failed else 0
        if self._failure_ticks > self._failure_ticks_max:
            return self._tripped(
                f"the MPC solve failed for more than {limits.solver_failures_s:g} s in a row"
            )
        return None

    def _tripped(self, reason: str) -> str:
        """Keep the first reason in `trip`; return this one."""
        if self.trip is None:
            self.trip = reason
        return reason
