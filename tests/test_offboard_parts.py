"""The pieces of `mavquad fly` without sockets: missions, output adapters, telemetry, CSV."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.analysis.flightlog import read_csv
from mavquad.control.common import ControlOutput
from mavquad.control.config import ControllerConfig, load_controller_config
from mavquad.core.dynamics import hover_wrench
from mavquad.core.frames import quaternion_from_euler
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import load_vehicle
from mavquad.mavlink.telemetry import LANDED_HOLD_S, STALE_S, Telemetry
from mavquad.offboard.flight import estimator_settings
from mavquad.offboard.outputs import autopilot_for, make_output
from mavquad.offboard.recorder import FLUSH_PERIOD_S, CsvRecorder
from mavquad.offboard.states import State, StateLog
from mavquad.planning.missions import pattern_segments
from mavquad.planning.trajectories import (
    LANDING_BELOW_M,
    Helix,
    Segment,
    Sequence,
    SmoothMove,
    Waypoints,
    eased_time,
    mission,
)
from sitl.autopilot import AttitudeController, gains_for_vehicle

VEHICLE = load_vehicle("default")
CONFIG = ControllerConfig()
PERIOD_S = 1.0 / CONFIG.rate_hz
LIMITS = CONFIG.plan_limits
MAV = mavlink2.MAVLink(None, 1, 1)  # an autopilot's codec, to build its messages


def derivative_errors(trajectory, t_end: float, dt: float = 1e-4) -> list[float]:
    """Largest |numerical derivative - given derivative| of pos->vel, vel->acc, acc->jerk."""
    t = np.arange(0.0, t_end, dt)
    s = trajectory.sample(t)
    pairs = ((s.pos, s.vel), (s.vel, s.acc), (s.acc, s.jerk))
    return [float(np.abs(np.gradient(a, dt, axis=0) - b)[2:-2].max()) for a, b in pairs]


# --- trajectories ------------------------------------------------------------------------------


@given(st.floats(0.5, 20.0), st.floats(0.01, 0.5))
def test_eased_time_starts_and_ends_at_rest(duration_s, ease_share):
    ease_s = ease_share * duration_s
    sigma, d1, d2, d3 = eased_time(np.array([0.0, duration_s / 2, duration_s]), duration_s, ease_s)
    assert sigma[0] == 0.0 and sigma[2] == pytest.approx(duration_s - ease_s)
    assert d1[0] == d1[2] == 0.0 and d2[0] == pytest.approx(0.0, abs=1e-9)
    assert d3[0] == pytest.approx(0.0, abs=1e-9) and d2[2] == pytest.approx(0.0, abs=1e-9)
    if 2 * ease_s < duration_s:
        assert d1[1] == 1.0


def test_an_eased_helix_joins_at_rest_and_keeps_its_derivatives():
    segment = Segment(Helix(np.zeros(3)), 8.0, 2.0)
    ends = segment.sample(np.array([0.0, 8.0]))
    for part in (ends.vel, ends.acc, ends.jerk):
        assert np.allclose(part, 0.0, atol=1e-9)
    assert max(derivative_errors(segment, 8.0)) < 1e-3


def test_sequence_shifts_each_segment_to_where_the_last_ended():
    move = SmoothMove(np.zeros(3), (1.0, 0.0, 0.0), 1.0)
    seq = Sequence((5.0, 5.0, -1.0), [Segment(move, 2.0, name="a"), Segment(move, 1.5)], 0.7)
    assert seq.duration_s == 3.5 and seq.span_s("a") == (0.0, 2.0)
    s = seq.sample(np.array([-1.0, 0.0, 2.0, 3.5, 9.0]))
    assert np.allclose(s.pos[:, 0], [5, 5, 6, 7, 7]) and np.allclose(s.pos[:, 1:], [5, -1])
    assert np.allclose(s.yaw, 0.7) and np.allclose(seq.end_ned, (7, 5, -1))
    with pytest.raises(KeyError):
        seq.span_s("missing")


@pytest.mark.parametrize("name", ["hover", "step", "line", "helix", "figure8", "demo"])
def test_missions_take_off_fly_and_land_smoothly(name):
    home = np.array([3.0, -2.0, 0.5])
    seq = mission(pattern_segments(name, VEHICLE, LIMITS), home, 1.0, 1.0)
    names = [segment.name for segment in seq.segments]
    assert names[0] == "takeoff" and names[-1] == "landing"
    assert np.allclose(seq.sample(np.array([0.0])).pos, home)
    takeoff_end = seq.span_s("takeoff")[1]
    assert np.allclose(seq.sample(np.array([takeoff_end])).pos, home - (0, 0, 1.0))
    assert seq.end_ned[2] == pytest.approx(home[2] + LANDING_BELOW_M)
    joins = seq.sample(np.array(seq.start_s[1:]))
    for part in (joins.vel, joins.acc, joins.jerk):
        assert np.allclose(part, 0.0, atol=1e-6)  # rest-to-rest at every join
    assert max(derivative_errors(seq, seq.duration_s)) < 0.05


def test_the_step_is_the_papers_relative_to_the_hover_point():
    seq = mission(pattern_segments("step", VEHICLE, LIMITS, 3.0), np.zeros(3), 0.0, 1.0)
    start_s, end_s = seq.span_s("step")
    s = seq.sample(np.array([start_s, end_s - 1e-6]))
    assert np.allclose(s.pos[1] - s.pos[0], (1.0, 1.0, -1.0))  # +1 N, +1 E, +1 m up


def test_pattern_names_and_durations_are_checked(tmp_path):
    with pytest.raises(ValueError, match="unknown trajectory 'loop'.*hover"):
        pattern_segments("loop", VEHICLE, LIMITS)
    with pytest.raises(ValueError, match="too short for line"):
        pattern_segments("line", VEHICLE, LIMITS, 2.0)
    path = tmp_path / "wp.toml"
    path.write_text("points_ned = [[0, 0, 0], [2, 0, 0], [2, 2, -1]]\nspeed_mps = 2.0\n")
    [segment] = pattern_segments(f"waypoints:{path}", VEHICLE, LIMITS)
    assert isinstance(segment.trajectory, Waypoints)
    assert segment.duration_s == segment.trajectory.duration_s


def test_waypoint_durations_are_unchanged():
    wp = Waypoints([[0, 0, 0], [3, 0, 0]], speed_mps=1.5, dwell_s=0.5)
    assert wp.segments[0].duration_s == pytest.approx(35 / 16 * 3 / 1.5)


# --- output adapters ---------------------------------------------------------------------------


def adapter(name: str):
    sent = []
    link = SimpleNamespace(mav=mavlink2.MAVLink(None, 1, 191), send=sent.append)
    return make_output(name, link, VEHICLE, 1, PERIOD_S), sent


def command() -> ControlOutput:
    wrench = np.array([15.0, 0.02, -0.03, 0.004])
    predicted = np.zeros(12)
    predicted[3:6] = (0.1, -0.2, 0.3)
    predicted[9:12] = (0.5, -0.4, 0.2)
    return ControlOutput(wrench, np.zeros(4), False, predicted_state=predicted)


def test_actuator_output_is_the_mixers_normalization():
    output, sent = adapter("actuator")
    out = command()
    output.send(out, 1_230_000)
    [msg] = sent
    assert msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET"
    assert (msg.group_mlx, msg.target_system, msg.target_component, msg.time_usec) == (
        0,
        1,
        1,
        1_230_000,
    )
    mixer = Mixer.for_vehicle(VEHICLE)
    assert np.allclose(mixer.denormalize(np.array(msg.controls[:4])), out.wrench)
    assert list(msg.controls[4:]) == [0.0] * 4


def test_rates_output_leads_the_predicted_rates_by_the_motor_lag():
    output, sent = adapter("rates")
    out = command()
    output.send(out, 1_230_999)
    [msg] = sent
    assert msg.type_mask == mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    assert msg.time_boot_ms == 1230  # lockstep echoes the vehicle's ms
    lead = VEHICLE.motor_time_constant_s * out.wrench[1:] / np.array(VEHICLE.inertia_kg_m2)
    rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
    assert np.allclose(rates, out.predicted_state[9:12] + lead, atol=1e-6)
    thrust = Mixer.for_vehicle(VEHICLE).normalize(out.wrench)[3]
    assert msg.thrust == pytest.approx(thrust, rel=1e-6)


def test_rates_output_leads_by_the_rate_loop_delay_less_a_period_where_the_file_has_one():
    """The predicted rates are one period ahead; the rest of the rate loop's delay is lead."""
    delayed = replace(VEHICLE, rate_loop_delay_s=0.095)
    sent = []
    link = SimpleNamespace(mav=mavlink2.MAVLink(None, 1, 191), send=sent.append)
    out = command()
    make_output("rates", link, delayed, 1, 0.02).send(out, 0)
    [msg] = sent
    lead = 0.075 * out.wrench[1:] / np.array(VEHICLE.inertia_kg_m2)
    rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
    assert np.allclose(rates, out.predicted_state[9:12] + lead, atol=1e-6)


def test_attitude_output_makes_the_autopilots_p_loop_ask_for_the_rates_output():
    """The SITL's own attitude loop (PX4's P on the quaternion error), given the attitude sent
    and the predicted attitude, asks for the rates the rates output sends (within 5 %: PX4's
    loop corrects the tilt first and weighs the heading by yaw P / roll P)."""
    gains = gains_for_vehicle(VEHICLE)
    sent = []
    link = SimpleNamespace(mav=mavlink2.MAVLink(None, 1, 191), send=sent.append)
    out = command()
    make_output("attitude", link, VEHICLE, 1, PERIOD_S, gains.attitude_p).send(out, 0)
    make_output("rates", link, VEHICLE, 1, PERIOD_S).send(out, 0)
    attitude_msg, rates_msg = sent
    assert attitude_msg.type_mask == 7  # body rates ignored
    asked = AttitudeController(gains).rate_setpoint(tuple(attitude_msg.q), (0.1, -0.2, 0.3))
    wanted = (rates_msg.body_roll_rate, rates_msg.body_pitch_rate, rates_msg.body_yaw_rate)
    np.testing.assert_allclose(asked, wanted, rtol=0.05, atol=0.01)


@pytest.mark.parametrize("name", ["rates", "attitude"])
def test_safe_attitude_command_is_level_at_hover_thrust(name):
    output, sent = adapter(name)
    output.send_safe(1.2, 0)
    [msg] = sent
    hover = Mixer.for_vehicle(VEHICLE).normalize(hover_wrench(VEHICLE))
    assert msg.type_mask == 7 and msg.thrust == pytest.approx(hover[3], rel=1e-6)
    assert np.allclose(msg.q, quaternion_from_euler(0.0, 0.0, 1.2), atol=1e-6)


def test_safe_actuator_command_is_hover_thrust_without_torque():
    output, sent = adapter("actuator")
    output.send_safe(0.0, 0)
    hover = Mixer.for_vehicle(VEHICLE).normalize(hover_wrench(VEHICLE))
    assert np.allclose(sent[0].controls[:4], hover) and hover[:3].tolist() == [0, 0, 0]


def test_autopilot_types():
    assert autopilot_for(mavlink2.MAV_AUTOPILOT_PX4).custom_mode == 6 << 16
    assert autopilot_for(mavlink2.MAV_AUTOPILOT_GENERIC).output == "actuator"
    assert autopilot_for(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA).mode_params == (20, 0)
    with pytest.raises(ValueError, match="unsupported autopilot MAV_AUTOPILOT_SLUGS"):
        autopilot_for(mavlink2.MAV_AUTOPILOT_SLUGS)


# --- telemetry ---------------------------------------------------------------------------------


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def from_autopilot(msg, component: int = 1):
    """msg as received: packed and parsed, so it carries its source ids."""
    codec = mavlink2.MAVLink(None, 1, component)
    return mavlink2.MAVLink(None, 9, 9).decode(bytearray(msg.pack(codec)))


def attitude(ms, roll=0.1):
    return from_autopilot(MAV.attitude_encode(ms, roll, 0.2, 0.3, 0.4, 0.5, 0.6))


def position(ms, z=-1.0, vz=0.0):
    return from_autopilot(MAV.local_position_ned_encode(ms, 1.0, 2.0, z, 0.7, 0.8, vz))


def test_a_sample_pairs_attitude_and_position_of_one_time():
    telemetry = Telemetry(1, Clock())
    telemetry.handle(attitude(10))
    assert telemetry.sample is None
    telemetry.handle(position(10))
    assert telemetry.sample.seq == 1 and telemetry.sample.time_boot_ms == 10
    assert np.allclose(
        telemetry.sample.state, [1, 2, -1, 0.1, 0.2, 0.3, 0.7, 0.8, 0, 0.4, 0.5, 0.6]
    )
    telemetry.handle(attitude(20, roll=0.15))  # position still of 10 ms: no sample yet
    assert telemetry.sample.seq == 1
    telemetry.handle(position(25))  # stamped apart (as PX4): both renewed is enough
    assert telemetry.sample.seq == 2 and telemetry.sample.state[3] == pytest.approx(0.15)


def test_a_lost_message_does_not_pair_its_partner_with_a_later_state():
    telemetry = Telemetry(1, Clock())
    telemetry.handle(attitude(10))
    telemetry.handle(position(10))
    telemetry.handle(position(20, z=-2.0))  # ATTITUDE of 20 ms was lost
    telemetry.handle(attitude(30, roll=0.3))  # 10 ms from that position: they do not pair
    assert telemetry.sample.seq == 1
    telemetry.handle(position(30, z=-3.0))
    assert telemetry.sample.seq == 2 and telemetry.sample.time_boot_ms == 30
    assert telemetry.sample.state[2] == -3.0 and telemetry.sample.state[3] == pytest.approx(0.3)


def test_streams_stamped_apart_pair_within_half_their_period():
    """50 Hz, LOCAL_POSITION_NED 10 ms after ATTITUDE (as PX4 may stamp them): they pair."""
    telemetry = Telemetry(1, Clock())
    for ms in range(0, 200, 20):
        telemetry.handle(attitude(ms))
        telemetry.handle(position(ms + 10))
    assert telemetry.sample.seq >= 8 and telemetry.sample.time_boot_ms >= 180


def test_a_held_up_sample_is_placed_at_the_time_it_was_taken():
    clock = Clock()
    telemetry = Telemetry(1, clock)
    for ms in (10, 20, 30):  # 5 ms on the way at best
        clock.now = 100.0 + ms / 1e3 + 0.005
        telemetry.handle(attitude(ms))
        telemetry.handle(position(ms))
    clock.now += 0.050  # a stall: the next sample is read 50 ms late
    telemetry.handle(attitude(40))
    telemetry.handle(position(40))
    assert telemetry.fastest_arrival_s(telemetry.sample) == pytest.approx(100.045)


def test_other_senders_are_ignored():
    telemetry = Telemetry(1, Clock())
    gcs = MAV.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    telemetry.handle(from_autopilot(gcs))
    camera = mavlink2.MAVLink(None, 1, 100)
    telemetry.handle(
        mavlink2.MAVLink(None, 9, 9).decode(
            bytearray(MAV.attitude_encode(1, 0, 0, 0, 0, 0, 0).pack(camera))
        )
    )
    assert telemetry.heartbeat is None and telemetry._attitude is None


def test_command_acks_reach_their_waiter():
    async def scenario():
        telemetry = Telemetry(1, Clock())
        arm = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
        waiter = telemetry.expect_ack(arm)
        telemetry.handle(from_autopilot(MAV.command_ack_encode(arm, 0, 0, 0, 255, 190)))
        assert not waiter.done()  # the ground station's
        telemetry.handle(from_autopilot(MAV.command_ack_encode(arm, 1, 0, 0, 42, 191)))
        assert not waiter.done()  # another system's onboard computer: its component is ours
        telemetry.handle(from_autopilot(MAV.command_ack_encode(arm, 4, 0, 0, 1, 191)))
        return (await asyncio.wait_for(waiter, 1)).result

    assert asyncio.run(scenario()) == mavlink2.MAV_RESULT_FAILED


def test_landed_needs_fresh_telemetry_resting_at_the_ground():
    clock = Clock()
    telemetry = Telemetry(1, clock)
    telemetry.handle(attitude(0))
    telemetry.handle(position(0, z=0.01))
    assert not telemetry.on_ground(0.0)
    clock.now += LANDED_HOLD_S
    telemetry.handle(attitude(1))
    telemetry.handle(position(1, z=0.01))
    assert telemetry.on_ground(0.0)
    clock.now += STALE_S + 0.01
    assert telemetry.stale(clock.now) and not telemetry.on_ground(0.0)
    telemetry.handle(position(2, z=0.01, vz=0.3))
    telemetry.handle(attitude(2))
    assert not telemetry.on_ground(0.0)  # still moving
    state = from_autopilot(MAV.extended_sys_state_encode(0, mavlink2.MAV_LANDED_STATE_ON_GROUND))
    telemetry.handle(state)
    assert telemetry.on_ground(0.0)  # the vehicle says so


# --- CSV recorder ------------------------------------------------------------------------------


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=3, max_size=3), st.booleans())
def test_recorder_rows_read_back(tmp_path_factory, row, flag):
    path = tmp_path_factory.mktemp("csv") / "flight.csv"
    recorder = CsvRecorder(path, ("a", "b", "c", "flag"))
    recorder.append((*row, flag))
    recorder.close()
    log = read_csv(path)
    assert np.allclose([log[k][0] for k in "abc"], row, rtol=1e-8)
    assert log["flag"][0] == float(flag)


def test_recorder_hands_rows_to_the_os_every_flush_period(tmp_path):
    clock = Clock()
    path = tmp_path / "flight.csv"
    recorder = CsvRecorder(path, ("t", "x"), clock)
    recorder.append((0.0, 1.0))
    assert path.read_text() == "t,x\n"  # queued, not yet written
    clock.now += FLUSH_PERIOD_S
    recorder.append((0.5, math.nan))
    assert path.read_text() == "t,x\n0,1\n0.5,nan\n"
    recorder.close()


def test_recorder_formats_each_row_as_it_comes(tmp_path):
    """No flush formats a backlog (half a second's rows at once held a 250 Hz loop up 4-5 ms):
    a row that is no numbers fails in its own append, not in a flush later."""
    recorder = CsvRecorder(tmp_path / "flight.csv", ("t", "x"), Clock())
    with pytest.raises(TypeError):
        recorder.append(("not a number", 1.0))


def test_state_log_says_and_keeps_each_transition_once():
    said, now = [], [10.0]
    states = StateLog(said.append, clock=lambda: now[0])
    now[0] = 12.5
    states.enter(State.AIRBORNE_UNDER_AUTOPILOT)
    states.enter(State.AIRBORNE_UNDER_AUTOPILOT)  # no transition
    states.enter(State.HANDED_BACK, "--end hold: HOLD")
    assert states.names == ["connecting", "airborne under the autopilot", "handed back"]
    assert states.transitions[1] == (2.5, "airborne under the autopilot")
    assert said == [
        "state: connecting -> airborne under the autopilot",
        "state: airborne under the autopilot -> handed back (--end hold: HOLD)",
    ]


def test_the_autopilots_estimator_noise_applies_unless_the_settings_give_their_own(tmp_path):
    """PX4's EKF2 noise (its ODOMETRY) and ArduPilot's velocity bias over the defaults; a
    settings file's [noise] over either."""
    px4 = autopilot_for(mavlink2.MAV_AUTOPILOT_PX4)
    ardupilot = autopilot_for(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    defaults = ControllerConfig()
    assert estimator_settings(defaults, px4, odometry_seen=True) == {
        "noise": px4.noise,
        "measured": px4.measured,
    }
    assert estimator_settings(defaults, px4, odometry_seen=False) == {}  # no EKF2 samples
    assert estimator_settings(defaults, ardupilot, odometry_seen=False) == {
        "noise": ardupilot.noise,  # its velocity's bias estimated
        "measured": defaults.measured,
    }
    assert estimator_settings(defaults, ardupilot, odometry_seen=True) == {}  # not its samples
    path = tmp_path / "mine.toml"
    path.write_text("[noise]\nposition_m = 0.007\n")
    assert estimator_settings(load_controller_config(path), px4, odometry_seen=True) == {}
