"""Linear hover models for the controllers: continuous, and exact zero-order-hold discrete.

The discrete model may carry the rotor lag as four extra states, the wrench the rotors actually
deliver, so the controller predicts the delay between a command and the force it makes:

    x⁺ = A x + B u + E d          x: 12 states (+ 4 delivered-wrench states with the lag)
                                  u: commanded wrench minus hover wrench
                                  d: external NED force (N), held over the step
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from mavquad.core.dynamics import NU, NX, force_input_matrix, hover_jacobians
from mavquad.core.vehicle import Vehicle


@dataclass(frozen=True)
class DiscreteModel:
    """x⁺ = a x + b u + e d, sampled every dt_s; nx is 12, or 16 with the rotor lag."""

    a: np.ndarray
    b: np.ndarray
    e: np.ndarray
    dt_s: float
    motor_lag: bool

    @property
    def nx(self) -> int:
        return self.a.shape[0]


def continuous_model(vehicle: Vehicle, motor_lag: bool = False):
    """(A, B, E) of the hover model, optionally with rotor lag as a first-order wrench filter."""
    a12, b12 = hover_jacobians(vehicle)
    e12 = force_input_matrix(vehicle)
    if not motor_lag:
        return a12, b12, e12
    tau = vehicle.motor_time_constant_s
    n = NX + NU
    a = np.zeros((n, n))
    a[:NX, :NX] = a12
    a[:NX, NX:] = b12
    a[NX:, NX:] = -np.eye(NU) / tau
    b = np.zeros((n, NU))
    b[NX:, :] = np.eye(NU) / tau
    e = np.zeros((n, 3))
    e[:NX] = e12
    return a, b, e


def discretize(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization via the matrix exponential of [[A, B], [0, 0]]."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a
    block[:n, n:] = b
    phi = expm(block * dt_s)
    return phi[:n, :n], phi[:n, n:]


def discrete_model(vehicle: Vehicle, dt_s: float, motor_lag: bool = True) -> DiscreteModel:
    """The hover model sampled at dt_s, inputs and force held constant over each step."""
    a, b, e = continuous_model(vehicle, motor_lag)
    ad, bd_full = discretize(a, np.hstack([b, e]), dt_s)
    return DiscreteModel(ad, bd_full[:, :NU], bd_full[:, NU:], dt_s, motor_lag)
