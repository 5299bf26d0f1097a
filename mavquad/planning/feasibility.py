"""Whether the vehicle can fly a reference: the tilt, total thrust and each rotor's thrust its
flat reference needs, against the controller's limits less a margin left to the feedback.

Air drag at the reference's speed is included (the plant has it, and the controller's force
estimate adds it to the reference), so a plan only a vehicle in vacuum could fly is refused.
Rotor thrusts take the flat reference's roll and pitch torques; yaw torque is left out, the
mixer gives it up first when the rotors cannot make it all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavquad.core.frames import tilt_rad
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import Vehicle
from mavquad.planning.flatness import Reference, attitude_and_thrust, flat_reference
from mavquad.planning.trajectories import SmoothMove, smoothstep7

TILT_MARGIN_DEG = 3.0  # a plan stays this far below the controller's tilt limit
# A plan asks each rotor for at most this share of its full thrust (and this much above idle);
# the rest is the feedback's.  Measured (tests/test_plan_checks.py, test_the_rotor_margin_...,
# with -s): under the noise experiment's sensor noise the feedback asks 1-5 % of a rotor on top
# of a climb shaped to the limit; at 0.92 the LQR saturated no rotor on three seeds, at 0.95
# it did on each.
ROTOR_SHARE_MAX = 0.92
CHECK_DT_S = 0.005  # grid a plan is checked on: 100 samples even on the shortest move, 0.5 s
PEAK_TOLERANCE = 1e-3  # a plan shaped to a limit on one grid may pass it this much on another
MOVE_SAMPLES = 2000  # at least this fine a grid while shaping one move (its dt_s if finer)
LONGEST_MOVE_S = 3600.0  # shaping gives up beyond this


@dataclass(frozen=True)
class Limits:
    """What a plan may ask of the vehicle: the rest of its tilt and thrust is the feedback's."""

    tilt_max_rad: float
    rotor_share_max: float = ROTOR_SHARE_MAX

    @classmethod
    def below_tilt_limit(cls, tilt_max_deg: float) -> Limits:
        """The limits under a controller's tilt limit: TILT_MARGIN_DEG less."""
        return cls(math.radians(tilt_max_deg - TILT_MARGIN_DEG))

    def rotor_share_min(self, vehicle: Vehicle) -> float:
        """Lowest share of full thrust a rotor may be asked for: idle plus the same margin."""
        idle = vehicle.motor_thrust_min_n / vehicle.motor_thrust_max_n
        return idle + (1.0 - self.rotor_share_max)


@dataclass(frozen=True)
class Demand:
    """What a reference needs at each of its K ticks: tilt (rad), total thrust as a share of
    all rotors' full thrust, and the largest and smallest rotor's share of its full thrust."""

    tilt_rad: np.ndarray
    thrust_share: np.ndarray
    rotor_share_max: np.ndarray
    rotor_share_min: np.ndarray


def demand(vehicle: Vehicle, reference: Reference) -> Demand:
    """The tilt and thrusts `reference` needs, with drag at its velocity (still air)."""
    vel = reference.state[:, 6:9]
    drag_n = -vehicle.drag_factor_kg_per_m * np.linalg.norm(vel, axis=1)[:, None] * vel
    euler, thrust = attitude_and_thrust(reference.thrust_vector_n + drag_n, reference.state[:, 5])
    tilt = tilt_rad(euler[:, 0], euler[:, 1])
    wrench = np.column_stack([thrust, reference.wrench[:, 1:3], np.zeros(len(thrust))])
    rotor = Mixer.for_vehicle(vehicle).rotor_thrusts(wrench.T) / vehicle.motor_thrust_max_n
    return Demand(tilt, thrust / (4 * vehicle.motor_thrust_max_n), rotor.max(0), rotor.min(0))


def excess(
    vehicle: Vehicle, reference: Reference, limits: Limits, tolerance: float = 0.0
) -> tuple[float, str] | None:
    """None if the reference is within the limits (give or take a share `tolerance` of each),
    else (the first time one is passed, what is passed in words with the worst it asks)."""
    need = demand(vehicle, reference)
    share_min = limits.rotor_share_min(vehicle)
    tol = 1.0 + tolerance
    checks = (
        (
            need.tilt_rad > limits.tilt_max_rad * tol,
            f"needs {math.degrees(need.tilt_rad.max()):.0f}° of tilt (limit "
            f"{math.degrees(limits.tilt_max_rad):.0f}°, the controller's less "
            f"{TILT_MARGIN_DEG:g}° for feedback)",
        ),
        (
            need.thrust_share > limits.rotor_share_max * tol,
            f"needs {need.thrust_share.max():.0%} of the rotors' total thrust (limit "
            f"{limits.rotor_share_max:.0%})",
        ),
        (
            need.rotor_share_max > limits.rotor_share_max * tol,
            f"needs {need.rotor_share_max.max():.0%} of a rotor's thrust (limit "
            f"{limits.rotor_share_max:.0%})",
        ),
        (
            need.rotor_share_min < share_min / tol,
            f"needs a rotor at {need.rotor_share_min.min():.0%} of its thrust (limit "
            f"{share_min:.0%}, idle plus {1 - limits.rotor_share_max:.0%})",
        ),
    )
    first = [(int(np.argmax(over)), words) for over, words in checks if over.any()]
    if not first:
        return None
    tick, words = min(first, key=lambda found: found[0])
    return float(reference.t_s[tick]), words


def fastest_feasible_duration(
    vehicle: Vehicle,
    start_ned,
    end_ned,
    limits: Limits,
    profile=smoothstep7,
    yaw_return_s: float | None = 2.0,
    dt_s: float = 0.002,
) -> float:
    """Shortest `SmoothMove` duration whose flat reference stays within `limits`, by bisection
    to 1e-6 of it: a move shaped to the vehicle.  Raises ValueError past LONGEST_MOVE_S."""

    def feasible(duration: float) -> bool:
        move = SmoothMove(start_ned, end_ned, duration, profile=profile)
        grid = np.arange(-0.1, duration + 0.1, max(dt_s, duration / MOVE_SAMPLES))
        return excess(vehicle, flat_reference(vehicle, move, grid, yaw_return_s), limits) is None

    lo, hi = 0.05, 0.5
    while not feasible(hi):
        lo, hi = hi, hi * 2
        if hi > LONGEST_MOVE_S:
            raise ValueError(f"no move of {LONGEST_MOVE_S:g} s or less is within the limits")
    while hi - lo > 1e-6 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if feasible(mid) else (mid, hi)
    return hi
