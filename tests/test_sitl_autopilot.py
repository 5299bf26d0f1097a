"""The SITL autopilot in process, no sockets: inner loops, own hold/land, commander rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavquad.core.frames import quaternion_from_euler, rotation_body_to_ned
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import load_vehicle
from mavquad.sim.physics import Plant
from sitl.autopilot import (
    InnerLoops,
    PositionController,
    attitude_error,
    gains_for_vehicle,
)
from sitl.commander import ACCEPTED, TEMPORARILY_REJECTED, Commander
from sitl.config import SitlConfig
from sitl.profiles import GENERIC, PX4, Mode
from sitl.setpoints import ActuatorSetpoint, AttitudeSetpoint
from sitl.simulated_vehicle import Simulator

LOOP_DT_S = 0.004  # 250 Hz, as the SITL runs them
HOVER = [0.0, 0.0, -100.0] + [0.0] * 9  # high enough never to meet the ground


@pytest.fixture(scope="module", params=["default", "crazyflie"])
def vehicle(request):
    return load_vehicle(request.param)


def fly(vehicle, command, duration_s: float, state=None) -> np.ndarray:
    """Run command(loops, state) -> rotor thrusts at 250 Hz on a Plant; return the states."""
    mixer = Mixer.for_vehicle(vehicle)
    gains = gains_for_vehicle(vehicle, mixer)
    loops = InnerLoops(vehicle, mixer, gains), PositionController(vehicle, mixer, gains)
    plant = Plant(vehicle, state=list(state or HOVER))
    states = []
    for _ in range(round(duration_s / LOOP_DT_S)):
        plant.command_rotor_thrusts(command(loops, plant.x))
        plant.advance(LOOP_DT_S)
        states.append(plant.state)
    return np.array(states)


def test_attitude_error_is_the_body_rotation_vector():
    assert attitude_error(quaternion_from_euler(0, 0, 0), quaternion_from_euler(0, 0, 0.5)) == (
        pytest.approx((0.0, 0.0, 0.5))
    )
    q = quaternion_from_euler(0.2, -0.1, 1.0)
    assert attitude_error(q, q) == pytest.approx((0.0, 0.0, 0.0))
    # the shorter way round: -q is the same attitude
    assert attitude_error(q, tuple(-c for c in q)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_rate_loop_tracks_a_rate_step(vehicle):
    """Settles within about 25 motor time constants (0.75 s default, 1.8 s Crazyflie)."""
    target = (1.0, -0.5, 0.3)
    settle_s = 25 * vehicle.motor_time_constant_s
    states = fly(
        vehicle,
        lambda loops, x: loops[0].from_rates(target, vehicle.weight_n, x, LOOP_DT_S),
        2 * settle_s,
    )
    rates = states[:, 9:12]
    assert rates[-1] == pytest.approx(target, abs=0.02)
    assert np.max(rates[:, 0]) < 1.3 * target[0]  # overshoot below 30 %
    assert np.all(np.abs(rates[round(settle_s / LOOP_DT_S) :] - target) < 0.1)


def test_attitude_loop_tracks_an_attitude_setpoint(vehicle):
    euler = (0.3, -0.2, 0.5)
    q_sp = quaternion_from_euler(*euler)
    states = fly(
        vehicle,
        lambda loops, x: loops[0].from_attitude(q_sp, vehicle.weight_n, x, LOOP_DT_S),
        6.0,
    )
    assert states[-1, 3:6] == pytest.approx(euler, abs=0.01)
    # the thrust axis (tilt) converges first, well before the slower heading
    body_z_sp = rotation_body_to_ned(*euler)[:, 2]
    half = round(1.5 / LOOP_DT_S)
    body_z = rotation_body_to_ned(*states[half, 3:6])[:, 2]
    assert math.degrees(math.acos(min(1.0, float(body_z @ body_z_sp)))) < 3.0


def test_position_hold_recovers_from_a_disturbed_start():
    vehicle = load_vehicle("default")
    start = [1.0, -1.0, -4.0, 0.2, -0.1, 0.3, 1.0, 0.5, -0.5, 0.5, 0.2, 0.1]

    def hold(loops, x):
        q_sp, thrust = loops[1].attitude_setpoint((0.0, 0.0, -5.0), 0.0, x, LOOP_DT_S)
        return loops[0].from_attitude(q_sp, thrust, x, LOOP_DT_S)

    states = fly(vehicle, hold, 12.0, start)
    assert states[-1, 0:3] == pytest.approx((0.0, 0.0, -5.0), abs=0.05)
    assert states[-1, 5] == pytest.approx(0.0, abs=0.01)
    assert np.max(np.hypot(states[:, 3], states[:, 4])) < math.radians(35.0)


def sim_config(**overrides) -> SitlConfig:
    return SitlConfig(**overrides)


def test_land_reaches_the_ground_and_disarms():
    sim = Simulator(sim_config(start_ned=(0.0, 0.0, -3.0)), load_vehicle(), GENERIC)
    assert sim.commander.armed and sim.commander.mode == Mode.HOLD
    sim.advance_steps(500)
    assert sim.plant.x[2] == pytest.approx(-3.0, abs=0.05)  # holds where it started
    assert sim.commander.set_mode(Mode.LAND, sim.time_s, False)[0] == ACCEPTED
    for _ in range(200):  # up to 20 s
        sim.advance_steps(100)
        if not sim.commander.armed:
            break
    assert not sim.commander.armed
    assert sim.plant.on_ground
    assert abs(sim.plant.x[0]) < 0.05 and abs(sim.plant.x[1]) < 0.05
    assert sim.plant.rotor_speed_command_radps == [0.0] * 4
    assert sim.commander.mode == Mode.IDLE


def test_generic_failsafe_holds_then_lands_then_disarms():
    config = sim_config(start_ned=(0.0, 0.0, -2.0), failsafe_timeout_s=0.5, hold_before_land_s=1.0)
    sim = Simulator(config, load_vehicle(), GENERIC)
    hover = vehicle_hover_controls(sim)
    for _ in range(50):  # 0.5 s of setpoints at 100 Hz: the stream takes over the start hold
        sim.actuator_setpoint(ActuatorSetpoint(hover, 0))
        sim.advance_steps(10)
    assert sim.commander.mode == Mode.EXTERNAL
    modes = []
    for _ in range(1500):
        sim.advance_steps(10)
        if not modes or modes[-1] != sim.commander.mode:
            modes.append(sim.commander.mode)
        if not sim.commander.armed:
            break
    assert modes == [Mode.EXTERNAL, Mode.HOLD, Mode.LAND, Mode.IDLE]
    assert sim.plant.on_ground and not sim.commander.armed


def test_generic_stream_resumes_external_after_a_failsafe():
    commander = Commander(GENERIC, SitlConfig(failsafe_timeout_s=0.5))
    commander.on_setpoint(0.0)
    commander.arm(0.0)
    assert commander.mode == Mode.EXTERNAL
    commander.update(1.0, on_ground=False, z_ned_m=-2.0)
    assert commander.mode == Mode.HOLD and commander.system_status == 5  # CRITICAL
    assert commander.on_setpoint(1.1)
    assert commander.mode == Mode.EXTERNAL and commander.system_status == 4  # ACTIVE
    assert commander.set_mode(Mode.HOLD, 1.2, False)[0] == ACCEPTED
    assert not commander.on_setpoint(1.3)  # a hold the pilot asked for is not taken over
    assert commander.mode == Mode.HOLD


def vehicle_hover_controls(sim: Simulator) -> tuple[float, float, float, float]:
    controls = sim.mixer.normalize(np.array([sim.vehicle.weight_n, 0.0, 0.0, 0.0]))
    return tuple(float(c) for c in controls)


def test_px4_offboard_needs_a_second_of_setpoints_above_2_hz():
    commander = Commander(PX4, SitlConfig(profile="px4"))
    result, text = commander.set_mode(Mode.EXTERNAL, 0.0, True)
    assert result == TEMPORARILY_REJECTED and "Offboard" in text
    for k in range(5):  # 0.4 s at 10 Hz: too short
        commander.on_setpoint(k * 0.1)
    assert commander.set_mode(Mode.EXTERNAL, 0.45, True)[0] == TEMPORARILY_REJECTED
    for k in range(5, 12):
        commander.on_setpoint(k * 0.1)
    assert commander.set_mode(Mode.EXTERNAL, 1.15, True)[0] == ACCEPTED
    assert commander.mode == Mode.EXTERNAL and not commander.armed


def test_px4_stream_at_1_hz_is_not_enough():
    commander = Commander(PX4, SitlConfig(profile="px4"))
    for k in range(4):
        commander.on_setpoint(float(k))
    assert commander.set_mode(Mode.EXTERNAL, 3.1, True)[0] == TEMPORARILY_REJECTED


def test_px4_offboard_flies_attitude_setpoints_and_fails_safe_to_hold():
    config = sim_config(profile="px4", start_ned=(0.0, 0.0, -2.0), failsafe_timeout_s=1.0)
    sim = Simulator(config, load_vehicle(), PX4)
    hover = float(vehicle_hover_controls(sim)[3])
    level = AttitudeSetpoint(quaternion_from_euler(0.1, 0.0, 0.0), (0.0, 0.0, 0.0), hover, 0)
    for _ in range(120):
        sim.attitude_setpoint(level)
        sim.advance_steps(10)
    assert sim.commander.mode == Mode.HOLD  # px4: a stream never takes over by itself
    assert sim.commander.set_mode(Mode.EXTERNAL, sim.time_s, False)[0] == ACCEPTED
    for _ in range(100):
        sim.attitude_setpoint(level)
        sim.advance_steps(10)
    assert sim.plant.x[3] == pytest.approx(0.1, abs=0.01)  # flies the commanded roll
    sim.advance_steps(1200)
    assert sim.commander.mode == Mode.HOLD and sim.commander.failsafe
    sim.attitude_setpoint(level)
    sim.advance_steps(100)
    assert sim.commander.mode == Mode.HOLD  # px4: only a new DO_SET_MODE resumes offboard


def test_disarmed_rotors_stop_and_armed_idle_spins():
    sim = Simulator(sim_config(), load_vehicle(), GENERIC)
    sim.advance_steps(300)
    assert sim.plant.rotor_speed_radps == pytest.approx([0.0] * 4, abs=1.0)
    sim.commander.arm(sim.time_s)
    sim.advance_steps(300)
    idle = sim.vehicle.motor_speed_min_radps
    assert sim.plant.rotor_speed_radps == pytest.approx([idle] * 4, rel=0.01)
    assert sim.plant.on_ground


def test_accelerometer_reads_thrust_over_mass_in_body_frd():
    sim = Simulator(sim_config(), load_vehicle(), GENERIC)
    sim.advance_steps(10)
    assert sim.specific_force_frd() == pytest.approx((0.0, 0.0, -9.80665), abs=1e-6)  # at rest
    sim.commander.arm(sim.time_s)
    sim.actuator_setpoint(ActuatorSetpoint((0.0, 0.0, 0.0, 0.6), 0))
    sim.advance_steps(300)  # rotors spun up, climbing slowly (drag still small)
    thrust_n = sim.plant.wrench()[0]
    ax, ay, az = sim.specific_force_frd()
    assert ax == pytest.approx(0.0, abs=1e-3) and ay == pytest.approx(0.0, abs=1e-3)
    assert az == pytest.approx(-thrust_n / sim.vehicle.mass_kg, rel=0.02)
