"""A campaign's TOML spec: what to fly, which controllers, and a distribution per quantity.

`load_spec` checks the whole file before anything flies and raises `SpecError` with one line
per mistake, so a bad spec never reaches a worker.
"""

from __future__ import annotations

import importlib.util
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from mavquad.control.config import CONTROLLERS
from mavquad.core.vehicle import VehicleError, load_vehicle
from mavquad.sim.rotorpy_plant import ROTORPY_MISSING, ROTORPY_VEHICLES

TRAJECTORIES = ("hover", "helix", "step", "line")
# "default": the controllers' own Kalman filter; "noise": the noise experiment's (pose only,
# told the paper's sensor noise, estimating the force more slowly to match)
FILTERS = ("default", "noise")
# the plant: mavquad's own physics, or RotorPy's Multirotor (its `rotorpy_vehicle`, flown with the
# vehicle file derived from it unless `vehicle` names another), in process or as the SITL's
# physics over MAVLink
PLANTS = ("builtin", "rotorpy")
# every quantity a flight can draw, with the value it has when the spec does not name it
QUANTITIES = {
    "wind_speed_mps": 0.0,  # steady wind, arriving over wind_rise_s
    "wind_direction_deg": 0.0,  # where it blows toward, clockwise from north
    "wind_rise_s": 1.0,
    "turbulence_w20_mps": 0.0,  # Dryden intensity W20 (MIL-F-8785C light 7.7, moderate 15.4)
    "noise_position_m": 0.0,  # sensor noise, one sigma
    "noise_attitude_deg": 0.0,
    "mass_scale": 1.0,  # the plant's mass over the controller's model of it
    "inertia_scale": 1.0,
    "motor_tau_scale": 1.0,  # the plant's motor time constant over the model's
    "heading_deg": 0.0,  # start heading; the pattern is turned with it
    "offset_north_m": 0.0,  # initial position offset from the reference's start
    "offset_east_m": 0.0,
    "offset_down_m": 0.0,
    "delay_ticks": 0.0,  # telemetry latency in control periods (rounded), compensated
    "loss_fraction": 0.0,  # share of telemetry samples lost
}
# where each quantity must lie; a uniform or choice draw is checked against it up front
BOUNDS = {
    "wind_speed_mps": (0.0, math.inf),
    "wind_rise_s": (0.0, math.inf),
    "turbulence_w20_mps": (0.0, math.inf),
    "noise_position_m": (0.0, math.inf),
    "noise_attitude_deg": (0.0, math.inf),
    "mass_scale": (1e-3, math.inf),
    "inertia_scale": (1e-3, math.inf),
    "motor_tau_scale": (1e-3, math.inf),
    "delay_ticks": (0.0, 100.0),
    "loss_fraction": (0.0, 1.0),
}
KINDS = ("uniform", "normal", "choice")
CAMPAIGN_KEYS = {
    "name",
    "flights",
    "seed",
    "controllers",
    "trajectory",
    "duration_s",
    "rmse_after_s",
    "vehicle",
    "plant",
    "rotorpy_vehicle",
    "horizon",
    "wall_limit_s",
    "filter",
}
SUMMARY_KEYS = {"failure_map", "worst"}


class SpecError(ValueError):
    """A campaign spec that cannot be flown; the message has one line per mistake."""


@dataclass(frozen=True)
class Draw:
    """One quantity's distribution: uniform [lo, hi], normal [mean, sd] clipped to [min, max],
    choice [values], or a constant."""

    kind: str
    args: tuple[float, ...]
    clip: tuple[float, float] = (-math.inf, math.inf)


@dataclass(frozen=True)
class Spec:
    """A validated campaign: every field is plain data, so it pickles to any worker."""

    name: str
    flights: int
    seed: int
    controllers: tuple[str, ...]
    trajectory: str
    duration_s: float
    rmse_after_s: float
    vehicle: str = "default"
    plant: str = "builtin"
    rotorpy_vehicle: str = "hummingbird"
    over_mavlink: bool = False  # each flight a mavquad-sitl + mavquad fly pair (over_mavlink)
    horizon: int = 20
    wall_limit_s: float = 120.0
    filter: str = "default"
    draws: dict[str, Draw] = field(default_factory=dict)
    failure_map: tuple[str, str] = ("wind_speed_mps", "mass_scale")
    worst: int = 5
    path: str = ""


def _number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _draw(name: str, value, errors: list[str]) -> Draw | None:
    """Parse one [draws] entry, appending a line per mistake."""
    where = f"[draws] {name}"
    if _number(value):
        return Draw("constant", (float(value),))
    if not isinstance(value, dict):
        errors.append(f"{where}: give a number or a table such as {{ uniform = [0, 1] }}")
        return None
    kinds = [k for k in value if k in KINDS]
    unknown = sorted(set(value) - set(KINDS) - {"min", "max"})
    if unknown or len(kinds) != 1:
        errors.append(f"{where}: give exactly one of {', '.join(KINDS)} (optionally min, max)")
        return None
    kind, args = kinds[0], value[kinds[0]]
    if not isinstance(args, list) or not args or not all(_number(a) for a in args):
        errors.append(f"{where}: {kind} takes a list of numbers, got {args!r}")
        return None
    args = tuple(float(a) for a in args)
    clip = (float(value.get("min", -math.inf)), float(value.get("max", math.inf)))
    if kind == "uniform" and (len(args) != 2 or args[0] > args[1]):
        errors.append(f"{where}: uniform takes [low, high] with low <= high, got {list(args)}")
        return None
    if kind == "normal" and (len(args) != 2 or args[1] < 0):
        errors.append(f"{where}: normal takes [mean, sd] with sd >= 0, got {list(args)}")
        return None
    if clip[0] > clip[1]:
        errors.append(f"{where}: min {clip[0]:g} is above max {clip[1]:g}")
        return None
    return Draw(kind, args, clip)


def _check_bounds(name: str, draw: Draw, errors: list[str]) -> None:
    """A uniform, choice or constant draw must stay where the quantity makes sense; a normal
    one is unbounded by nature: where it lands outside, that flight is recorded as an error."""
    if name not in BOUNDS or draw.kind == "normal":
        return
    lo, hi = BOUNDS[name]
    if min(draw.args) < lo or max(draw.args) > hi:
        errors.append(f"[draws] {name}: values must lie in [{lo:g}, {hi:g}], got {list(draw.args)}")


def _campaign(table: dict, errors: list[str]) -> dict:
    """The [campaign] table's values, checked; missing required keys are mistakes."""
    for key in sorted(set(table) - CAMPAIGN_KEYS):
        errors.append(f"[campaign] {key}: unknown key (known: {', '.join(sorted(CAMPAIGN_KEYS))})")
    out = {}
    name = table.get("name")
    if not isinstance(name, str) or not name:
        errors.append("[campaign] name: give the campaign a name (a string)")
    out["name"] = name
    for key, default, low in (("flights", None, 1), ("seed", 0, 0), ("horizon", 20, 1)):
        value = table.get(key, default)
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            errors.append(f"[campaign] {key}: an integer >= {low}, got {value!r}")
        out[key] = value
    controllers = table.get("controllers", list(CONTROLLERS))
    if (
        not isinstance(controllers, list)
        or not controllers
        or any(c not in CONTROLLERS for c in controllers)
        or len(set(controllers)) != len(controllers)
    ):
        errors.append(f"[campaign] controllers: a list drawn from {list(CONTROLLERS)}")
    out["controllers"] = tuple(controllers) if isinstance(controllers, list) else ()
    for key, choices, default in (
        ("trajectory", TRAJECTORIES, None),
        ("plant", PLANTS, "builtin"),
        ("filter", FILTERS, "default"),
    ):
        value = table.get(key, default)
        if value not in choices:
            errors.append(f"[campaign] {key}: one of {list(choices)}, got {value!r}")
        out[key] = value
    rotorpy_vehicle = table.get("rotorpy_vehicle", "hummingbird")
    if rotorpy_vehicle not in ROTORPY_VEHICLES:
        errors.append(
            f"[campaign] rotorpy_vehicle: one of {list(ROTORPY_VEHICLES)}, got {rotorpy_vehicle!r}"
        )
    out["rotorpy_vehicle"] = rotorpy_vehicle
    if out["plant"] == "rotorpy" and importlib.util.find_spec("rotorpy") is None:
        errors.append(f"[campaign] plant: {ROTORPY_MISSING}")
    for key, default in (("duration_s", None), ("rmse_after_s", 0.0), ("wall_limit_s", 120.0)):
        value = table.get(key, default)
        if not _number(value) or value < 0 or (key != "rmse_after_s" and value == 0):
            errors.append(f"[campaign] {key}: a positive number of seconds, got {value!r}")
        out[key] = value
    durations = _number(out["duration_s"]) and _number(out["rmse_after_s"])
    if durations and out["rmse_after_s"] >= out["duration_s"]:
        errors.append("[campaign] rmse_after_s: must be shorter than duration_s")
    own_file = ROTORPY_VEHICLES.get(rotorpy_vehicle, "default")
    vehicle = table.get("vehicle", own_file if out["plant"] == "rotorpy" else "default")
    if not isinstance(vehicle, str):
        errors.append(f"[campaign] vehicle: a shipped vehicle name or a TOML path, got {vehicle!r}")
    else:
        try:
            load_vehicle(vehicle)
        except VehicleError as exc:
            errors.append(f"[campaign] vehicle: {exc}")
    out["vehicle"] = vehicle
    return out


def parse_spec(data: dict, path: str = "<spec>") -> Spec:
    """Build a Spec from a parsed TOML document; raises SpecError listing every mistake."""
    errors: list[str] = []
    for key in sorted(set(data) - {"campaign", "draws", "summary"}):
        errors.append(f"[{key}]: unknown table (known: [campaign], [draws], [summary])")
    campaign = _campaign(data.get("campaign", {}), errors)
    draws = {}
    for name, value in data.get("draws", {}).items():
        if name not in QUANTITIES:
            errors.append(f"[draws] {name}: unknown quantity (known: {', '.join(QUANTITIES)})")
            continue
        if (draw := _draw(name, value, errors)) is not None:
            _check_bounds(name, draw, errors)
            draws[name] = draw
    if campaign["plant"] == "rotorpy" and "motor_tau_scale" in draws:
        errors.append(
            "[draws] motor_tau_scale: RotorPy's rotors keep their own time constant "
            "(its params); draw it on the builtin plant"
        )
    summary = data.get("summary", {})
    for key in sorted(set(summary) - SUMMARY_KEYS):
        errors.append(f"[summary] {key}: unknown key (known: {', '.join(sorted(SUMMARY_KEYS))})")
    failure_map = summary.get("failure_map", ["wind_speed_mps", "mass_scale"])
    if (
        not isinstance(failure_map, list)
        or len(failure_map) != 2
        or any(q not in QUANTITIES for q in failure_map)
    ):
        errors.append("[summary] failure_map: two quantity names, e.g. ['wind_speed_mps', ...]")
        failure_map = ["wind_speed_mps", "mass_scale"]
    worst = summary.get("worst", 5)
    if not isinstance(worst, int) or isinstance(worst, bool) or worst < 0:
        errors.append(f"[summary] worst: how many worst flights to list, >= 0, got {worst!r}")
    if errors:
        raise SpecError("\n".join(f"{path}: {line}" for line in errors))
    return Spec(**campaign, draws=draws, failure_map=tuple(failure_map), worst=worst, path=path)


def load_spec(path: str | Path, flights: int | None = None, seed: int | None = None) -> Spec:
    """Read and check a spec file; --flights and --seed from the command line override it."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"{path}: no such campaign spec") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not valid TOML: {exc}") from None
    table = data.setdefault("campaign", {})
    if isinstance(table, dict):
        table.update({k: v for k, v in (("flights", flights), ("seed", seed)) if v is not None})
    return parse_spec(data, str(path))
