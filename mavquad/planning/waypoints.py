"""Waypoint files (`mavquad fly --trajectory waypoints:FILE`): their format, and reading one
into a checked `Waypoints` plan.  examples/waypoints.toml is one.

A waypoint file is TOML with these fields and no others:

    points_ned = [[0, 0, 0], [2, 0, 0], [2, 2, -1]]
        Required: two or more points, each three numbers in metres, NED (north, east, DOWN),
        relative to the first point, which the flight places where its take-off ends
        (--takeoff-altitude-m above home).  z = -1 is 1 m higher than the first point; a point
        below home (z - first z > the take-off altitude) is refused.
    speed_mps = 1.0
        Optional, > 0 (default 1.0): the peak speed of each move; every move goes from rest
        at one point to rest at the next, and takes at least 0.5 s.
    dwell_s = 1.0
        Optional, >= 0 (default 1.0): time at rest at each point, and before the first move.

Any other field, a value of the wrong kind, a point below home, or a speed the vehicle cannot
fly is refused before take-off with one line naming the file and the field (PlanError).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from mavquad.core.vehicle import Vehicle
from mavquad.planning.feasibility import (
    CHECK_DT_S,
    PEAK_TOLERANCE,
    Limits,
    excess,
    fastest_feasible_duration,
)
from mavquad.planning.flatness import flat_reference
from mavquad.planning.trajectories import (
    SMOOTHSTEP7_PEAK_RATIO,
    PlanError,
    Waypoints,
)

FIELDS = ("points_ned", "speed_mps", "dwell_s")


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def read_waypoints(path: str | Path, takeoff_altitude_m: float) -> Waypoints:
    """The plan in a waypoint file, every field checked, no point below home."""
    where = f"waypoint file {path}"
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise PlanError(f"{where}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise PlanError(f"{where}: not TOML: {exc}") from None
    unknown = sorted(data.keys() - set(FIELDS))
    if unknown:
        raise PlanError(f"{where}: unknown field {', '.join(unknown)} (known: {', '.join(FIELDS)})")
    if "points_ned" not in data:
        raise PlanError(f"{where}: missing points_ned, the list of [north, east, down] points")
    points = data["points_ned"]
    if not isinstance(points, list) or len(points) < 2:
        raise PlanError(f"{where}: points_ned must be a list of two or more points, got {points!r}")
    for index, point in enumerate(points):
        if not (isinstance(point, list) and len(point) == 3 and all(map(_is_number, point))):
            raise PlanError(
                f"{where}: points_ned[{index}] must be three numbers [north, east, down] in m, "
                f"got {point!r}"
            )
    timing = {}  # those given; Waypoints holds the defaults
    rules = (("speed_mps", "> 0", lambda v: v > 0), ("dwell_s", ">= 0", lambda v: v >= 0))
    for key, rule, holds in rules:
        if key in data:
            if not (_is_number(data[key]) and holds(data[key])):
                raise PlanError(f"{where}: {key} must be a number {rule}, got {data[key]!r}")
            timing[key] = data[key]
    for index, point in enumerate(points):
        below_home_m = point[2] - points[0][2] - takeoff_altitude_m
        if below_home_m > 0:
            raise PlanError(
                f"{where}: points_ned[{index}] = {point} is {below_home_m:g} m below home "
                f"(z is down, from points_ned[0], which is {takeoff_altitude_m:g} m above home)"
            )
    return Waypoints(points, **timing)


def fastest_speed_mps(
    waypoints: Waypoints, vehicle: Vehicle, limits: Limits, yaw_return_s: float | None
) -> float:
    """The highest speed_mps at which every move of `waypoints` is within `limits`: the
    lowest over the moves too fast as they are (slowing one never makes it harder to fly)."""
    speeds = []
    for move in waypoints.segments:
        distance_m = float(np.linalg.norm(move.end_ned - move.start_ned))
        grid = move.t_start_s + np.arange(-0.1, move.duration_s + 0.1, CHECK_DT_S)
        reference = flat_reference(vehicle, move, grid, yaw_return_s)
        if excess(vehicle, reference, limits, PEAK_TOLERANCE) is not None:
            duration_s = fastest_feasible_duration(
                vehicle, move.start_ned, move.end_ned, limits, yaw_return_s=yaw_return_s
            )
            speeds.append(SMOOTHSTEP7_PEAK_RATIO * distance_m / duration_s)
    return min(speeds, default=math.inf)
