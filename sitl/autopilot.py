"""The SITL autopilot's own control loops: body rate, attitude and position (hold, land, takeoff).

They stand in for PX4's mc_rate_control, mc_att_control and mc_pos_control. They belong to the
simulated autopilot, not to mavquad's controller: nothing here imports mavquad.control.common or
mpc.
Gains follow from the vehicle: the rate loop's bandwidth from the motor time constant, torques
from the inertia, and each outer loop a few times slower than the loop inside it.

Quaternions are (w, x, y, z) of the body attitude in NED, as MAVLink's q fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavquad.core.frames import (
    attitude_and_thrust,
    euler_from_quaternion,
    quaternion_from_euler,
    quaternion_multiply,
    rotation_body_to_ned,
)
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import GRAVITY_MPS2, Vehicle

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class Gains:
    """Loop gains and limits of the autopilot (angular gains per axis roll, pitch, yaw)."""

    rate_p: float  # 1/s: rate error -> angular acceleration
    rate_i: float  # 1/s^2
    rate_i_limit_radps2: Vec3  # integrator share of the angular acceleration
    attitude_p: Vec3  # 1/s: attitude error (rad) -> rate setpoint
    rate_max_radps: Vec3
    position_p_xy: float  # 1/s
    position_p_z: float
    velocity_p_xy: float  # 1/s: velocity error -> acceleration
    velocity_i_xy: float  # 1/s^2
    velocity_p_z: float
    velocity_i_z: float
    speed_max_xy_mps: float
    climb_max_mps: float
    descent_max_mps: float
    tilt_max_rad: float


def gains_for_vehicle(vehicle: Vehicle, mixer: Mixer | None = None) -> Gains:
    """Gains for a vehicle: rate-loop crossover 1/(2.5 tau_motor), outer loops 3-4 times slower.

    A PI rate loop on a double integrator behind a first-order motor lag keeps about 65 deg of
    phase margin at crossover w_c = 1/(2.5 tau) with the integrator corner at w_c/16.
    """
    mixer = mixer or Mixer.for_vehicle(vehicle)
    crossover = 1.0 / (2.5 * vehicle.motor_time_constant_s)
    inertia = vehicle.inertia_kg_m2
    attitude = crossover / 3.0
    velocity_xy = attitude / 3.0
    velocity_z = crossover / 4.0
    return Gains(
        rate_p=crossover,
        rate_i=crossover**2 / 16.0,
        rate_i_limit_radps2=tuple(
            0.3 * float(s) / j for s, j in zip(mixer.torque_scale_nm, inertia, strict=True)
        ),
        attitude_p=(attitude, attitude, attitude / 2.0),
        rate_max_radps=(math.radians(220.0), math.radians(220.0), math.radians(200.0)),
        position_p_xy=velocity_xy / 3.0,
        position_p_z=velocity_z / 4.0,
        velocity_p_xy=velocity_xy,
        velocity_i_xy=velocity_xy**2 / 8.0,
        velocity_p_z=velocity_z,
        velocity_i_z=velocity_z**2 / 8.0,
        speed_max_xy_mps=3.0,
        climb_max_mps=1.5,
        descent_max_mps=1.0,
        tilt_max_rad=math.radians(35.0),
    )


def attitude_error(q: Quat, q_sp: Quat) -> Vec3:
    """Rotation vector (rad, body axes) that takes attitude q to q_sp, the shorter way round."""
    w, x, y, z = quaternion_multiply((q[0], -q[1], -q[2], -q[3]), q_sp)
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    norm = math.sqrt(x * x + y * y + z * z)
    if norm < 1e-12:
        return (0.0, 0.0, 0.0)
    angle = 2.0 * math.atan2(norm, w)
    return (angle * x / norm, angle * y / norm, angle * z / norm)


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


class RateController:
    """PI on body-rate error with feed-forward of the rate setpoint's change, in torque units.

    torque = J (Kp e + Ki integral(e) + d(rate_sp)/dt) + w x J w: the error dynamics are then
    those of the PI loop alone, whatever the inertia. The integrator stops while the mixer
    saturates and is clamped to a share of the torque authority.
    """

    def __init__(self, vehicle: Vehicle, gains: Gains) -> None:
        self.inertia = vehicle.inertia_kg_m2
        self.gains = gains
        self.integral = [0.0, 0.0, 0.0]
        self._previous_sp: Vec3 | None = None
        self._integral_limit = tuple(a / gains.rate_i for a in gains.rate_i_limit_radps2)

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self._previous_sp = None

    def torque(self, rate_sp: Vec3, rates: Vec3, dt_s: float, saturated: bool) -> Vec3:
        """Body torque (N m) that drives the body rates (rad/s) toward rate_sp."""
        g = self.gains
        previous = self._previous_sp or rate_sp
        self._previous_sp = rate_sp
        p, q, r = rates
        jx, jy, jz = self.inertia
        accel = []
        for i in range(3):
            error = rate_sp[i] - rates[i]
            if not saturated:
                self.integral[i] = _clip(self.integral[i] + error * dt_s, self._integral_limit[i])
            feed_forward = (rate_sp[i] - previous[i]) / dt_s
            accel.append(g.rate_p * error + g.rate_i * self.integral[i] + feed_forward)
        return (
            jx * accel[0] + (jz - jy) * q * r,
            jy * accel[1] + (jx - jz) * p * r,
            jz * accel[2] + (jy - jx) * p * q,
        )


def _thrust_axis(roll: float, pitch: float, yaw: float) -> Vec3:
    """Body z axis in NED of the attitude (roll, pitch, yaw)."""
    axis = rotation_body_to_ned(roll, pitch, yaw)[:, 2]
    return float(axis[0]), float(axis[1]), float(axis[2])


def _rotation_between(a: Vec3, b: Vec3) -> Quat | None:
    """Shortest rotation taking unit vector a to unit vector b; None when they are opposite."""
    cx, cy, cz = a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]
    w = 1.0 + a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if w < 1e-6:
        return None
    norm = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / norm, cx / norm, cy / norm, cz / norm)


class AttitudeController:
    """P on the quaternion attitude error -> body-rate setpoint, as PX4's mc_att_control.

    As PX4, the tilt (thrust axis) is corrected first and the heading error is weighted by
    yaw_p / roll_p (then driven with the roll gain), so a slow yaw never bends the thrust.
    """

    def __init__(self, gains: Gains) -> None:
        self.gains = gains
        roll_p, pitch_p, yaw_p = gains.attitude_p
        self.yaw_weight = min(1.0, yaw_p / roll_p)
        self.proportional = (roll_p, pitch_p, roll_p)
        self._setpoint: tuple[Quat, Vec3] | None = None  # last q_sp and its thrust axis

    def rate_setpoint(self, q_sp: Quat, euler: Vec3) -> Vec3:
        """Body-rate setpoint (rad/s) toward q_sp from the attitude euler (roll, pitch, yaw)."""
        if self._setpoint is None or self._setpoint[0] != q_sp:
            self._setpoint = (q_sp, _thrust_axis(*euler_from_quaternion(q_sp)))
        q = quaternion_from_euler(*euler)
        tilt = _rotation_between(_thrust_axis(*euler), self._setpoint[1])
        if tilt is not None:
            reduced = quaternion_multiply(tilt, q)  # q_sp's thrust axis, q's heading
            w, _, _, z = quaternion_multiply((reduced[0], *(-c for c in reduced[1:])), q_sp)
            if w < 0.0:
                w, z = -w, -z
            half = self.yaw_weight * math.atan2(z, w)
            q_sp = quaternion_multiply(reduced, (math.cos(half), 0.0, 0.0, math.sin(half)))
        error = attitude_error(q, q_sp)
        limits = self.gains.rate_max_radps
        return tuple(
            _clip(k * e, m) for k, e, m in zip(self.proportional, error, limits, strict=True)
        )


class InnerLoops:
    """Attitude and rate loops plus mixing: setpoints -> rotor thrusts (N) within limits."""

    def __init__(self, vehicle: Vehicle, mixer: Mixer, gains: Gains) -> None:
        self.mixer = mixer
        self.attitude = AttitudeController(gains)
        self.rate = RateController(vehicle, gains)
        self.saturated = False

    def reset(self) -> None:
        self.rate.reset()
        self.saturated = False

    def from_rates(self, rate_sp: Vec3, thrust_n: float, state, dt_s: float) -> np.ndarray:
        """Rotor thrusts that track body rates rate_sp (rad/s) with collective thrust_n."""
        rates = (state[9], state[10], state[11])
        torque = self.rate.torque(rate_sp, rates, dt_s, self.saturated)
        wrench = np.array([thrust_n, *torque])
        thrusts, self.saturated = self.mixer.saturate(wrench)
        return thrusts

    def from_attitude(self, q_sp: Quat, thrust_n: float, state, dt_s: float) -> np.ndarray:
        """Rotor thrusts that track attitude q_sp with collective thrust_n."""
        rate_sp = self.attitude.rate_setpoint(q_sp, (state[3], state[4], state[5]))
        return self.from_rates(rate_sp, thrust_n, state, dt_s)


class PositionController:
    """Cascaded position -> velocity (PI) -> thrust vector -> attitude, as PX4's mc_pos_control.

    Used by the autopilot's own hold, land and takeoff; `descent_mps` replaces the vertical
    position loop by a constant descent (landing).
    """

    def __init__(self, vehicle: Vehicle, mixer: Mixer, gains: Gains) -> None:
        self.mass_kg = vehicle.mass_kg
        self.gains = gains
        self.thrust_max_n = 0.9 * 4.0 * mixer.thrust_max_n
        self.thrust_min_n = 0.1 * vehicle.weight_n
        self.integral = [0.0, 0.0, 0.0]  # m/s^2

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]

    def velocity_setpoint(self, position_sp: Vec3, state, descent_mps: float | None) -> Vec3:
        g = self.gains
        vx = g.position_p_xy * (position_sp[0] - state[0])
        vy = g.position_p_xy * (position_sp[1] - state[1])
        speed = math.hypot(vx, vy)
        if speed > g.speed_max_xy_mps:
            vx, vy = vx * g.speed_max_xy_mps / speed, vy * g.speed_max_xy_mps / speed
        vz = g.position_p_z * (position_sp[2] - state[2]) if descent_mps is None else descent_mps
        return vx, vy, max(-g.climb_max_mps, min(g.descent_max_mps, vz))

    def attitude_setpoint(
        self,
        position_sp: Vec3,
        yaw_sp: float,
        state,
        dt_s: float,
        descent_mps: float | None = None,
    ) -> tuple[Quat, float]:
        """Attitude quaternion and collective thrust (N) that fly to / hold position_sp."""
        g = self.gains
        v_sp = self.velocity_setpoint(position_sp, state, descent_mps)
        gains_p = (g.velocity_p_xy, g.velocity_p_xy, g.velocity_p_z)
        gains_i = (g.velocity_i_xy, g.velocity_i_xy, g.velocity_i_z)
        limits = (3.0, 3.0, 0.5 * GRAVITY_MPS2)
        accel = []
        for i in range(3):
            error = v_sp[i] - state[6 + i]
            self.integral[i] = _clip(self.integral[i] + gains_i[i] * error * dt_s, limits[i])
            accel.append(gains_p[i] * error + self.integral[i])
        # T b3 = m (g e_z - a), b3 the body z axis; keep it within the tilt and thrust limits
        down = max(self.thrust_min_n, self.mass_kg * (GRAVITY_MPS2 - accel[2]))
        horizontal = math.hypot(accel[0], accel[1]) * self.mass_kg
        horizontal_max = down * math.tan(g.tilt_max_rad)
        scale = 1.0 if horizontal <= horizontal_max else horizontal_max / horizontal
        along_b3 = (-accel[0] * self.mass_kg * scale, -accel[1] * self.mass_kg * scale, down)
        magnitude = math.sqrt(sum(c * c for c in along_b3))
        if magnitude > self.thrust_max_n:
            along_b3 = tuple(c * self.thrust_max_n / magnitude for c in along_b3)
        euler, thrust_n = attitude_and_thrust(along_b3, yaw_sp)
        return quaternion_from_euler(*map(float, euler)), float(thrust_n)
