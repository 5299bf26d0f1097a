"""Flight patterns by name (`mavquad fly --trajectory`), each checked against the vehicle
before take-off.

A pattern whose flat reference (with its take-off and landing) would pass the vehicle's limits
(`feasibility`) is refused, not slowed: what flies is what was asked for, and the one line
names the part, the limit and the fix (for a waypoint file, the fastest speed_mps it can fly).
The step alone is shaped to the limits, as the paper's step is the fastest the vehicle can fly.
"""

from __future__ import annotations

import math

import numpy as np

from mavquad.core.frames import paper_to_ned
from mavquad.core.vehicle import Vehicle
from mavquad.planning.feasibility import CHECK_DT_S, PEAK_TOLERANCE, Limits, excess
from mavquad.planning.flatness import flat_reference
from mavquad.planning.paper import step_trajectory
from mavquad.planning.trajectories import (
    FIGURE8_PERIOD_S,
    HELIX_CLIMB_MPS,
    HELIX_PERIOD_S,
    HELIX_RADIUS_M,
    TAKEOFF_ALTITUDE_M,
    FigureEight,
    Helix,
    Hover,
    PlanError,
    Segment,
    SmoothMove,
    Waypoints,
    mission,
)
from mavquad.planning.waypoints import fastest_speed_mps, read_waypoints

PATTERNS = ("hover", "step", "line", "helix", "figure8", "waypoints:FILE", "demo")


def pattern_segments(
    name: str,
    vehicle: Vehicle,
    limits: Limits,
    duration_s: float | None = None,
    takeoff_altitude_m: float = TAKEOFF_ALTITUDE_M,
    yaw_return_s: float | None = 2.0,
) -> list[Segment]:
    """The named flight pattern as segments relative to its own start (see PATTERNS), checked:
    PlanError if the vehicle could not fly it within `limits` after a take-off of
    takeoff_altitude_m (its heading returning with yaw_return_s, as the controller flies it).

    duration_s overrides the time spent in a single pattern (not `demo`); each pattern ends at
    rest.  `waypoints:FILE` reads a waypoint file (`mavquad.planning.waypoints`), its first
    point placed where the take-off ends.
    """
    origin = np.zeros(3)
    helix = Helix(origin, HELIX_RADIUS_M, HELIX_PERIOD_S, HELIX_CLIMB_MPS)
    helix_segment = Segment(helix, 2 * HELIX_PERIOD_S, HELIX_PERIOD_S / 4, name="helix")
    moving_s = 0.0  # how long a pattern that is not eased moves: its shortest duration
    if name == "demo":
        segments = [
            Segment(step_trajectory(vehicle, limits, yaw_return_s), 5.0, name="step"),
            helix_segment,
        ]
    else:
        if name.startswith("waypoints:"):
            waypoints = read_waypoints(name.removeprefix("waypoints:"), takeoff_altitude_m)
            segment = Segment(waypoints, waypoints.duration_s)
            moving_s = waypoints.duration_s
        elif name == "hover":
            segment = Segment(Hover(origin), 10.0)
        elif name == "step":
            step = step_trajectory(vehicle, limits, yaw_return_s)
            segment, moving_s = Segment(step, 5.0), step.duration_s
        elif name == "line":  # the paper's line experiment from its start: (0, 1, 3) -> (2, 2, 5)
            line = SmoothMove(origin, paper_to_ned((2, 1, 2)), 4.0, 1.0)
            segment, moving_s = Segment(line, 8.0), line.t_start_s + line.duration_s
        elif name == "helix":
            segment = helix_segment
        elif name == "figure8":
            eight = FigureEight(origin, period_s=FIGURE8_PERIOD_S)
            segment = Segment(eight, 2 * FIGURE8_PERIOD_S, FIGURE8_PERIOD_S / 4)
        else:
            raise PlanError(f"unknown trajectory {name!r}: choose from {', '.join(PATTERNS)}")
        if duration_s is not None and duration_s < moving_s:
            raise PlanError(
                f"duration {duration_s:g} s is too short for {name}: it moves for {moving_s:.3g} s"
            )
        kept_s = segment.duration_s if duration_s is None else duration_s
        segments = [Segment(segment.trajectory, kept_s, min(segment.ease_s, kept_s / 2), name)]
    check_flyable(name, segments, vehicle, limits, takeoff_altitude_m, yaw_return_s)
    return segments


def check_flyable(
    name: str,
    segments: list[Segment],
    vehicle: Vehicle,
    limits: Limits,
    takeoff_altitude_m: float,
    yaw_return_s: float | None = 2.0,
) -> None:
    """PlanError naming the part, the limit and the fix if the vehicle could not fly the
    pattern `name` within `limits`, taking off and landing as `mission` does."""
    plan = mission(segments, np.zeros(3), 0.0, takeoff_altitude_m)
    grid = np.arange(0.0, plan.duration_s + CHECK_DT_S, CHECK_DT_S)
    reference = flat_reference(vehicle, plan, grid, yaw_return_s)
    found = excess(vehicle, reference, limits, PEAK_TOLERANCE)
    if found is None:
        return
    t_s, words = found
    index = max(i for i, start_s in enumerate(plan.start_s) if start_s <= t_s)
    segment = plan.segments[index]
    waypoints = segment.trajectory
    if isinstance(waypoints, Waypoints):
        local_s = t_s - plan.start_s[index]
        move = max([0] + [i for i, m in enumerate(waypoints.segments) if m.t_start_s <= local_s])
        speed = fastest_speed_mps(waypoints, vehicle, limits, yaw_return_s)
        if speed < waypoints.speed_mps:
            raise PlanError(
                f"waypoint file {name.removeprefix('waypoints:')}: the move from "
                f"points_ned[{move}] to points_ned[{move + 1}] {words}; "
                f"fix: speed_mps = {_round_down(speed):g} or less"
            )
    raise PlanError(
        f"trajectory {name}: its {segment.name or 'pattern'} {words}; the vehicle "
        f"(thrust-to-weight {vehicle.thrust_to_weight:.2f}) cannot fly it"
    )


def _round_down(value: float, digits: int = 2) -> float:
    """value rounded toward zero to `digits` significant digits (still within a limit)."""
    scale = 10 ** (digits - 1 - math.floor(math.log10(value)))
    return math.floor(value * scale) / scale
