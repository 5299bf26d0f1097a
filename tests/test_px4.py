"""`mavquad fly` against PX4 1.15 SITL with SIH physics (../shared/px4), EKF2 height from SIH's
range finder (tests/autopilots.py PX4_OVERRIDES).

One SITL boot serves the module: a demo flight (take-off, step, helix, AUTO.LAND, which
disarms by itself) that is identified from, flown with px4_sih (with the default file the
step tripped the guard in one of five demo flights here: x overshoot 43 %, 1.03 m off), a
take-over of the vehicle hovering on its own, and a flight whose controller is killed in the
air (COM_OF_LOSS_T: PX4 fails safe and lands by itself).  Before them, without a SITL: what
telemetry makes of the messages PX4 sends (ODOMETRY, its reset counter, bit-cast integer
parameters, pre-arm health).
"""

from __future__ import annotations

import math
import struct
import time

import autopilots
import numpy as np
import pytest
from autopilots import PX4
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.core.frames import quaternion_from_euler
from mavquad.mavlink.telemetry import AT_REST_SPEED_MPS, Telemetry
from mavquad.offboard.preflight import RESET_SETTLE_S

flies_px4 = pytest.mark.skipif(PX4.folder() is None, reason=PX4.skip_reason())
FLIGHT_TIMEOUT_S = 240.0  # readiness: ~25 s after the boot, 5-15 s again after a landing
OFFBOARD = 6 << 16  # HEARTBEAT custom_mode, main mode 6
_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


def from_px4(msg):
    """msg as received from PX4 instance 2's autopilot: packed and parsed, with its ids."""
    return mavlink2.MAVLink(None, 9, 9).decode(
        bytearray(msg.pack(mavlink2.MAVLink(None, PX4.system_id, 1)))
    )


def odometry(time_ms, xyz, euler, velocity, child_frame, reset_counter=3):
    return from_px4(
        mavlink2.MAVLink_odometry_message(
            time_ms * 1000,
            mavlink2.MAV_FRAME_LOCAL_NED,
            child_frame,
            *xyz,
            quaternion_from_euler(*euler),
            *velocity,
            0.1,
            0.2,
            0.3,
            [math.nan] * 21,
            [math.nan] * 21,
            reset_counter,
            mavlink2.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            0,
        )
    )


def px4_telemetry() -> Telemetry:
    telemetry = Telemetry(PX4.system_id)
    telemetry.odometry = telemetry.params_bytewise = True
    return telemetry


def test_odometry_is_a_sample_with_ned_velocity():
    telemetry = px4_telemetry()
    ned = mavlink2.MAV_FRAME_LOCAL_NED
    telemetry.handle(odometry(1000, (1.0, 2.0, -3.0), (0.1, -0.2, 1.5), (0.4, 0.5, 0.6), ned))
    state = telemetry.sample.state
    assert state[:6] == pytest.approx([1.0, 2.0, -3.0, 0.1, -0.2, 1.5], abs=1e-6)
    assert state[6:] == pytest.approx([0.4, 0.5, 0.6, 0.1, 0.2, 0.3], abs=1e-6)
    assert telemetry.sample.time_boot_ms == 1000
    # body FRD velocity is turned to NED: facing east, forward is east
    body = mavlink2.MAV_FRAME_BODY_FRD
    telemetry.handle(odometry(1020, (1.0, 2.0, -3.0), (0.0, 0.0, math.pi / 2), (1.0, 0, 0), body))
    assert telemetry.sample.state[6:9] == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)


def test_attitude_and_position_pair_until_the_first_odometry():
    """mavquad-sitl's px4 profile sends no ODOMETRY: its pairs are the samples; PX4's ODOMETRY,
    once it came, is the only source."""
    telemetry = px4_telemetry()

    def pair(ms):
        telemetry.handle(from_px4(mavlink2.MAVLink_attitude_message(ms, 0.1, 0.2, 0.3, 0, 0, 0)))
        telemetry.handle(
            from_px4(mavlink2.MAVLink_local_position_ned_message(ms, 1, 2, 3, 0, 0, 0))
        )

    pair(1000)
    assert telemetry.sample.seq == 1 and telemetry.sample.state[0] == 1.0
    ned = mavlink2.MAV_FRAME_LOCAL_NED
    telemetry.handle(odometry(1010, (5.0, 0.0, -1.0), (0, 0, 0), (0, 0, 0), ned))
    assert telemetry.sample.seq == 2 and telemetry.sample.state[0] == 5.0
    pair(1020)
    assert telemetry.sample.seq == 2


def test_a_reset_counter_change_marks_the_sample_and_is_kept_with_its_step():
    telemetry = px4_telemetry()
    ned = mavlink2.MAV_FRAME_LOCAL_NED
    telemetry.handle(odometry(1000, (0.0, 0.0, -1.0), (0, 0, 0), (0, 0, 0), ned, reset_counter=7))
    telemetry.handle(odometry(1020, (0.0, 0.0, -1.0), (0, 0, 0), (0, 0, 0), ned, reset_counter=7))
    assert not telemetry.sample.reset and telemetry.resets == []
    telemetry.handle(odometry(1040, (0.3, 0.4, -1.0), (0, 0, 0), (0, 0, 0), ned, reset_counter=8))
    assert telemetry.sample.reset
    [reset] = telemetry.resets
    assert (reset.time_boot_ms, reset.counter) == (1040, 8)
    assert reset.step_m == pytest.approx(0.5)
    telemetry.handle(odometry(1060, (0.3, 0.4, -1.0), (0, 0, 0), (0, 0, 0), ned, reset_counter=8))
    assert not telemetry.sample.reset and len(telemetry.resets) == 1


def test_the_estimate_is_at_rest_since_its_last_motion_and_settles_after_a_reset():
    """The take-off waits on at_rest_for_s (a sample moving at AT_REST_SPEED_MPS is not at
    rest; the time at rest counts from the next) and on since_reset_s (vehicle time)."""
    now = [10.0]
    telemetry = Telemetry(PX4.system_id, clock=lambda: now[0])
    telemetry.odometry = True
    ned = mavlink2.MAV_FRAME_LOCAL_NED

    def at(t_s, velocity=(0.0, 0.0, 0.0), reset_counter=3):
        now[0] = t_s
        ms = round(t_s * 1000)
        telemetry.handle(odometry(ms, (0, 0, 0), (0, 0, 0), velocity, ned, reset_counter))
        return telemetry.at_rest_for_s(t_s + 0.1)

    assert at(10.0) == pytest.approx(0.1)  # from the first sample on
    slower = 0.7 * AT_REST_SPEED_MPS
    assert at(10.5, (slower, slower, 0.0)) == pytest.approx(0.6)  # 0.99 of it is at rest
    assert at(11.0, (0.0, AT_REST_SPEED_MPS, 0.0)) is None
    assert at(11.5) == pytest.approx(0.1)
    assert telemetry.since_reset_s() is None
    at(12.0, reset_counter=4)
    assert telemetry.since_reset_s() == 0.0
    at(13.5, reset_counter=4)
    assert telemetry.since_reset_s() == pytest.approx(1.5)


def test_integer_parameters_are_bit_cast_by_px4_not_by_ardupilot():
    bits = struct.unpack("<f", struct.pack("<i", 454671160))[0]  # SIH_LOC_LAT0 as PX4 sends it
    message = mavlink2.MAVLink_param_value_message(
        b"SIH_LOC_LAT0", bits, mavlink2.MAV_PARAM_TYPE_INT32, 900, 1
    )
    telemetry = px4_telemetry()
    telemetry.handle(from_px4(message))
    assert telemetry.parameters["SIH_LOC_LAT0"] == 454671160
    telemetry.params_bytewise = False  # ArduPilot sends the value as a float
    telemetry.handle(from_px4(message))
    assert telemetry.parameters["SIH_LOC_LAT0"] == pytest.approx(bits)
    float_message = mavlink2.MAVLink_param_value_message(
        b"MC_ROLL_P", 6.5, mavlink2.MAV_PARAM_TYPE_REAL32, 900, 2
    )
    telemetry.params_bytewise = True
    telemetry.handle(from_px4(float_message))
    assert telemetry.parameters["MC_ROLL_P"] == 6.5


def test_prearm_readiness_is_the_sys_status_health_bit():
    telemetry = px4_telemetry()
    assert not telemetry.ready_to_arm

    def sys_status(health):
        return from_px4(
            mavlink2.MAVLink_sys_status_message(0, 0, health, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        )

    telemetry.handle(sys_status(0x2220803F))  # measured on PX4 before readiness
    assert not telemetry.ready_to_arm
    telemetry.handle(sys_status(0x3220803F))  # and after
    assert telemetry.ready_to_arm


def test_without_the_prearm_bit_a_standby_heartbeat_is_ready_unless_the_bit_is_present():
    telemetry = px4_telemetry()
    standby = mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 1, 0, mavlink2.MAV_STATE_STANDBY, 3
    )
    telemetry.handle(from_px4(standby))
    assert telemetry.ready_to_arm  # mavquad-sitl: no pre-arm bit, STANDBY when disarmed
    prearm = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
    # ArduPilot marks the bit present: STANDBY from 3 s, arming refused until the bit at 23.5 s
    telemetry.handle(from_px4(mavlink2.MAVLink_sys_status_message(prearm, prearm, 0, *[0] * 10)))
    assert not telemetry.ready_to_arm


def reset_to_arming_s(tlog_path) -> float:
    """PX4's seconds from its last ODOMETRY reset_counter change before arming to the arming."""
    tlog = mavutil.mavlink_connection(str(tlog_path))
    counter = reset_us = odometry_us = None
    while (msg := tlog.recv_match(type=["ODOMETRY", "HEARTBEAT"])) is not None:
        if msg.get_srcSystem() != PX4.system_id or msg.get_srcComponent() != 1:
            continue
        if msg.get_type() == "HEARTBEAT":
            if msg.base_mode & _ARMED and odometry_us is not None:
                assert reset_us is not None, "no reset on the ground"
                return (odometry_us - reset_us) / 1e6
            continue
        if counter is not None and msg.reset_counter != counter:
            reset_us = msg.time_usec
        counter, odometry_us = msg.reset_counter, msg.time_usec
    raise AssertionError("never armed")


@pytest.fixture(scope="module")
def sitl():
    sitl = autopilots.take("px4")
    yield sitl
    sitl.stop()


def heartbeat(client, condition=lambda m: True, timeout: float = 5.0):
    """The next HEARTBEAT of the autopilot (PX4 also relays others') meeting condition."""
    return autopilots.heartbeat(client, PX4, condition, timeout)


@pytest.fixture(scope="module")
def demo(sitl, tmp_path_factory):
    """The demo flown with px4_sih: its log folder, exit status, out, err."""
    log_dir = tmp_path_factory.mktemp("demo")
    proc = autopilots.fly(sitl, log_dir, "--trajectory", "demo")
    return log_dir, *autopilots.finish(proc, FLIGHT_TIMEOUT_S)


@pytest.mark.autopilot
@pytest.mark.slow
@flies_px4
def test_demo_flight_lands_itself(sitl, demo):
    log_dir, code, out, err = demo
    assert code == 0, err
    assert "mavquad: landing: AUTO.LAND: MAV_RESULT_ACCEPTED" in err.splitlines()
    assert "mavquad: the autopilot landed and disarmed the vehicle" in err.splitlines()
    assert "refused" not in err
    flight = autopilots.metrics(log_dir)["flight"]
    assert flight["rmse_m"] < 0.22, out  # measured 0.074 m (take-off, step, helix; rates)
    log = np.genfromtxt(log_dir / "flight.csv", delimiter=",", names=True)
    assert log["z"].min() < -1.5  # the helix climbs from the 1 m take-off
    # armed only once EKF2 had settled after its reset on the ground (its GPS one, here always)
    assert reset_to_arming_s(log_dir / "flight.tlog") >= RESET_SETTLE_S
    client = autopilots.observe(sitl)
    try:
        assert not heartbeat(client).base_mode & _ARMED
    finally:
        client.close()


@pytest.mark.autopilot
@pytest.mark.slow
@flies_px4
def test_the_demo_identifies_the_vehicle_on_px4s_clock(demo):
    """Measured: hover share 0.4906 from 263 steady ticks (m g / 4 SIH_T_MAX 0.4903); on
    demos with the default file 0.497-0.512 from 58-265 (PX4's swing leaves the demo little
    level hover), so 6 %.  The rate loop's fit on PX4's clock (roll and pitch fits 0.89-0.97,
    lags 48-62 ms after 20 ms dead) is what needs the two clocks put on one."""
    log_dir, code, _, err = demo
    assert code == 0, err
    autopilots.check_identified(log_dir, PX4, share_rel=0.06)


AUTO_LOITER = autopilots.PX4_AUTO_LOITER


# After the demo (which needs a PX4 fresh from its boot, for the EKF2 reset it checks) and
# before the killed-controller test: PX4's own take-off after that test's failsafe landing sat
# armed in AUTO.TAKEOFF on the ground for 40 s in CI runs (with a NaN take-off altitude)
@pytest.mark.autopilot
@pytest.mark.slow
@flies_px4
def test_hovering_after_its_own_take_off_refused_then_taken_over(sitl, tmp_path):
    """AUTO.TAKEOFF, then AUTO.LOITER at 2.5 m: --takeover refuse leaves it so (exit 1); then
    mavquad takes it over (no take-off), flies the helix from there, hands it back to
    AUTO.LOITER, still flying (exit 0); the altitude never drops more than MAX_DROP_M."""
    assert autopilots.take_off_own(sitl) > 2.0
    drop_m, summary, err = autopilots.refused_then_taken_over(sitl, tmp_path)
    print(f"PX4 take-over: drop {drop_m * 1e3:.0f} mm, helix {summary['pattern']}")
    assert drop_m <= autopilots.MAX_DROP_M
    assert summary["pattern"]["rmse_m"] < 0.25
    assert "handed back: AUTO.LOITER, still flying" in err
    client = autopilots.observe(sitl)
    try:
        beat = heartbeat(client)
        assert beat.base_mode & _ARMED and beat.custom_mode == AUTO_LOITER
        land = client.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 4, 6, target_system=PX4.system_id)
        assert land.result == mavlink2.MAV_RESULT_ACCEPTED
        heartbeat(client, lambda m: not m.base_mode & _ARMED, timeout=40.0)
    finally:
        client.close()


@pytest.mark.autopilot
@pytest.mark.slow
@flies_px4
def test_killed_controller_fails_safe_and_lands(sitl, tmp_path):
    """No setpoint for COM_OF_LOSS_T (1 s): PX4 leaves OFFBOARD, descends, lands and disarms."""
    killed = autopilots.kill_once_hovering(sitl, tmp_path, FLIGHT_TIMEOUT_S)
    client = autopilots.observe(sitl)
    try:
        # measured: out of OFFBOARD (POSCTL, CRITICAL) 1.5 s after the last setpoint
        failsafe = heartbeat(client, lambda m: m.custom_mode != OFFBOARD, timeout=5.0)
        assert failsafe.base_mode & _ARMED
        assert time.monotonic() - killed < 5.0
        # measured: touchdown 4.5 s, disarmed 8.6 s after the stop
        heartbeat(client, lambda m: not m.base_mode & _ARMED, timeout=25.0)
        position = client.wait("LOCAL_POSITION_NED", timeout=2.0)
        assert abs(position.z) < 0.3  # down on the ground, not lost
    finally:
        client.close()
