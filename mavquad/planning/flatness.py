"""Differential flatness: a trajectory's position, its derivatives and yaw -> full state and
wrench references (the paper's FMPC idea), sampled once on the controller's time grid.

    T b3 = m (g e_z - a)                     body z axis b3 and thrust T from acceleration
    R = [b1 b2 b3], b1 ∥ (-sin ψ, cos ψ, 0) × b3    (so that ψ is the ZYX yaw)
    q = -m j·b1 / T,  p = m j·b2 / T,  r from ψ'          rates from jerk
    τ = J ω' + ω × J ω                                    torques (ω' by differencing)

Feeding these as references lets the controller anticipate instead of lagging behind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavquad.core.frames import attitude_and_thrust, wrap_angle
from mavquad.core.vehicle import GRAVITY_MPS2, Vehicle


@dataclass
class Reference:
    """Flat references on a uniform time grid t_s (K,), spaced dt_s.

    `thrust_vector_n` is m (g e_z - a), the thrust the trajectory needs with no external force;
    `window` adds an estimated force to it, so the attitude and thrust references already hold
    against wind (nonlinearly, not through a small-angle correction).
    """

    t_s: np.ndarray
    state: np.ndarray
    wrench: np.ndarray
    wrench_rate: np.ndarray
    thrust_vector_n: np.ndarray
    dt_s: float

    def state_at(self, k: int) -> np.ndarray:
        """The reference state (12,) at tick k, the last past the end (no force applied)."""
        return self.state[min(k, len(self.t_s) - 1)]

    def window(self, k: int, offsets_ticks: np.ndarray, force_ned=None):
        """(state (L, 12), wrench (L, 4), wrench rate (L, 4)) at ticks k + offsets_ticks (L,)
        (a controller's `preview_ticks`: consecutive, or its horizon's nodes) under a constant
        external force, holding the last sample past the end."""
        idx = np.minimum(k + offsets_ticks, len(self.t_s) - 1)
        state, wrench = self.state[idx], self.wrench[idx]  # copies (fancy indexing)
        if force_ned is not None and force_ned.any():
            euler, thrust = attitude_and_thrust(self.thrust_vector_n[idx] + force_ned, state[:, 5])
            state[:, 3:5] = euler[:, :2]
            wrench[:, 0] = thrust
        return state, wrench, self.wrench_rate[idx]


def coordinated_yaw(thrust_vector_n, jerk, yaw_cmd, yaw_rate_cmd, mass_kg, dt_s, return_s):
    """Heading reference (yaw, yaw rate) that needs no body yaw rate from tilting.

    Holding ZYX yaw exactly while rolling and pitching together takes body yaw rate r, and its
    yaw torque can exceed what the rotors make (a plus frame has about a seventh of its roll
    authority in yaw).  Here the heading turns as the tilt makes it (r = 0) and returns to the
    commanded yaw with time constant return_s.  Integrated once along the grid.
    """
    yaw = np.empty(len(yaw_cmd))
    yaw_rate = np.empty(len(yaw_cmd))
    psi = float(yaw_cmd[0])
    # on Python floats, a sample at a time: the integration is sequential
    samples = zip(
        *(np.asarray(a).tolist() for a in (thrust_vector_n, jerk, yaw_cmd, yaw_rate_cmd)),
        strict=True,
    )
    for k, (vector, (jx, jy, jz), psi_cmd, psi_rate_cmd) in enumerate(samples):
        euler, thrust = attitude_and_thrust(vector, psi)
        roll, pitch = float(euler[0]), float(euler[1])
        cp = math.cos(pitch)
        q = -mass_kg * (jx * cp * math.cos(psi) + jy * cp * math.sin(psi) - jz * math.sin(pitch))
        q /= thrust  # q = -m j·b1 / T
        rate = math.sin(roll) * q / cp + psi_rate_cmd + wrap_angle(psi_cmd - psi) / return_s
        yaw[k], yaw_rate[k] = psi, rate
        psi += rate * dt_s
    return yaw, yaw_rate


def flat_reference(
    vehicle: Vehicle, trajectory, t_s: np.ndarray, yaw_return_s: float | None = 2.0
) -> Reference:
    """State and wrench references for `trajectory` on the uniform time grid t_s.

    yaw_return_s: None holds the commanded yaw exactly; a time constant lets the heading
    follow `coordinated_yaw` instead.
    """
    t_s = np.asarray(t_s, dtype=float)
    sample = trajectory.sample(t_s)
    m = vehicle.mass_kg
    dt = float(t_s[1] - t_s[0]) if len(t_s) > 1 else 1.0
    thrust_vec = m * (np.array([0.0, 0.0, GRAVITY_MPS2]) - sample.acc)
    yaw, yaw_rate = sample.yaw, sample.yaw_rate
    if yaw_return_s is not None:
        yaw, yaw_rate = coordinated_yaw(thrust_vec, sample.jerk, yaw, yaw_rate, m, dt, yaw_return_s)
    euler, thrust = attitude_and_thrust(thrust_vec, yaw)
    roll, pitch = euler[:, 0], euler[:, 1]
    b1 = np.column_stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    b2 = np.cross(thrust_vec / thrust[:, None], b1)
    q = -m * np.einsum("ij,ij->i", sample.jerk, b1) / thrust
    p = m * np.einsum("ij,ij->i", sample.jerk, b2) / thrust
    r = (yaw_rate * np.cos(pitch) - np.sin(roll) * q) / np.cos(roll)
    rates = np.column_stack([p, q, r])
    rates_dot = np.gradient(rates, dt, axis=0) if len(t_s) > 1 else np.zeros_like(rates)
    inertia = np.array(vehicle.inertia_kg_m2)
    torque = rates_dot * inertia + np.cross(rates, rates * inertia)
    state = np.column_stack([sample.pos, roll, pitch, yaw, sample.vel, rates])
    wrench = np.column_stack([thrust, torque])
    wrench_rate = np.gradient(wrench, dt, axis=0) if len(t_s) > 1 else np.zeros_like(wrench)
    return Reference(t_s, state, wrench, wrench_rate, thrust_vec, dt)
