"""Differential flatness: a trajectory's position, its derivatives and yaw -> full state and
wrench references (the paper's FMPC idea), sampled once on the controller's time grid.

    T b3 = m (g e_z - a)                     body z axis b3 and thrust T from acceleration
    R = [b1 b2 b3], b1 ∥ (-sin ψ, cos ψ, 0) × b3    (so that ψ is the ZYX yaw)
    q = -m j·b1 / T,  p = m j·b2 / T,  r from ψ'          rates from jerk
    τ = J ω' + ω × J ω                                    torques (ω' by differencing)

Feeding these as references lets the controller anticipate instead of lagging behind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mavquad.mixer import Mixer
from mavquad.trajectories import SmoothMove
from mavquad.vehicle import GRAVITY_MPS2, Vehicle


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

    def window(self, k: int, length: int, force_ned=None):
        """(state (L, 12), wrench (L, 4), wrench rate (L, 4)) for ticks k … k+L-1 under a
        constant external force, holding the last sample past the end."""
        idx = np.minimum(np.arange(k, k + length), len(self.t_s) - 1)
        state, wrench = self.state[idx], self.wrench[idx]
        if force_ned is not None and np.any(force_ned):
            state, wrench = state.copy(), wrench.copy()
            euler, thrust = attitude_and_thrust(
                self.thrust_vector_n[idx] + force_ned, state[:, 5]
            )
            state[:, 3:5] = euler[:, :2]
            wrench[:, 0] = thrust
        return state, wrench, self.wrench_rate[idx]


def attitude_and_thrust(thrust_vector_n: np.ndarray, yaw: np.ndarray):
    """ZYX Euler angles (L, 3) and thrust (L,) that point body -z along each thrust vector."""
    thrust = np.linalg.norm(thrust_vector_n, axis=1)
    b3 = thrust_vector_n / thrust[:, None]
    # ZYX yaw ψ keeps body x perpendicular to the horizontal axis y_c = (-sin ψ, cos ψ, 0)
    y_c = np.column_stack([-np.sin(yaw), np.cos(yaw), np.zeros(len(yaw))])
    b1 = np.cross(y_c, b3)
    b1 /= np.linalg.norm(b1, axis=1)[:, None]
    b2 = np.cross(b3, b1)
    # R = [b1 b2 b3]; the same extraction as frames.euler_from_rotation, vectorized
    euler = np.column_stack(
        [
            np.arctan2(b2[:, 2], b3[:, 2]),
            -np.arcsin(np.clip(b1[:, 2], -1.0, 1.0)),
            np.arctan2(b1[:, 1], b1[:, 0]),
        ]
    )
    return euler, thrust


def flat_reference(vehicle: Vehicle, trajectory, t_s: np.ndarray) -> Reference:
    """State and wrench references for `trajectory` on the uniform time grid t_s."""
    t_s = np.asarray(t_s, dtype=float)
    sample = trajectory.sample(t_s)
    m = vehicle.mass_kg
    thrust_vec = m * (np.array([0.0, 0.0, GRAVITY_MPS2]) - sample.acc)
    euler, thrust = attitude_and_thrust(thrust_vec, sample.yaw)
    roll, pitch = euler[:, 0], euler[:, 1]
    b1 = np.column_stack(
        [np.cos(pitch) * np.cos(sample.yaw), np.cos(pitch) * np.sin(sample.yaw), -np.sin(pitch)]
    )
    b2 = np.cross(thrust_vec / thrust[:, None], b1)
    q = -m * np.einsum("ij,ij->i", sample.jerk, b1) / thrust
    p = m * np.einsum("ij,ij->i", sample.jerk, b2) / thrust
    r = (sample.yaw_rate * np.cos(pitch) - np.sin(roll) * q) / np.cos(roll)
    rates = np.column_stack([p, q, r])
    dt = float(t_s[1] - t_s[0]) if len(t_s) > 1 else 1.0
    rates_dot = np.gradient(rates, dt, axis=0) if len(t_s) > 1 else np.zeros_like(rates)
    inertia = np.array(vehicle.inertia_kg_m2)
    torque = rates_dot * inertia + np.cross(rates, rates * inertia)
    state = np.column_stack([sample.pos, roll, pitch, sample.yaw, sample.vel, rates])
    wrench = np.column_stack([thrust, torque])
    wrench_rate = np.gradient(wrench, dt, axis=0) if len(t_s) > 1 else np.zeros_like(wrench)
    return Reference(t_s, state, wrench, wrench_rate, thrust_vec, dt)


def reference_margins(vehicle: Vehicle, reference: Reference) -> tuple[float, float]:
    """(max tilt in rad, max rotor thrust as a share of its limit) a reference asks for."""
    tilt = np.arccos(np.clip(np.cos(reference.state[:, 3]) * np.cos(reference.state[:, 4]), -1, 1))
    rotor = Mixer.for_vehicle(vehicle).rotor_thrusts(reference.wrench.T)
    return float(tilt.max()), float(rotor.max() / vehicle.motor_thrust_max_n)


def fastest_feasible_duration(
    vehicle: Vehicle,
    start_ned,
    end_ned,
    tilt_max_rad: float,
    thrust_share_max: float = 0.85,
    dt_s: float = 0.005,
) -> float:
    """Shortest `SmoothMove` duration whose flat reference stays within the tilt limit and a
    share of rotor thrust, found by bisection: a step shaped to the vehicle's limits."""

    def feasible(duration: float) -> bool:
        move = SmoothMove(start_ned, end_ned, duration)
        ref = flat_reference(vehicle, move, np.arange(0.0, duration + dt_s, dt_s))
        tilt, thrust_share = reference_margins(vehicle, ref)
        return tilt <= tilt_max_rad and thrust_share <= thrust_share_max

    lo, hi = 0.05, 0.5
    while not feasible(hi):
        lo, hi = hi, hi * 2
        if hi > 100:
            raise ValueError("no feasible duration below 100 s for this move")
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if feasible(mid) else (mid, hi)
    return hi
