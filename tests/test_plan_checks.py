"""Plans are checked before take-off: a waypoint file is read field by field, no point lies
below home, every pattern stays within the vehicle's limits, and each refusal is one line."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mavquad.control.config import ControllerConfig
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import load_vehicle
from mavquad.estimation.kalman import MEASURED_POSE, NoiseLevels
from mavquad.planning.feasibility import ROTOR_SHARE_MAX, Limits, fastest_feasible_duration
from mavquad.planning.missions import pattern_segments
from mavquad.planning.trajectories import PlanError, SmoothMove, Waypoints, mission
from mavquad.planning.waypoints import read_waypoints
from mavquad.sim.physics import Plant
from mavquad.sim.runner import fly
from mavquad.sim.sensors import SensorNoise

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "waypoints.toml"
VEHICLE = load_vehicle()
CONFIG = ControllerConfig()
LIMITS = CONFIG.plan_limits
MAVQUAD = Path(sys.executable).parent / "mavquad"
CLI_TIMEOUT_S = 60.0  # a refusal takes about 2 s (imports, the plan check); a wait for a
# heartbeat would take the 120 s asked for below: the check must come before the vehicle


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "plan.toml"
    path.write_text(text)
    return path


def test_the_example_file_is_a_plan_the_vehicle_can_fly():
    [segment] = pattern_segments(f"waypoints:{EXAMPLE}", VEHICLE, LIMITS)
    waypoints = segment.trajectory
    assert isinstance(waypoints, Waypoints) and len(waypoints.points) == 5
    assert waypoints.speed_mps == 1.5
    plan = mission([segment], np.zeros(3), 0.0, 1.0)
    start, end = plan.span_s(segment.name)
    # the first point is where the take-off ends; the third 0.5 m higher, 2 m north and east
    at = plan.sample(np.array([start, start + waypoints.segments[1].t_start_s]))
    np.testing.assert_allclose(at.pos, [[0, 0, -1], [2, 0, -1]], atol=1e-9)
    np.testing.assert_allclose(plan.sample(np.array([end])).pos[0], [0, 0, -1], atol=1e-9)


BAD_FILES = {
    "speed is text": ('points_ned = [[0, 0, 0], [1, 0, 0]]\nspeed_mps = "fast"\n', "speed_mps"),
    "speed is a bool": ("points_ned = [[0, 0, 0], [1, 0, 0]]\nspeed_mps = true\n", "speed_mps"),
    "speed is zero": ("points_ned = [[0, 0, 0], [1, 0, 0]]\nspeed_mps = 0\n", "speed_mps"),
    "speed is inf": ("points_ned = [[0, 0, 0], [1, 0, 0]]\nspeed_mps = inf\n", "speed_mps"),
    "dwell below 0": ("points_ned = [[0, 0, 0], [1, 0, 0]]\ndwell_s = -1\n", "dwell_s"),
    "two numbers": ("points_ned = [[0, 0, 0], [1, 0]]\n", r"points_ned\[1\]"),
    "a nan": ("points_ned = [[0, 0, 0], [1, nan, 0]]\n", r"points_ned\[1\]"),
    "one point": ("points_ned = [[0, 0, 0]]\n", "points_ned"),
    "not a list": ('points_ned = "north"\n', "points_ned"),
    "no points": ("speed_mps = 1\n", "missing points_ned"),
    "a misspelt field": ("points_ned = [[0, 0, 0], [1, 0, 0]]\nspeed = 2\n", "unknown field speed"),
    "not TOML": ("points_ned = [[0, 0, 0], [1, 0, 0]\n", "not TOML"),
    "below home": ("points_ned = [[0, 0, 0], [1, 0, 5]]\nspeed_mps = 2\n", r"points_ned\[1\]"),
}


@pytest.mark.parametrize("case", BAD_FILES)
def test_a_bad_file_is_one_line_naming_the_file_and_the_field(tmp_path, case):
    text, field = BAD_FILES[case]
    path = write(tmp_path, text)
    with pytest.raises(PlanError, match=field) as raised:
        pattern_segments(f"waypoints:{path}", VEHICLE, LIMITS)
    message = str(raised.value)
    assert message.startswith(f"waypoint file {path}: ") and "\n" not in message


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(PlanError, match=f"waypoint file {tmp_path / 'none.toml'}: No such file"):
        read_waypoints(tmp_path / "none.toml", 1.0)


def test_a_point_below_home_is_refused_with_its_index_and_value(tmp_path):
    path = write(tmp_path, "points_ned = [[0, 0, 0], [1, 0, 5]]\nspeed_mps = 2\n")
    with pytest.raises(PlanError, match=r"points_ned\[1\] = \[1, 0, 5\] is 4 m below home"):
        read_waypoints(path, 1.0)


def test_below_home_is_measured_from_the_take_off_height(tmp_path):
    """The first point is where the take-off ends: a point as deep below it as the take-off is
    high is at home (flown); any deeper is under it (refused)."""
    path = write(tmp_path, "points_ned = [[0, 0, -1], [0, 0, 1], [0, 0, 0]]\n")
    assert len(read_waypoints(path, 2.0).points) == 3
    with pytest.raises(PlanError, match=r"points_ned\[1\] = \[0, 0, 1\] is 0.5 m below home"):
        read_waypoints(path, 1.5)


@given(
    st.one_of(
        st.text(max_size=5),
        st.booleans(),
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-(10**6), 10**6),
        st.lists(st.integers(-3, 3), max_size=4),
    )
)
def test_any_speed_value_is_flown_or_refused_in_one_line(value):
    """Whatever a file holds for speed_mps: a plan, or a PlanError naming the field."""
    literal = json.dumps(value) if isinstance(value, str | bool) else repr(value)
    with tempfile.TemporaryDirectory() as folder:  # a fresh file per example, not a fixture
        path = Path(folder) / "w.toml"
        path.write_text(f"points_ned = [[0, 0, 0], [1, 0, 0]]\nspeed_mps = {literal}\n")
        try:
            waypoints = read_waypoints(path, 1.0)
        except PlanError as exc:
            assert "\n" not in str(exc) and ("speed_mps" in str(exc) or "not TOML" in str(exc))
        else:
            assert waypoints.speed_mps == value and value > 0 and math.isfinite(value)


def test_a_plan_too_fast_is_refused_with_the_fastest_speed_it_can_fly(tmp_path):
    """The issue's 50 m/s over 100 m: refused on tilt, and the speed offered flies, while a
    tenth more does not."""
    path = write(tmp_path, "points_ned = [[0, 0, 0], [100, 0, 0]]\nspeed_mps = 50\n")
    with pytest.raises(PlanError) as raised:
        pattern_segments(f"waypoints:{path}", VEHICLE, LIMITS)
    message = str(raised.value)
    assert message.startswith(f"waypoint file {path}: the move from points_ned[0] to ")
    assert "of tilt (limit 42°" in message and "\n" not in message
    fastest = float(message.rsplit("speed_mps = ", 1)[1].removesuffix(" or less"))
    assert 5 < fastest < 50
    write(tmp_path, f"points_ned = [[0, 0, 0], [100, 0, 0]]\nspeed_mps = {fastest}\n")
    pattern_segments(f"waypoints:{path}", VEHICLE, LIMITS)
    write(tmp_path, f"points_ned = [[0, 0, 0], [100, 0, 0]]\nspeed_mps = {1.1 * fastest}\n")
    with pytest.raises(PlanError, match="of tilt"):
        pattern_segments(f"waypoints:{path}", VEHICLE, LIMITS)


def test_a_weak_vehicle_cannot_take_off_within_the_limits():
    """Thrust-to-weight 1.05: hovering takes 95 % of each rotor, and the climb more."""
    weak = replace(VEHICLE, motor_speed_max_radps=652.0)
    assert weak.thrust_to_weight == pytest.approx(1.05, abs=0.01)
    refusal = r"trajectory hover: its takeoff needs 1\d\d% of the rotors' total thrust \(limit 92"
    with pytest.raises(PlanError, match=refusal):
        pattern_segments("hover", weak, LIMITS)


@pytest.mark.parametrize("name", ["hover", "step", "line", "helix", "figure8", "demo"])
def test_the_built_in_patterns_pass_on_the_default_vehicle(name):
    assert pattern_segments(name, VEHICLE, LIMITS)  # checked inside; raises if not flyable


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('points_ned = [[0, 0, 0], [1, 0, 0]]\nspeed_mps = "fast"\n', "speed_mps must be"),
        ("points_ned = [[0, 0, 0], [1, 0]]\n", r"points_ned[1] must be three numbers"),
        ("points_ned = [[0, 0, 0], [1, 0, 5]]\nspeed_mps = 2\n", "points_ned[1] = [1, 0, 5]"),
        ("points_ned = [[0, 0, 0], [100, 0, 0]]\nspeed_mps = 50\n", "fix: speed_mps = "),
    ],
)
def test_mavquad_fly_refuses_a_bad_plan_before_looking_for_a_vehicle(tmp_path, text, expected):
    path = write(tmp_path, text)
    log_dir = tmp_path / "log"
    proc = subprocess.run(
        [MAVQUAD, "fly", "--trajectory", f"waypoints:{path}", "--log", str(log_dir)]
        + ["--connect", "udpin:127.0.0.1:0", "--heartbeat-timeout-s", "120"],
        capture_output=True,
        text=True,
        timeout=CLI_TIMEOUT_S,
        cwd=tmp_path,
    )
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"mavquad: error: waypoint file {path}: ")
    assert expected in lines[0]
    assert not log_dir.exists()  # refused before the flight made its log folder


def test_the_rotor_margin_keeps_the_feedback_off_the_rotor_limits():
    """A 2 m climb shaped to ROTOR_SHARE_MAX, flown in process by LQR under the noise
    experiment's sensor noise, saturates no rotor on three seeds; shaped to 0.95 (what the
    README said), it saturates on each.  (-s prints the rotors' peaks: the feedback's share.)"""
    noisy = replace(
        CONFIG,
        controller="lqr",
        noise=NoiseLevels(
            position_m=0.02, attitude_rad=math.radians(0.5), force_walk_n_per_sqrt_s=0.1
        ),
        measured=MEASURED_POSE,
    )
    mixer = Mixer.for_vehicle(VEHICLE)
    saturated_ticks = {}
    for share in (ROTOR_SHARE_MAX, 0.95):
        limits = Limits(math.radians(42), share)
        duration = fastest_feasible_duration(VEHICLE, np.zeros(3), [0, 0, -2], limits)
        climb = SmoothMove(np.zeros(3), [0, 0, -2], duration, t_start_s=1.0)  # filter settled
        for seed in range(3):
            sensors = SensorNoise(
                sigma_position_m=0.02, sigma_attitude_rad=math.radians(0.5), seed=seed
            )
            plant = Plant(VEHICLE, None, state=np.zeros(12), ground_z_ned_m=10.0)
            result = fly(VEHICLE, plant, noisy, climb, duration + 2.0, sensors)
            assert result.trip is None, result.trip  # a trip would cut the log it counts
            log = result.log
            wrench = np.vstack([log["thrust_n"], log["tau_x"], log["tau_y"], 0 * log["tau_z"]])
            demand = mixer.rotor_thrusts(wrench) / VEHICLE.motor_thrust_max_n
            print(f"shaped to {share:.2f}, seed {seed}: rotors asked up to {demand.max():.3f}")
            saturated_ticks[share, seed] = int(log["saturated"].sum())
    assert all(saturated_ticks[ROTOR_SHARE_MAX, seed] == 0 for seed in range(3)), saturated_ticks
    assert all(saturated_ticks[0.95, seed] > 0 for seed in range(3)), saturated_ticks
