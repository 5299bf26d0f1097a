"""The 12-state rigid-body model of a quadcopter, in MAVLink's frames.

State x = (x, y, z, roll, pitch, yaw, vx, vy, vz, p, q, r): NED position (m), ZYX Euler angles
(rad), NED velocity (m/s), body FRD rates (rad/s).  Input: the wrench (T, τx, τy, τz) of
`mavquad.core.mixer`, plus an external NED force (drag, wind, ground) in newtons.

    d(pos)/dt   = v
    d(euler)/dt = W(roll, pitch) ω                       (paper eq. 12)
    d(v)/dt     = g e_z + (R (0, 0, -T) + F_ext) / m      (R body-to-NED, paper eq. 6)
    d(ω)/dt     = J⁻¹ (τ - ω × J ω)                       (paper eq. 14)

Written with scalar `math` because the plant evaluates it 4000 times per simulated second.
"""

from __future__ import annotations

import math

import numpy as np

from mavquad.core.vehicle import GRAVITY_MPS2, Vehicle

STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "p", "q", "r")
NX = 12
NU = 4
POS, EULER, VEL, RATES = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


def derivative(state, wrench, force_ned, mass_kg, inertia_kg_m2) -> list[float]:
    """dx/dt of the nonlinear model for one state, wrench and external NED force."""
    _, _, _, roll, pitch, yaw, vx, vy, vz, p, q, r = state
    thrust, tau_x, tau_y, tau_z = wrench
    jxx, jyy, jzz = inertia_kg_m2
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    tp = sp / cp
    # third column of R times -T: the thrust vector in NED
    a_thrust = -thrust / mass_kg
    ax = a_thrust * (cr * sp * cy + sr * sy) + force_ned[0] / mass_kg
    ay = a_thrust * (cr * sp * sy - sr * cy) + force_ned[1] / mass_kg
    az = a_thrust * (cr * cp) + force_ned[2] / mass_kg + GRAVITY_MPS2
    return [
        vx,
        vy,
        vz,
        p + (sr * q + cr * r) * tp,
        cr * q - sr * r,
        (sr * q + cr * r) / cp,
        ax,
        ay,
        az,
        (tau_x - (jzz - jyy) * q * r) / jxx,
        (tau_y - (jxx - jzz) * p * r) / jyy,
        (tau_z - (jyy - jxx) * p * q) / jzz,
    ]


def rk4_step(rates, x, h: float) -> list[float]:
    """x one classical Runge-Kutta step of h seconds on, for dx/dt = rates(x, share).

    share is the stage's time as a share of the step (0, 0.5, 0.5, 1), for inputs that change
    over it.  x and rates(...) are flat sequences of floats (lists, or 1-D arrays); the result
    is a list.  Plain floats, because the plant takes 1000 of these steps per simulated second
    (and zips not strict: rates returns x's length, and strict costs a quarter of the step).
    """
    half = 0.5 * h
    k1 = rates(x, 0.0)
    k2 = rates([a + half * b for a, b in zip(x, k1)], 0.5)  # noqa: B905
    k3 = rates([a + half * b for a, b in zip(x, k2)], 0.5)  # noqa: B905
    k4 = rates([a + h * b for a, b in zip(x, k3)], 1.0)  # noqa: B905
    s = h / 6.0
    return [a + s * (b + 2.0 * (c + d) + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]  # noqa: B905


def hover_wrench(vehicle: Vehicle) -> np.ndarray:
    """The wrench that holds the vehicle still: thrust equal to weight, no torque."""
    return np.array([vehicle.weight_n, 0.0, 0.0, 0.0])


def hover_jacobians(vehicle: Vehicle, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Analytic ∂f/∂x and ∂f/∂u at hover (level, still, thrust = weight) with heading `yaw`."""
    g = GRAVITY_MPS2
    a = np.zeros((NX, NX))
    a[POS, VEL] = np.eye(3)
    a[EULER, RATES] = np.eye(3)  # W = I when level
    cy, sy = math.cos(yaw), math.sin(yaw)
    # d/d(roll, pitch) of -g R e_z at roll = pitch = 0
    a[6, 3], a[7, 3] = -g * sy, g * cy
    a[6, 4], a[7, 4] = -g * cy, -g * sy
    b = np.zeros((NX, NU))
    b[8, 0] = -1.0 / vehicle.mass_kg
    b[9:12, 1:4] = np.diag([1.0 / j for j in vehicle.inertia_kg_m2])
    return a, b


def force_input_matrix(vehicle: Vehicle) -> np.ndarray:
    """∂f/∂F_ext (12x3): how an external NED force enters the state derivative."""
    e = np.zeros((NX, 3))
    e[VEL, :] = np.eye(3) / vehicle.mass_kg
    return e
