"""What a hover thrust learned in flight means for the plan: a vehicle file far off is said,
and a vehicle weaker than filed must still fly its pattern within its limits.

The supervisor (`mavquad.offboard.flight.Flight`) asks this in the tick the control loop
learned the thrust scale (`ControlLoop.learn_hover_thrust`), while the vehicle hovers before
the pattern: the check before take-off is run again with the thrust learned; a pattern shaped
to the limits (the step) is shaped again to it; one that still does not fit is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

from mavquad.core.vehicle import Vehicle
from mavquad.offboard.loop import warn
from mavquad.offboard.options import FlightOptions
from mavquad.planning.feasibility import Limits
from mavquad.planning.missions import check_flyable, pattern_segments
from mavquad.planning.trajectories import PlanError

HOVER_MISMATCH_SHARE = 0.15  # a learned hover thrust this far off the file's is said
# a vehicle this much weaker than filed (or less) flies its plan unchecked: a plan keeps 8 % of
# the rotors' thrust for the feedback (`mavquad.planning.feasibility`), and checking holds the
# event loop for 0.1-0.3 s (PX4 SIH with px4_sih learns 0.99-1.003)
REPLAN_ABOVE_SHARE = 0.02


@dataclass(frozen=True)
class Refit:
    """The plan's answer to the thrust learned: the pattern shaped again (None: the one
    planned still fits), or why it cannot be flown (None: it can)."""

    pattern: list | None = None
    refusal: str | None = None


def refit_to_hover(
    scale: float,
    vehicle: Vehicle,
    pattern: list,
    options: FlightOptions,
    limits: Limits,
    yaw_return_s: float | None,
    log_dir: Path,
) -> Refit:
    """The pattern (planned for vehicle as options say, within limits) for a vehicle that
    needs scale times the hover thrust vehicle says (NaN: none was learned), each finding said
    on stderr; planning again holds the event loop for 0.1-0.3 s."""
    identify = f"`mavquad identify {log_dir} --out FILE.toml`"
    if math.isnan(scale):
        warn(
            "no steady hover to learn the hover thrust from (tilted, climbing, or its "
            f"thrust swinging): flying with --vehicle {vehicle.name}'s; a vehicle that "
            f"swings in a hover is far from its file: fly it with the file {identify} writes"
        )
        return Refit()
    if abs(scale - 1.0) > HOVER_MISMATCH_SHARE:
        more = "more" if scale > 1.0 else "less"
        warn(
            f"the vehicle needs {abs(scale - 1.0) * 100:.0f} % {more} thrust to hover than "
            f"--vehicle {vehicle.name} says: learned, flying with it (the file "
            f"{identify} writes has it, and the rest of what a flight shows)"
        )
    if scale <= 1.0 + REPLAN_ABOVE_SHARE:
        return Refit()
    # a vehicle that needs s times the thrust has 1/s of the rotors' thrust the file says
    learned = replace(vehicle, motor_speed_max_radps=vehicle.motor_speed_max_radps / scale**0.5)
    name, takeoff_m = options.trajectory, options.takeoff_altitude_m
    try:
        check_flyable(name, pattern, learned, limits, takeoff_m, yaw_return_s)
        return Refit()
    except PlanError as exc:
        beyond = exc
    try:
        shaped = pattern_segments(name, learned, limits, options.duration, takeoff_m, yaw_return_s)
    except PlanError:
        return Refit(
            refusal=f"with the hover thrust learned ({scale:.2f} x the file's), {beyond}: fly "
            f"it with the file {identify} writes"
        )
    warn(
        f"with the hover thrust learned ({scale:.2f} x the file's) the {name} "
        "did not fit the thrust left: shaped again to it"
    )
    return Refit(pattern=shaped)
