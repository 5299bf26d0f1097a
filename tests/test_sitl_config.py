"""SITL configuration, setpoint validation and telemetry helpers, in process."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from mavquad.sim.wind import CompositeWind
from sitl.cli import build_parser
from sitl.config import SitlConfig, build_config, read_toml
from sitl.counters import Counters
from sitl.setpoints import SetpointError, actuator_setpoint, attitude_setpoint
from sitl.simulated_vehicle import build_noise, build_wind
from sitl.streams import EARTH_RADIUS_M, SIM, WALL, Schedule, ned_to_global, statustext_messages
from sitl.throttle import ChangedLines, Throttle


def flags(*argv: str) -> dict:
    values = vars(build_parser().parse_args(argv))
    values.pop("config", None)
    return values


def test_defaults_live_in_the_dataclass():
    config = build_config({}, {})
    assert config == SitlConfig()
    assert config.offboard == "udpout:127.0.0.1:14540" and config.offboard_source_port == 14580
    assert config.gcs == "udpout:127.0.0.1:14550" and config.gcs_source_port == 18570
    assert config.physics_rate_hz == 1000.0 and config.failsafe_timeout_s == 1.0


def test_flags_override_the_file_which_overrides_defaults(tmp_path):
    path = tmp_path / "sitl.toml"
    path.write_text(
        'profile = "px4"\nphysics_rate_hz = 500\nstart_ned = [1, 2, -3]\n'
        "[wind]\nconstant_ned = [1.0, 0.0, 0.0]\n[wind.dryden]\nsigma_scale = 0.5\n"
        "[noise]\nsigma_position_m = 0.1\n"
    )
    config = build_config(
        read_toml(path), flags("--physics-rate-hz", "2000", "--noise-rate-radps", "0.01")
    )
    assert config.profile == "px4"
    assert config.physics_rate_hz == 2000.0
    assert config.start_ned == (1.0, 2.0, -3.0)
    assert config.noise == {"sigma_position_m": 0.1, "sigma_rate_radps": 0.01}
    assert isinstance(build_wind(config), CompositeWind)
    assert build_noise(config).sigmas[0] == 0.1


def test_table_flags_write_into_the_tables():
    config = build_config({}, flags("--wind-ned", "2", "0", "0", "--turbulence-scale", "1"))
    assert config.wind == {"constant_ned": [2.0, 0.0, 0.0], "dryden": {"sigma_scale": 1.0}}
    assert flags("--lockstep")["lockstep"] is True
    assert "lockstep" not in flags()  # absent flags do not override the file


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"speed": 2}, "unknown key"),
        ({"rate_hz": "fast"}, "rate_hz must be float"),
        ({"wind": 3}, "wind must be a table"),
        ({"lockstep": {"a": 1}}, "must be a value"),
        ({"start_ned": [0, 0, 1]}, "start_ned down must be <= 0"),
        ({"start_ned": [0, 0]}, "start_ned must be 3 numbers"),
        ({"home_lat_deg": 91.0}, "home_lat_deg must be in"),
        ({"failsafe_timeout_s": math.nan}, "must be a finite number"),
        ({"physics_rate_hz": 100.0}, "physics_rate_hz must be >="),
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"timesync_from_s": math.nan}, r"timesync_from_s must be >= 0 \(inf: never\)"),
        ({"timesync_from_s": -1.0}, "timesync_from_s must be >= 0"),
    ],
)
def test_bad_configuration_is_one_clear_error(values, message):
    with pytest.raises(ValueError, match=message):
        build_config(values, {})


def test_invalid_toml_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("rate_hz = = 3")
    with pytest.raises(ValueError, match="broken.toml: invalid TOML"):
        read_toml(path)


def actuator_msg(controls, group=0):
    return SimpleNamespace(group_mlx=group, controls=controls, time_usec=1000)


def attitude_msg(mask, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), thrust=0.5):
    return SimpleNamespace(
        type_mask=mask,
        q=q,
        body_roll_rate=rates[0],
        body_pitch_rate=rates[1],
        body_yaw_rate=rates[2],
        thrust=thrust,
        time_boot_ms=10,
    )


@pytest.mark.parametrize(
    ("msg", "kind"),
    [
        (actuator_msg([math.nan, 0, 0, 0.5] + [0] * 4), "nan"),
        (actuator_msg([0, 0, 0, math.inf] + [0] * 4), "nan"),
        (actuator_msg([0, 1.5, 0, 0.5] + [0] * 4), "range"),
        (actuator_msg([0, 0, 0, -0.1] + [0] * 4), "range"),
        (actuator_msg([0, 0, 0, 0.5] + [0] * 4, group=1), "group"),
    ],
)
def test_bad_actuator_setpoints_are_rejected_by_kind(msg, kind):
    with pytest.raises(SetpointError) as info:
        actuator_setpoint(msg)
    assert info.value.kind == kind


def test_good_actuator_setpoint_ignores_controls_beyond_four():
    sp = actuator_setpoint(actuator_msg([0.1, -0.2, 0.3, 0.6, math.nan, 9, 9, 9]))
    assert sp.controls == (0.1, -0.2, 0.3, 0.6)


@pytest.mark.parametrize(
    ("msg", "kind"),
    [
        (attitude_msg(0b111, q=(0.5, 0.0, 0.0, 0.0)), "quaternion"),
        (attitude_msg(0b111, q=(0.0, 0.0, 0.0, 0.0)), "quaternion"),
        (attitude_msg(0b111, q=(math.nan, 0.0, 0.0, 0.0)), "nan"),
        (attitude_msg(128, rates=(math.nan, 0.0, 0.0)), "nan"),
        (attitude_msg(128, rates=(50.0, 0.0, 0.0)), "range"),
        (attitude_msg(0b111, thrust=1.2), "range"),
        (attitude_msg(64 | 0b111), "type_mask"),
        (attitude_msg(128 | 0b111), "type_mask"),
    ],
)
def test_bad_attitude_setpoints_are_rejected_by_kind(msg, kind):
    with pytest.raises(SetpointError) as info:
        attitude_setpoint(msg)
    assert info.value.kind == kind


def test_attitude_setpoint_modes():
    rates = attitude_setpoint(attitude_msg(128 | 4, rates=(0.1, 0.2, math.nan)))
    assert rates.q is None and rates.rates_radps == (0.1, 0.2, 0.0)  # ignored yaw rate: 0
    attitude = attitude_setpoint(attitude_msg(0b111, q=(1.0, 0.0, 0.0, 0.0005)))
    assert attitude.q == pytest.approx((1.0, 0.0, 0.0, 0.0005), abs=1e-6)
    assert math.isclose(sum(c * c for c in attitude.q), 1.0)


def test_schedule_intervals_in_steps_and_seconds():
    schedule = Schedule({30: (100.0, SIM), 0: (1.0, WALL), 105: (0.0, SIM)}, 1000.0)
    assert schedule.due(SIM, 0) == [30]
    assert schedule.next_due(SIM) == 10
    assert schedule.due(SIM, 5) == [] and schedule.due(SIM, 10) == [30]
    assert schedule.due(SIM, 95) == [30] and schedule.next_due(SIM) == 105  # no burst
    schedule.set_interval_us(105, 20_000)
    assert schedule.interval_us(105) == 20_000 and schedule.due(SIM, 96) == [105]
    schedule.set_interval_us(30, -1)
    assert schedule.interval_us(30) == -1 and 30 not in schedule.due(SIM, 200)
    schedule.set_interval_us(30, 0)
    assert schedule.interval_us(30) == 10_000
    assert schedule.due(WALL, 12.5) == [0] and schedule.next_due(WALL) == 13.5


def test_statustext_chunks_long_texts():
    (short,) = statustext_messages(4, "hello", 7)
    assert short.text == "hello" and short.id == 0
    chunks = statustext_messages(4, "x" * 120, 7)
    assert [c.chunk_seq for c in chunks] == [0, 1, 2] and {c.id for c in chunks} == {7}
    assert len(statustext_messages(4, "y" * 100, 8)) == 3  # an exact multiple ends short


def test_flat_earth_conversion():
    lat, lon, alt = ned_to_global(100.0, 0.0, -10.0, 47.0, 8.0, 500.0)
    assert lat == pytest.approx(47.0 + math.degrees(100.0 / EARTH_RADIUS_M))
    assert lon == 8.0 and alt == 510.0
    _, lon, _ = ned_to_global(0.0, 100.0, 0.0, 60.0, 8.0, 0.0)
    assert lon - 8.0 == pytest.approx(2 * math.degrees(100.0 / EARTH_RADIUS_M))


def test_counters_by_what_and_kind():
    counters = Counters()
    counters.reject("command", "other_target")
    counters.reject("setpoint", "nan")
    counters.reject("setpoint", "nan")
    counters.accept("setpoint")
    counters.add("handler_errors")
    assert counters.rejection_lines() == {
        "command": "Rejected commands: other_target=1",
        "setpoint": "Rejected setpoints: nan=2",
    }
    assert counters.summary() == (
        "accepted setpoint=1 | command other_target=1 | setpoint nan=2 | handler_errors=1"
    )
    rejected = counters.as_dict()["rejected"]
    assert rejected == {"command": {"other_target": 1}, "setpoint": {"nan": 2}}


def test_changed_lines_are_due_once_per_period_and_throttle_counts():
    lines = ChangedLines(1.0)
    assert lines.due(0.0, {"a": "x=1"}) == ["x=1"]
    assert lines.due(0.5, {"a": "x=2"}) == []  # too soon
    assert lines.due(1.0, {"a": "x=2", "b": "y=1"}) == ["x=2", "y=1"]
    assert lines.due(5.0, {"a": "x=2", "b": "y=1"}) == []  # nothing changed
    throttle = Throttle(2, 1.0)
    assert [throttle.allow(t) for t in (0.0, 0.1, 0.2, 1.0)] == [True, True, False, True]
