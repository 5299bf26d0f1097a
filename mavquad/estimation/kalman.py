"""State estimation for the controllers: a Kalman filter with an external-force state, or none.

The filter carries the external NED force d as a random-walk state (ETH mav_control_rw's
offset-free design): whatever the model misses, wind drag, a wrong mass, shows up in d, and the
flat reference is recomputed to hold against it.  It predicts with the nonlinear model
(`mavquad.core.dynamics.derivative`, RK4 over one control period) and corrects with the
steady-state Kalman gain of the hover model, so a tick costs one short integration and one small
product.  That gain is the hover model's at yaw 0, so the correction is made in the heading frame
of the predicted yaw (`mavquad.core.frames.to_heading_frame`): the same filter at any heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from mavquad.core.dynamics import NU, NX, derivative, rk4_step
from mavquad.core.frames import STATE_XY_PAIRS, rotation_body_to_ned, turn_xy_pairs, wrap_angle
from mavquad.core.linear import DiscreteModel
from mavquad.core.vehicle import Vehicle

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
    # > 0: the measured velocity carries a bias of its own, a random walk this fast (a state)
    velocity_bias_walk_mps_per_sqrt_s: float = 0.0

    def measurement_sigmas(self) -> np.ndarray:
        return np.repeat(
            [self.position_m, self.attitude_rad, self.velocity_mps, self.rate_radps], 3
        ).clip(min=1e-4)


class _Propagator:
    """One control period of the nonlinear model, with the rotor lag when the model has it."""

    def __init__(self, vehicle: Vehicle, model: DiscreteModel, initial_wrench):
        self.model = model
        self.mass_kg = vehicle.mass_kg
        self.inertia = vehicle.inertia_kg_m2
        self._lag = slice(NX, model.nx)
        self._initial_wrench = initial_wrench
        if model.motor_lag:  # the rotor lag's own block of the model, taken out once
            lag_a, lag_b = model.a[self._lag, self._lag], model.b[self._lag]
            # diagonal (each wrench component lags alone): kept as floats, one per component
            assert np.count_nonzero(lag_a) == np.count_nonzero(lag_b) == NU
            self._lag_a, self._lag_b = np.diag(lag_a).tolist(), np.diag(lag_b).tolist()

    def _start_at(self, x: np.ndarray, state: np.ndarray) -> None:
        """x (the model state) at a measured state, the rotors delivering the initial wrench."""
        x[:NX] = state
        if self.model.motor_lag:
            x[self._lag] = self._initial_wrench

    def lagged(self, delivered, wrench_command) -> list[float]:
        """The wrench the rotors deliver one period on, from delivered toward a held command."""
        return [
            a * d + b * u
            for a, b, d, u in zip(self._lag_a, self._lag_b, delivered, wrench_command, strict=True)
        ]

    def predict(self, x: np.ndarray, force_ned: np.ndarray, wrench_command) -> np.ndarray:
        """The model state one period on under a held command and a constant force."""
        # on Python floats: NumPy scalars would make each of RK4's steps several times slower
        x, force = x.tolist(), force_ned.tolist()
        command = list(map(float, wrench_command))
        if self.model.motor_lag:
            after = self.lagged(x[NX:], command)
            delivered = [0.5 * (d + a) for d, a in zip(x[NX:], after, strict=True)]
        else:
            after, delivered = [], command
        mass, inertia = self.mass_kg, self.inertia
        rigid = rk4_step(
            lambda s, _: derivative(s, delivered, force, mass, inertia), x[:NX], self.model.dt_s
        )
        return np.array(rigid + after)


class PassThroughEstimator(_Propagator):
    """No estimation: the measurement is the state, d = 0; rotor-lag states run open loop."""

    def __init__(self, vehicle: Vehicle, model: DiscreteModel, initial_state, initial_wrench):
        super().__init__(vehicle, model, initial_wrench)
        self.x = np.zeros(model.nx)
        self.force_ned = np.zeros(3)
        self.position_innovation_m = 0.0  # how far the latest measurement moved the state
        self.reset(initial_state)

    def reset(self, state: np.ndarray) -> None:
        """Start again at a measured state, the rotors at the initial wrench."""
        self._start_at(self.x, state)

    def estimate(self):
        """(state, force) as they stand."""
        return self.x, self.force_ned

    def rescale_thrust(self, ratio: float, command_thrust_n: float) -> None:
        """See `KalmanEstimator.rescale_thrust`; with no force estimate only the delivered
        thrust is rescaled."""
        if self.model.motor_lag:
            self.x[NX] /= ratio

    def update(self, measurement: np.ndarray | None, wrench_command: np.ndarray):
        """(state estimate, force estimate) after a measurement (None: none arrived this tick,
        keep the last), given last tick's command."""
        if self.model.motor_lag:
            self.x[self._lag] = self.lagged(self.x[self._lag].tolist(), wrench_command)
        if measurement is not None:
            self.position_innovation_m = float(np.linalg.norm(measurement[:3] - self.x[:3]))
            self.x[:NX] = measurement
        return self.x, self.force_ned


class KalmanEstimator(_Propagator):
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
        super().__init__(vehicle, model, initial_wrench)
        nx = model.nx
        rows = {int(i): row for row, i in enumerate(measured)}
        velocity_rows = [rows[i] for i in (6, 7, 8) if i in rows]
        biased = noise.velocity_bias_walk_mps_per_sqrt_s > 0 and len(velocity_rows) == 3
        self.velocity_rows = velocity_rows if biased else []  # those that carry the bias b
        n = nx + (6 if biased else 3)
        self.nx = nx
        f = np.eye(n)
        f[:nx, :nx], f[:nx, nx : nx + 3] = model.a, model.e
        self.measured = np.array(measured)
        c = np.eye(n)[self.measured]  # the measured rows of (x, d, b)
        c[self.velocity_rows, nx + 3 :] = np.eye(n - nx - 3)  # measured velocity = v + b
        self.yaw_row = rows.get(5)
        self.position_rows = [rows[i] for i in range(3) if i in rows]
        # horizontal pairs to turn into the heading frame: measured, and of the whole (x̂, d̂, b̂)
        self._measured_pairs = [
            rows[i] for i in STATE_XY_PAIRS if i in rows and rows.get(i + 1) == rows[i] + 1
        ]
        self._state_pairs = (*STATE_XY_PAIRS, nx) + ((nx + 3,) if biased else ())
        sigmas = noise.measurement_sigmas()[self.measured]
        process = np.zeros(n)
        process[:NX] = 1e-6  # model error per step, kept small: d is where it should go
        process[NX:nx] = 1e-4
        process[nx : nx + 3] = noise.force_walk_n_per_sqrt_s**2 * model.dt_s
        process[nx + 3 :] = noise.velocity_bias_walk_mps_per_sqrt_s**2 * model.dt_s
        p = solve_discrete_are(f.T, c.T, np.diag(process), np.diag(sigmas**2))
        self.gain = p @ c.T @ np.linalg.inv(c @ p @ c.T + np.diag(sigmas**2))
        self.z = np.zeros(n)
        self.position_innovation_m = 0.0  # |measured - predicted position| of the latest update
        self.reset(np.zeros(NX) if initial_state is None else initial_state)

    def reset(self, state: np.ndarray) -> None:
        """Start again at a measured state: the rotors at the initial wrench, no force."""
        self.z[:] = 0.0
        self._start_at(self.z, state)

    def estimate(self):
        """(x̂, d̂) as they stand."""
        return self.z[: self.nx], self.z[self.nx : self.nx + 3]

    def rescale_thrust(self, ratio: float, command_thrust_n: float) -> None:
        """From now on the vehicle delivers ratio times the thrust per command (its hover
        thrust learned, `mavquad.estimation.hover_thrust`): the delivered thrust the model
        carries (else the last command's, command_thrust_n) shrinks by ratio, and the force
        estimate takes over none of the difference: it held that part, which the thrust now
        explains (the predicted motion stays as it was)."""
        z = self.z
        thrust_n = command_thrust_n
        if self.model.motor_lag:
            thrust_n = z[NX]
            z[NX] /= ratio
        body_down_ned = rotation_body_to_ned(*z[3:6])[:, 2]
        z[self.nx : self.nx + 3] -= thrust_n * (1.0 - 1.0 / ratio) * body_down_ned

    def update(self, measurement: np.ndarray | None, wrench_command: np.ndarray):
        """Predict over one period with last tick's command, correct with this measurement
        (None: none arrived this tick, predict only); returns (x̂, d̂)."""
        nx = self.nx
        z = np.concatenate(
            [self.predict(self.z[:nx], self.z[nx : nx + 3], wrench_command), self.z[nx:]]
        )
        if measurement is not None:
            innovation = measurement[self.measured] - z[self.measured]
            if self.velocity_rows:
                innovation[self.velocity_rows] -= z[nx + 3 :]
            if self.yaw_row is not None:
                innovation[self.yaw_row] = wrap_angle(innovation[self.yaw_row])
            self.position_innovation_m = math.hypot(*innovation[self.position_rows].tolist())
            heading = z[5]
            innovation = turn_xy_pairs(innovation, self._measured_pairs, -heading)
            z = z + turn_xy_pairs(self.gain @ innovation, self._state_pairs, heading)
        self.z = z
        return z[:nx], z[nx : nx + 3]
