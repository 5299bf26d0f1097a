"""One simulated vehicle on simulated time: the Plant flown by the commander's choice of pilot.

No sockets and no wall clock: the server decides when time advances (real time or lockstep)
and what to send. The pilot is, by mode: nothing (disarmed: rotors stopped; idle on the
ground: idle speed), the external setpoints (generic: normalized wrench -> Mixer; px4: the
inner attitude/rate loops), or the autopilot's own position controller (hold, land, takeoff).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.core.frames import rotation_body_to_ned
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import GRAVITY_MPS2, Vehicle
from mavquad.sim.sensors import SensorNoise
from mavquad.sim.wind import wind_from_config
from sitl.autopilot import InnerLoops, PositionController, gains_for_vehicle
from sitl.commander import Commander
from sitl.config import SitlConfig
from sitl.plants import build_plant
from sitl.profiles import Mode, Profile
from sitl.setpoints import ActuatorSetpoint, AttitudeSetpoint


@dataclass(frozen=True)
class SensorReading:
    """What the sensors report at one instant: the noisy 12-state and its time stamps."""

    time_boot_ms: int
    time_usec: int
    state: np.ndarray  # the 12-state through SensorNoise


def build_noise(config: SitlConfig) -> SensorNoise:
    """SensorNoise from the [noise] table, seeded by `seed` unless the table sets its own."""
    return SensorNoise.from_config({"seed": config.seed} | dict(config.noise))


def build_wind(config: SitlConfig):
    """Wind model from the [wind] table; turbulence seeded by `seed` + 1 unless it sets one."""
    table = dict(config.wind)
    if "dryden" in table and isinstance(table["dryden"], dict):
        table["dryden"] = {"seed": config.seed + 1} | table["dryden"]
    return wind_from_config(table)


class Simulator:
    """Plant, commander and autopilot loops of one vehicle, advanced in physics steps."""

    def __init__(self, config: SitlConfig, vehicle: Vehicle, profile: Profile) -> None:
        self.config = config
        self.profile = profile
        self.vehicle = vehicle
        self.mixer = Mixer.for_vehicle(vehicle)
        self.gains = gains = gains_for_vehicle(vehicle, self.mixer)
        self.inner = InnerLoops(vehicle, self.mixer, gains)
        self.position = PositionController(vehicle, self.mixer, gains)
        north, east, down = config.start_ned
        state = [north, east, down, 0.0, 0.0, math.radians(config.start_yaw_deg)] + [0.0] * 6
        self.dt_s = config.physics_dt_s
        self.plant = build_plant(config, vehicle, build_wind(config), state)
        self.noise = build_noise(config)
        self.commander = Commander(profile, config)
        if not self.plant.on_ground:
            self.commander.start_in_air()
        else:
            self.plant.stop_rotors()
        self.steps = 0
        self.armed_time_s = 0.0
        self._autopilot_every = max(1, round(config.physics_rate_hz / config.autopilot_rate_hz))
        loops_per_position = config.autopilot_rate_hz / config.position_loop_rate_hz
        self._position_every = max(1, round(loops_per_position))
        self._ticks = 0
        self._own_setpoint: tuple | None = None  # (q_sp, thrust_n) of the own position loop
        self._external_thrusts = np.zeros(4)
        self._attitude_sp: AttitudeSetpoint | None = None
        self._target = (north, east, down)
        self._target_yaw = state[5]
        self._mode_changes_seen = -1
        self._velocity_before = self.plant.x[6:9]
        self._sample: SensorReading | None = None
        self._sample_step = -1

    @property
    def time_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def time_boot_ms(self) -> int:
        return round(self.steps * 1000 / self.config.physics_rate_hz)

    # --- time --------------------------------------------------------------------------------

    def advance_steps(self, count: int) -> None:
        """Integrate count physics steps, running the autopilot at its own rate."""
        plant, every = self.plant, self._autopilot_every
        for _ in range(count):
            if self.steps % every == 0:
                self._autopilot_tick(every * self.dt_s)
            self._velocity_before = plant.x[6:9]
            plant.advance(self.dt_s)
            self.steps += 1

    # --- setpoints ---------------------------------------------------------------------------

    def actuator_setpoint(self, sp: ActuatorSetpoint) -> bool:
        """Generic profile: normalized controls -> wrench -> rotors; True if flown now."""
        wrench = self.mixer.denormalize(np.array(sp.controls))
        self._external_thrusts, _ = self.mixer.saturate(wrench)
        flown = self.commander.on_setpoint(self.time_s)
        if flown:
            self.plant.command_rotor_thrusts(self._external_thrusts)
        return flown

    def attitude_setpoint(self, sp: AttitudeSetpoint) -> bool:
        """Px4 profile: kept for the inner loops; True if flown now (OFFBOARD and armed)."""
        self._attitude_sp = sp
        return self.commander.on_setpoint(self.time_s)

    def expire_setpoints(self) -> None:
        """The setpoint stream is lost now: let the commander react without waiting for time."""
        self.commander.expire_stream()
        self.commander.update(self.time_s, self.plant.on_ground, self.plant.x[2])

    # --- what the vehicle reports ------------------------------------------------------------

    def sample(self) -> SensorReading:
        """Sensor readings now (one noise draw per physics step, shared by all messages)."""
        if self._sample is None or self._sample_step != self.steps:
            self._sample = SensorReading(
                time_boot_ms=self.time_boot_ms,
                time_usec=round(self.steps * self.dt_s * 1e6),
                state=self.noise.measure(self.plant.x),
            )
            self._sample_step = self.steps
        return self._sample

    def specific_force_frd(self) -> tuple[float, float, float]:
        """What an accelerometer reads now (m/s^2, body FRD): acceleration minus gravity."""
        x = self.plant.x
        accel_ned = (np.array(x[6:9]) - np.array(self._velocity_before)) / self.dt_s
        force = rotation_body_to_ned(x[3], x[4], x[5]).T @ (accel_ned - (0.0, 0.0, GRAVITY_MPS2))
        return float(force[0]), float(force[1]), float(force[2])

    def attitude_target(self) -> AttitudeSetpoint | None:
        """What the attitude loops track now (ATTITUDE_TARGET); None while they track nothing."""
        if not self.commander.armed:
            return None
        if self.commander.mode == Mode.EXTERNAL:
            return self._attitude_sp
        if self._own_setpoint is None:
            return None
        q_sp, thrust_n = self._own_setpoint
        thrust = float(self.mixer.normalize(np.array([thrust_n, 0.0, 0.0, 0.0]))[3])
        return AttitudeSetpoint(tuple(q_sp), (0.0, 0.0, 0.0), thrust, self.time_boot_ms)

    @property
    def landed_state(self) -> int:
        mode = self.commander.mode if self.commander.armed else Mode.IDLE
        if mode == Mode.TAKEOFF:
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        detector = self.profile.disarm_after_land_s is not None  # px4: ON_GROUND once detected
        if mode == Mode.LAND and detector and not self.commander.land_detected:
            return mavlink2.MAV_LANDED_STATE_LANDING
        if self.plant.on_ground and self.commander.detects_landing:
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if mode == Mode.LAND:
            return mavlink2.MAV_LANDED_STATE_LANDING
        return mavlink2.MAV_LANDED_STATE_IN_AIR

    # --- the pilot ---------------------------------------------------------------------------

    def _autopilot_tick(self, dt_s: float) -> None:
        plant, commander = self.plant, self.commander
        x = plant.x
        self._ticks += 1
        commander.update(self.time_s, plant.on_ground, x[2])
        if commander.mode_changes != self._mode_changes_seen:
            self._retarget()
        if not commander.armed:
            plant.stop_rotors()
            return
        self.armed_time_s += dt_s
        if plant.on_ground:
            self.inner.reset()  # as PX4: no integrator wind-up against the ground
        mode = commander.mode
        if mode == Mode.EXTERNAL:
            self._fly_external(x, dt_s)
        elif mode == Mode.IDLE and plant.on_ground:
            plant.command_rotor_thrusts((0.0, 0.0, 0.0, 0.0))  # idle speed
        else:
            self._fly_own(x, dt_s)

    def _fly_own(self, x, dt_s: float) -> None:
        """Hold, land or take off: the position loop at its own rate, attitude every tick."""
        if self._own_setpoint is None or self._ticks % self._position_every == 0:
            descent = self.config.land_speed_mps if self.commander.mode == Mode.LAND else None
            self._own_setpoint = self.position.attitude_setpoint(
                self._target, self._target_yaw, x, dt_s * self._position_every, descent
            )
        q_sp, thrust_n = self._own_setpoint
        self.plant.command_rotor_thrusts(self.inner.from_attitude(q_sp, thrust_n, x, dt_s))

    def _fly_external(self, x, dt_s: float) -> None:
        sp = self._attitude_sp
        if self.profile.setpoint_message == "SET_ACTUATOR_CONTROL_TARGET":
            self.plant.command_rotor_thrusts(self._external_thrusts)
            return
        thrust_n = float(self.mixer.denormalize(np.array([0.0, 0.0, 0.0, sp.thrust]))[0])
        if sp.q is None:
            thrusts = self.inner.from_rates(sp.rates_radps, thrust_n, x, dt_s)
        else:
            thrusts = self.inner.from_attitude(sp.q, thrust_n, x, dt_s)
        self.plant.command_rotor_thrusts(thrusts)

    def _retarget(self) -> None:
        """On a mode change: hold where the vehicle is now (takeoff: climb above it)."""
        self._mode_changes_seen = self.commander.mode_changes
        x = self.plant.x
        down = self.commander.takeoff_z_ned_m if self.commander.mode == Mode.TAKEOFF else x[2]
        self._target = (x[0], x[1], down)
        self._target_yaw = x[5]
        self.position.reset()
        self.inner.reset()
        self._own_setpoint = None
