"""mavquad-sitl as a real subprocess on 127.0.0.1 UDP, driven with pymavlink."""

from __future__ import annotations

import math
import socket
import subprocess
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from sitl_harness import HOVER_THRUST, Client, start

from mavquad.core.vehicle import load_vehicle
from mavquad.loopback import ROOT, free_udp_port, sitl_command, sitl_links
from sitl.autopilot import gains_for_vehicle

ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
PX4_POSCTL, PX4_OFFBOARD = 3 << 16, 6 << 16
PX4_LOITER, PX4_LAND = 4 << 16 | 3 << 24, 4 << 16 | 6 << 24
GENERIC_EXTERNAL, GENERIC_HOLD, GENERIC_LAND = 1, 2, 3
GAINS = gains_for_vehicle(load_vehicle())


@pytest.fixture(scope="module")
def generic(tmp_path_factory):
    """One generic-profile SITL shared by the tests that never arm it."""
    sitl, client = start(tmp_path_factory.mktemp("generic"))
    yield sitl, client
    client.close()
    assert sitl.stop() == 0, sitl.log()


def actuator(client: Client, thrust: float, time_usec: int = 0, roll: float = 0.0):
    client.mav.set_actuator_control_target_send(
        time_usec, 0, 1, 1, [roll, 0.0, 0.0, thrust, 0.0, 0.0, 0.0, 0.0]
    )


def at_time(time_boot_ms: int):
    return lambda msg: msg.time_boot_ms == time_boot_ms


def level_attitude(client: Client, thrust: float) -> None:
    client.mav.set_attitude_target_send(0, 1, 1, 0b111, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, thrust)


# --- one shared generic SITL -----------------------------------------------------------------


def test_generic_heartbeat_identity(generic):
    _, client = generic
    hb = client.wait("HEARTBEAT", timeout=3)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & ARMED
    assert hb.custom_mode == 0 and hb.system_status == mavlink2.MAV_STATE_STANDBY


def test_telemetry_rates(generic):
    """Exact counts per simulated second, and simulated time keeps up with the wall clock."""
    _, client = generic
    start_wall = time.monotonic()
    first = client.wait("ATTITUDE", timeout=3)
    messages = client.collect(2.2)
    wall_s = time.monotonic() - start_wall
    window = (first.time_boot_ms, first.time_boot_ms + 2000)

    def count(kind):
        return sum(
            1 for m in messages if m.get_type() == kind and window[0] < m.time_boot_ms <= window[1]
        )

    assert count("ATTITUDE") == 200
    assert count("ATTITUDE_QUATERNION") == 200
    assert count("LOCAL_POSITION_NED") == 100
    assert count("GLOBAL_POSITION_INT") == 20
    last = max(m.time_boot_ms for m in messages if m.get_type() == "ATTITUDE")
    assert 0.7 < (last - first.time_boot_ms) / 1000 / wall_s < 1.3
    for kind in ("HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE"):
        assert 1 <= sum(m.get_type() == kind for m in messages) <= 4, kind
    assert "HIGHRES_IMU" not in {m.get_type() for m in messages}  # only when requested
    status = next(m for m in messages if m.get_type() == "SYS_STATUS")
    assert 14000 < status.voltage_battery < 17000 and status.battery_remaining == 100
    state = next(m for m in messages if m.get_type() == "EXTENDED_SYS_STATE")
    assert state.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
    gpi = next(m for m in messages if m.get_type() == "GLOBAL_POSITION_INT")
    assert gpi.lat == round(47.397742e7) and gpi.alt == 488000 and gpi.relative_alt == 0


def test_set_message_interval_changes_a_rate(generic):
    _, client = generic
    ack = client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 50_000)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    ack = client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 20_000)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    messages = client.collect(1.0)
    times = [m.time_boot_ms for m in messages if m.get_type() == "LOCAL_POSITION_NED"]
    assert {b - a for a, b in zip(times[1:], times[2:], strict=False)} == {50}
    imu = [m for m in messages if m.get_type() == "HIGHRES_IMU"]
    assert 35 <= len(imu) <= 60
    assert imu[-1].zacc == pytest.approx(-9.80665, abs=0.01)  # at rest: specific force up
    assert imu[-1].xacc == pytest.approx(0.0, abs=0.01)
    ack = client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 0)  # back to default
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    ack = client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 105, -1)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    ack = client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)
    assert ack.result == mavlink2.MAV_RESULT_DENIED


def test_request_message_autopilot_version(generic):
    _, client = generic
    since = client.mark()
    ack = client.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    version = client.wait("AUTOPILOT_VERSION", since=since, timeout=2)
    assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    since = client.mark()
    ack = client.command(mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    client.wait("AUTOPILOT_VERSION", since=since, timeout=2)
    since = client.mark()
    ack = client.command(mavlink2.MAV_CMD_GET_HOME_POSITION)  # as MAVProxy polls it
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    client.wait("HOME_POSITION", since=since, timeout=2)


def test_parameters_are_listed_read_and_read_only(generic):
    """As QGroundControl and MAVProxy fetch them: the list, one by name, one by index; an
    unknown name gets no answer; PARAM_SET is refused and answered with the value as it is."""
    _, client = generic
    expected = dict(zip(("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P"), GAINS.attitude_p, strict=True))
    since = client.mark()
    client.mav.param_request_list_send(1, 1)
    client.wait("PARAM_VALUE", lambda m: m.param_index == 3, since=since, timeout=3)
    listed = {m.param_id: m for m in client.history[since:] if m.get_type() == "PARAM_VALUE"}
    assert set(listed) == {"MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P", "COM_OF_LOSS_T"}
    assert all(m.param_count == 4 for m in listed.values())
    for name, value in expected.items():
        assert listed[name].param_value == pytest.approx(value, rel=1e-6)
    since = client.mark()
    client.mav.param_request_read_send(1, 1, b"MC_YAW_P", -1)
    client.mav.param_request_read_send(1, 1, b"", 0)
    client.wait("PARAM_VALUE", lambda m: m.param_id == "MC_YAW_P", since=since, timeout=3)
    client.wait("PARAM_VALUE", lambda m: m.param_id == "MC_ROLL_P", since=since, timeout=3)
    before_unknown = client.mark()
    client.mav.param_request_read_send(1, 1, b"NO_SUCH_P", -1)
    client.mav.param_set_send(1, 1, b"MC_ROLL_P", 99.0, mavlink2.MAV_PARAM_TYPE_REAL32)
    kept = client.wait("PARAM_VALUE", since=before_unknown, timeout=3)
    assert kept.param_id == "MC_ROLL_P"
    assert kept.param_value == pytest.approx(expected["MC_ROLL_P"], rel=1e-6)
    client.wait("STATUSTEXT", lambda m: "read-only" in m.text, since=since, timeout=3)
    answers = [m for m in client.history[before_unknown:] if m.get_type() == "PARAM_VALUE"]
    assert answers == [kept]  # the unknown name got no answer, under any name


def test_mission_lists_are_empty(generic):
    """What QGroundControl fetches on connect: no mission, fence or rally items (offboard)."""
    _, client = generic
    for mission_type in (0, 1, 2):
        since = client.mark()
        client.mav.mission_request_list_send(1, 1, mission_type)
        count = client.wait("MISSION_COUNT", since=since, timeout=3)
        assert (count.count, count.mission_type, count.target_system) == (0, mission_type, 255)


def test_unknown_command_is_unsupported_and_others_are_ignored(generic):
    _, client = generic
    ack = client.command(mavlink2.MAV_CMD_DO_FLIGHTTERMINATION, 1)
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
    ack = client.command(31999)
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
    with pytest.raises(AssertionError):
        client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=7, timeout=0.5)
    hb = client.wait("HEARTBEAT", timeout=3)
    assert not hb.base_mode & ARMED


def test_nan_setpoint_is_rejected_and_counted(generic):
    sitl, client = generic
    since = client.mark()
    client.mav.set_actuator_control_target_send(0, 0, 1, 1, [math.nan, 0, 0, 0.5, 0, 0, 0, 0])
    text = client.wait("STATUSTEXT", lambda m: "nan=1" in m.text, timeout=3, since=since)
    assert text.severity == mavlink2.MAV_SEVERITY_WARNING
    actuator(client, 1.5)  # out of range
    client.wait("STATUSTEXT", lambda m: "range=1" in m.text, timeout=3)
    assert "Rejected setpoints: nan=1" in sitl.log()


def test_hostile_input_never_stops_the_daemon(generic):
    _, client = generic
    address = client.sitl_address
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(b"\xfd\xff\x00\x00\x00\x01\x01\x4c\x00\x00" + b"\x00" * 5, address)  # short
        raw.sendto(bytes(range(256)) * 4, address)
        raw.sendto(b"\xfe\x21" + b"\xff" * 40, address)  # MAVLink 1 junk
        mav = mavlink2.MAVLink(None, 66, 1)
        hostile = [
            mav.command_long_encode(1, 1, 400, 0, math.nan, math.inf, 0, 0, 0, 0, 0),
            mav.command_long_encode(1, 1, 176, 0, math.nan, 1e30, -1e30, 0, 0, 0, 0),
            mav.command_long_encode(1, 1, 512, 0, 1e30, 0, 0, 0, 0, 0, 0),
            mav.command_long_encode(1, 1, 511, 0, 30, math.nan, 0, 0, 0, 0, 0),
            mav.command_int_encode(1, 1, 6, 22, 0, 0, math.nan, 0, 0, 0, 0, 0, math.inf),
            mav.set_attitude_target_encode(0, 1, 1, 0, [0.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5),
            mav.set_actuator_control_target_encode(0, 3, 1, 1, [0.1] * 8),
        ]
        for msg in hostile:
            raw.sendto(msg.pack(mav), address)
        raw.settimeout(2.0)
        acks = set()
        deadline = time.monotonic() + 2.0
        while len(acks) < 5 and time.monotonic() < deadline:  # the raw sender is answered too
            for reply in mav.parse_buffer(raw.recv(4096)) or []:
                if reply.get_type() == "COMMAND_ACK":
                    acks.add((reply.command, reply.result))
    assert {c for c, _ in acks} == {400, 176, 512, 511, 22}
    assert all(result != mavlink2.MAV_RESULT_ACCEPTED for _, result in acks)
    hb = client.wait("HEARTBEAT", timeout=3)
    assert not hb.base_mode & ARMED
    client.wait("ATTITUDE", timeout=1)


# --- one SITL each ---------------------------------------------------------------------------


def test_generic_arm_then_thrust_above_hover_lifts(tmp_path):
    sitl, client = start(tmp_path)
    try:
        ack = client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        hb = client.wait("HEARTBEAT", lambda m: m.base_mode & ARMED, timeout=2)
        assert hb.system_status == mavlink2.MAV_STATE_ACTIVE
        client.wait(
            "LOCAL_POSITION_NED",
            lambda m: m.z < -0.3,
            timeout=3,
            every=lambda: actuator(client, HOVER_THRUST + 0.1),
        )
        client.wait(
            "HEARTBEAT",
            lambda m: m.custom_mode == GENERIC_EXTERNAL,
            timeout=2,
            since=0,
        )
        state = client.wait(
            "EXTENDED_SYS_STATE", timeout=2, every=lambda: actuator(client, HOVER_THRUST)
        )
        assert state.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
        ack = client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        assert ack.result == mavlink2.MAV_RESULT_DENIED  # not in the air
    finally:
        client.close()
        assert sitl.stop() == 0


def test_generic_failsafe_holds_then_lands_then_disarms(tmp_path):
    sitl, client = start(
        tmp_path,
        "--start-ned",
        "0",
        "0",
        "-1.5",
        "--hold-before-land-s",
        "1",
        "--speed-factor",
        "2",
    )
    try:
        hb = client.wait("HEARTBEAT", timeout=3)
        assert hb.base_mode & ARMED and hb.custom_mode == GENERIC_HOLD  # airborne start
        since = client.mark()
        client.wait(
            "HEARTBEAT",
            lambda m: m.custom_mode == GENERIC_EXTERNAL,
            timeout=3,
            every=lambda: actuator(client, HOVER_THRUST),
        )
        hold = client.wait("HEARTBEAT", lambda m: m.custom_mode == GENERIC_HOLD, timeout=3)
        assert hold.system_status == mavlink2.MAV_STATE_CRITICAL
        land = client.wait("HEARTBEAT", lambda m: m.custom_mode == GENERIC_LAND, timeout=4)
        assert land.system_status == mavlink2.MAV_STATE_CRITICAL
        client.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 4, timeout=2)  # LANDING
        off = client.wait("HEARTBEAT", lambda m: not m.base_mode & ARMED, timeout=8)
        assert off.system_status == mavlink2.MAV_STATE_STANDBY
        position = client.wait("LOCAL_POSITION_NED", timeout=1)
        assert position.z == pytest.approx(0.0, abs=0.01)
        texts = [m.text for m in client.history[since:] if m.get_type() == "STATUSTEXT"]
        assert any("Failsafe" in t for t in texts) and "Landed, disarmed" in texts
    finally:
        client.close()
        assert sitl.stop() == 0


def test_px4_offboard_switch_arm_fly_and_failsafe(tmp_path):
    sitl, client = start(
        tmp_path, "--profile", "px4", "--hold-before-land-s", "1", "--speed-factor", "2"
    )
    try:
        hb = client.wait("HEARTBEAT", timeout=3)
        assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4 and hb.custom_mode == PX4_POSCTL
        since = client.mark()
        ack = client.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6)
        assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        client.wait("STATUSTEXT", lambda m: "Offboard" in m.text, timeout=2, since=since)
        # stream at 50 Hz wall (25 Hz simulated) for a little over a simulated second
        client.collect(0.7, every=lambda: level_attitude(client, 0.0))
        ack = client.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        level_attitude(client, 0.0)
        ack = client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        client.wait(
            "HEARTBEAT",
            lambda m: m.base_mode & ARMED and m.custom_mode == PX4_OFFBOARD,
            timeout=2,
            every=lambda: level_attitude(client, 0.0),
        )
        client.wait(
            "LOCAL_POSITION_NED",
            lambda m: m.z < -1.0,
            timeout=4,
            every=lambda: level_attitude(client, HOVER_THRUST + 0.1),
        )
        hold = client.wait("HEARTBEAT", lambda m: m.custom_mode == PX4_LOITER, timeout=3)
        assert hold.system_status == mavlink2.MAV_STATE_CRITICAL
        client.wait("HEARTBEAT", lambda m: m.custom_mode == PX4_LAND, timeout=3)
        client.wait("HEARTBEAT", lambda m: not m.base_mode & ARMED, timeout=10)
        attitude = client.wait("ATTITUDE", timeout=1)
        assert abs(attitude.roll) < 0.01 and abs(attitude.pitch) < 0.01
    finally:
        client.close()
        assert sitl.stop() == 0


def test_lockstep_advances_one_period_per_echo(tmp_path):
    sitl, client = start(tmp_path, "--lockstep", "--rate-hz", "100")
    try:
        tick = client.wait("ATTITUDE", timeout=3)
        # echo until locked (a slow start may have let the timeout run time on its own)
        for _ in range(20):
            actuator(client, 0.0, tick.time_boot_ms * 1000)
            tick = client.wait("ATTITUDE", lambda m, t=tick.time_boot_ms: m.time_boot_ms > t)
        steps = []
        for _ in range(50):
            since = client.mark()
            actuator(client, 0.0, tick.time_boot_ms * 1000)
            new = client.wait("ATTITUDE", timeout=1, since=since)
            client.wait("LOCAL_POSITION_NED", at_time(new.time_boot_ms), timeout=1, since=since)
            steps.append(new.time_boot_ms - tick.time_boot_ms)
            tick = new
        assert set(steps) == {10}
        # no echo (and one with the wrong time) for 0.5 s: time stands still
        actuator(client, 0.0, (tick.time_boot_ms - 10) * 1000)
        quiet = client.collect(0.5)
        assert not [m for m in quiet if m.get_type() == "ATTITUDE"]
        actuator(client, 0.0, tick.time_boot_ms * 1000)
        new = client.wait("ATTITUDE", timeout=1)
        assert new.time_boot_ms == tick.time_boot_ms + 10
        # no echo past --lockstep-timeout-s: time runs on the wall clock, tick by tick
        later = client.collect(2.0)
        ticks = [m.time_boot_ms for m in later if m.get_type() == "ATTITUDE"]
        assert ticks and ticks[0] == new.time_boot_ms + 10
        assert {b - a for a, b in zip(ticks, ticks[1:], strict=False)} == {10}
        assert len(ticks) >= 60  # about 100 per wall second once the 1 s timeout passed
        heartbeats = [m for m in client.history if m.get_type() == "HEARTBEAT"]
        assert len(heartbeats) >= 3  # the heartbeat stays on the wall clock
    finally:
        client.close()
        assert sitl.stop() == 0


def test_lockstep_running_free_behind_real_time_still_answers_commands(tmp_path):
    """No controller echoes, and at 1000x real time the plant cannot keep up: the loop ticks
    back to back, and must still read its links between ticks (it once read them only when it
    gave up catching up, every MAX_LAG_S, so that an arming went unanswered for seconds)."""
    # 10 Hz ticks of 100 physics steps: behind real time, yet few enough messages that a
    # client on a loaded machine reads them all (at 100 Hz its ack was lost in the flood)
    sitl, client = start(tmp_path, "--lockstep", "--speed-factor", "1000", "--rate-hz", "10")
    try:
        client.wait("ATTITUDE", timeout=3)
        client.collect(1.5)  # past --lockstep-timeout-s: time runs free
        latencies_s = []
        for _ in range(10):
            sent = time.monotonic()
            ack = client.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 148)
            assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
            latencies_s.append(time.monotonic() - sent)
        # measured 5-6 ms; reading links only every MAX_LAG_S (0.25 s) gave 0.26 s: the bound
        # sits between the two, not at 3x the first, so that a loaded test machine passes
        assert sorted(latencies_s)[5] < 0.03, latencies_s
    finally:
        client.close()
        assert sitl.stop() == 0


@pytest.mark.parametrize(
    ("args", "files", "message"),
    [
        (["--vehicle", "nope"], {}, "unknown vehicle"),
        (["--vehicle", "{tmp}/heavy.toml"], {"heavy.toml": "neg"}, "mass_kg must be > 0"),
        (["--config", "{tmp}/bad.toml"], {"bad.toml": "rate_hz = [1"}, "invalid TOML"),
        (["--config", "{tmp}/keys.toml"], {"keys.toml": "speed = 2"}, "unknown key"),
        (["--offboard", "zmq:1.2.3.4:5"], {}, "bad connection string"),
        (["--rate-hz", "-5"], {}, "rate_hz must be > 0"),
        (["--profile", "ardupilot"], {}, "profile must be one of"),
        (["--no-such-flag"], {}, "unrecognized arguments"),
        (["--offboard-source-port", "{busy}"], {}, "address already in use"),
    ],
)
def test_bad_arguments_exit_nonzero_with_one_line(tmp_path, args, files, message):
    vehicle = (ROOT / "mavquad" / "core" / "vehicles" / "default.toml").read_text()
    for name, content in files.items():
        text = vehicle.replace("mass_kg = 1.38", "mass_kg = -1.38") if content == "neg" else content
        (tmp_path / name).write_text(text)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("0.0.0.0", 0))
        port = str(busy.getsockname()[1])
        argv = [a.format(tmp=tmp_path, busy=port) for a in args]
        base = sitl_links(free_udp_port())
        if "--offboard" in argv:
            base = ["--gcs", "none"]
        result = subprocess.run(
            sitl_command(*base, *argv), cwd=ROOT, capture_output=True, text=True, timeout=30
        )
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert message in lines[0] and "Traceback" not in result.stderr
