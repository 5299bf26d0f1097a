"""State estimation for the controllers: a Kalman filter with an external-force state, or none.

The filter carries the external NED force d as a random-walk state (ETH mav_control_rw's
offset-free design): whatever the model misses, wind drag, a wrong mass, shows up in d, and the
flat reference is recomputed to hold against it.  It predicts with the nonlinear model
(`mavquad.model.derivative`, RK4 over one control period) and corrects with the steady-state
Kalman gain of the hover model, so a tick costs one short integration and one small product.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from mavquad.linear import DiscreteModel
from mavquad.model import NX, derivative
from mavquad.vehicle import Vehicle

MEASURED_ALL = tuple(range(NX))
MEASURED_POSE = (0, 1, 2, 3, 4, 5)


@dataclass(frozen=True)
class NoiseLevels:
    """Standard deviations the filter assumes for each measured group (floored to stay proper)."""

    position_m: float = 0.005
    attitude_rad: float = math.radians(0.2)
    velocity_mps: float = 0.02
    rate_radps: float = 0.02
    force_walk_n_per_sqrt_s: float = 4.0

    def measurement_sigmas(self) -> np.ndarray:
        return np.repeat(
            [self.position_m, self.attitude_rad, self.velocity_mps, self.rate_radps], 3
        ).clip(min=1e-4)


class OpenLoopLag:
    """No estimation: the measurement is the state, d = 0; rotor-lag states run open loop."""

    def __init__(self, model: DiscreteModel, initial_wrench):
        self.model = model
        self.x = np.zeros(model.nx)
        self.x[NX:] = initial_wrench if model.motor_lag else []
        self.force_ned = np.zeros(3)

    def update(self, measurement: np.ndarray | None, wrench_command: np.ndarray):
        """(state estimate, force estimate) after a measurement (None: none arrived this tick,
        keep the last), given last tick's command."""
        if self.model.motor_lag:
            lag = slice(NX, self.model.nx)
            self.x[lag] = self.model.a[lag, lag] @ self.x[lag] + self.model.b[lag] @ wrench_command
        if measurement is not None:
            self.x[:NX] = measurement
        return self.x, self.force_ned


def _rk4(x, wrench, force, dt, mass, inertia):
    k1 = np.array(derivative(x, wrench, force, mass, inertia))
    k2 = np.array(derivative(x + 0.5 * dt * k1, wrench, force, mass, inertia))
    k3 = np.array(derivative(x + 0.5 * dt * k2, wrench, force, mass, inertia))
    k4 = np.array(derivative(x + dt * k3, wrench, force, mass, inertia))
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


class KalmanEstimator:
    """Constant-gain extended Kalman filter over (model state, external NED force)."""

    def __init__(
        self,
        vehicle: Vehicle,
        model: DiscreteModel,
        noise: NoiseLevels = NoiseLevels(),
        measured=MEASURED_ALL,
        initial_state=None,
        initial_wrench=None,
    ):
        nx = model.nx
        n = nx + 3
        self.model = model
        self.nx = nx
        self.mass_kg = vehicle.mass_kg
        self.inertia = vehicle.inertia_kg_m2
        f = np.block([[model.a, model.e], [np.zeros((3, nx)), np.eye(3)]])
        self.measured = np.array(measured)
        self.c = np.eye(n)[self.measured]
        self.yaw_row = int(np.flatnonzero(self.measured == 5)[0]) if 5 in measured else None
        sigmas = noise.measurement_sigmas()[self.measured]
        process = np.zeros(n)
        process[:NX] = 1e-6  # model error per step, kept small: d is where it should go
        process[NX:nx] = 1e-4
        process[nx:] = noise.force_walk_n_per_sqrt_s**2 * model.dt_s
        p = solve_discrete_are(f.T, self.c.T, np.diag(process), np.diag(sigmas**2))
        self.gain = p @ self.c.T @ np.linalg.inv(self.c @ p @ self.c.T + np.diag(sigmas**2))
        self.z = np.zeros(n)
        if initial_state is not None:
            self.z[:NX] = initial_state
        if model.motor_lag:
            self.z[NX:nx] = initial_wrench
        self._lag = slice(NX, nx)

    def update(self, measurement: np.ndarray | None, wrench_command: np.ndarray):
        """Predict over one period with last tick's command, correct with this measurement
        (None: none arrived this tick, predict only)."""
        z, model = self.z, self.model
        force = z[self.nx :]
        if model.motor_lag:
            lag = self._lag
            delivered = z[lag].copy()
            z[lag] = model.a[lag, lag] @ delivered + model.b[lag] @ wrench_command
            delivered = 0.5 * (delivered + z[lag])
        else:
            delivered = wrench_command
        z[:NX] = _rk4(z[:NX], delivered, force, model.dt_s, self.mass_kg, self.inertia)
        if measurement is None:
            return z[: self.nx], z[self.nx :]
        innovation = measurement[self.measured] - self.c @ z
        if self.yaw_row is not None:
            innovation[self.yaw_row] = (innovation[self.yaw_row] + np.pi) % (2 * np.pi) - np.pi
        self.z = z + self.gain @ innovation
        return self.z[: self.nx], self.z[self.nx :]
