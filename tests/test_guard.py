"""The flight-envelope guard: each of its checks, and flights over MAVLink (real `mavquad-sitl`
and `mavquad fly` processes in lockstep) that either stay within its bounds or trip it, hand the
vehicle to the autopilot, and end landed and disarmed with exit status 3."""

from __future__ import annotations

import json
import math
import subprocess
import tomllib

import numpy as np
import pytest
from test_integration import fly_command, start_sitl

from mavquad.analysis.flightlog import read_csv
from mavquad.control.common import ControlOutput
from mavquad.core.frames import tilt_rad
from mavquad.core.vehicle import builtin_vehicles
from mavquad.guard import Guard, GuardLimits
from mavquad.loopback import ROOT, free_udp_port, stop

DT_S = 0.01
TILT_MAX = math.radians(45.0)
EXIT_GUARD = 3
FLY_TIMEOUT_S = 120


def _output(fallback=False, wrench=(13.5, 0.0, 0.0, 0.0)) -> ControlOutput:
    return ControlOutput(np.array(wrench, dtype=float), np.zeros(4), False, fallback)


def _check(guard: Guard, state, ref=None, output=None, jump_m=0.0):
    ref = np.zeros(12) if ref is None else ref
    return guard.check_estimate(state, np.zeros(3), jump_m) or guard.check_flight(
        state, ref, output or _output()
    )


def test_each_check_trips_and_a_good_tick_does_not():
    limits = GuardLimits()
    state = np.zeros(12)
    assert _check(Guard(limits, TILT_MAX, DT_S), state) is None
    nan = state.copy()
    nan[6] = math.nan
    assert "estimate is not finite" in _check(Guard(limits, TILT_MAX, DT_S), nan)
    bad_command = _output(wrench=(math.inf, 0, 0, 0))
    assert "command is not finite" in _check(
        Guard(limits, TILT_MAX, DT_S), state, None, bad_command
    )
    assert "jumped 1.50 m" in _check(Guard(limits, TILT_MAX, DT_S), state, jump_m=1.5)
    assert _check(Guard(limits, TILT_MAX, DT_S), state, jump_m=0.9) is None
    tilted = state.copy()
    tilted[3] = math.radians(66.0)  # 45 + 20 = 65 deg trips
    assert "tilt 66 deg" in _check(Guard(limits, TILT_MAX, DT_S), tilted)
    tilted[3] = math.radians(64.0)
    assert _check(Guard(limits, TILT_MAX, DT_S), tilted) is None


def test_position_error_and_solver_failures_trip_only_when_they_last():
    guard = Guard(GuardLimits(), TILT_MAX, DT_S)
    away = np.zeros(12)
    away[0] = 1.2  # beyond 1 m
    reasons = [_check(guard, away) for _ in range(52)]
    assert reasons[:50] == [None] * 50  # 0.5 s of grace
    assert "position error 1.20 m" in reasons[51]
    assert guard.trip == reasons[51]  # the first reason is kept
    guard = Guard(GuardLimits(), TILT_MAX, DT_S)
    failing = [_check(guard, np.zeros(12), output=_output(fallback=True)) for _ in range(27)]
    assert failing[:25] == [None] * 25 and "solve failed" in failing[26]
    guard = Guard(GuardLimits(), TILT_MAX, DT_S)  # an error that comes and goes does not trip
    for k in range(200):
        state = away if k % 40 < 30 else np.zeros(12)
        assert _check(guard, state) is None


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match="position_error_m must be > 0"):
        GuardLimits(position_error_m=0.0)


def _vehicle_file(tmp_path, **changes) -> str:
    """The default vehicle file with some values changed, for the controller only."""
    assert "default" in builtin_vehicles()
    data = tomllib.loads((ROOT / "mavquad" / "core" / "vehicles" / "default.toml").read_text())
    data.update(changes)
    lines = [f"{k} = {json.dumps(v)}" for k, v in data.items()]
    path = tmp_path / "vehicle.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _flight(tmp_path, sitl_args, fly_args, trajectory="hover"):
    """Fly in lockstep against a real SITL; (completed fly, summary, csv log, SITL stats)."""
    port = free_udp_port()
    stats_file, log_dir = tmp_path / "sitl.json", tmp_path / "log"
    sitl = start_sitl(port, "generic", True, None, "--stats-file", str(stats_file), *sitl_args)
    try:
        done = subprocess.run(
            fly_command(port, log_dir, trajectory, True, *fly_args),
            capture_output=True,
            text=True,
            timeout=FLY_TIMEOUT_S,
            check=False,
        )
    finally:
        stop(sitl)
    stats = json.loads(stats_file.read_text())
    summary = json.loads((log_dir / "summary.json").read_text())
    return done, summary, read_csv(log_dir / "flight.csv"), stats


def _within_bounds_or_tripped(done, summary, log, stats) -> str:
    """The flight stayed inside the guard's bounds and exited 0, or tripped it: handed back,
    landed, disarmed, reason logged, exit 3.  Never out of bounds silently; returns which."""
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    assert not stats["armed"], done.stderr[-3000:]
    if done.returncode == 0:
        error = np.linalg.norm(
            np.column_stack([log[a] - log[f"{a}_ref"] for a in ("x", "y", "z")]), axis=1
        )
        tilts = [tilt_rad(r, p) for r, p in zip(log["roll"], log["pitch"], strict=True)]
        assert summary["outcome"] == "flown"
        # the guard's own bounds, the error judged on the estimate, the log on the truth
        assert np.mean(error > GuardLimits().position_error_m) < 0.05
        assert max(tilts) < TILT_MAX + math.radians(GuardLimits().tilt_margin_deg)
        return "within"
    assert done.returncode == EXIT_GUARD, done.stderr[-3000:]
    assert summary["outcome"] == "guard" and "guard tripped" in summary["outcome_reason"]
    assert "guard tripped" in done.stderr
    assert "the autopilot landed and disarmed the vehicle" in done.stderr
    assert "vehicle: Landed, disarmed" in done.stderr  # by mavquad-sitl's LAND, not by us
    return "tripped"


def test_a_wind_the_vehicle_cannot_hold_trips_the_guard(tmp_path):
    """30 m/s: the drag is about four times the weight."""
    flight = _flight(tmp_path, ("--wind-ned", "30", "0", "0"), ("--duration", "5"))
    assert _within_bounds_or_tripped(*flight) == "tripped"


def test_a_controller_file_with_twice_the_mass_is_refused_before_take_off(tmp_path):
    """Its thrust-to-weight is 1: the plan check knows before take-off that it cannot fly."""
    vehicle = _vehicle_file(tmp_path, mass_kg=2 * 1.38)
    done = subprocess.run(
        fly_command(free_udp_port(), tmp_path / "log", "hover", True, "--vehicle", vehicle),
        capture_output=True,
        text=True,
        timeout=FLY_TIMEOUT_S,
        check=False,
    )
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "cannot fly it" in done.stderr


def test_a_plant_half_again_heavier_than_the_file_stays_within_bounds_or_trips(tmp_path):
    """The vehicle weighs 1.5 times what the controller's file says (thrust-to-weight 1.33)."""
    heavy = _vehicle_file(tmp_path, mass_kg=1.5 * 1.38)
    flight = _flight(tmp_path, ("--vehicle", heavy), ("--duration", "3"))
    assert _within_bounds_or_tripped(*flight) in ("within", "tripped")


def test_without_the_guard_the_wind_is_flown_into(tmp_path):
    """The mutation the wind test must catch: no guard, no hand-back, and the flight leaves the
    bounds (the vehicle is blown away)."""
    done, summary, log, _ = _flight(
        tmp_path, ("--wind-ned", "30", "0", "0"), ("--duration", "2", "--no-guard")
    )
    assert done.returncode != EXIT_GUARD and "guard tripped" not in done.stderr
    assert np.max(np.abs(log["x"] - log["x_ref"])) > 2 * GuardLimits().position_error_m
