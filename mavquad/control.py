"""What MPC and LQR share: weights, model-coordinate references, saturation, the LQR law.

Both controllers command the wrench (T, τx, τy, τz) and work on the error from the flat
reference (the paper's FMPC idea): the reference carries the exact nonlinear feed-forward
(attitude, rates, thrust, torques that fly the trajectory, already holding against the
estimated external force), and the hover model's error dynamics

    e⁺ = A e + B δu,   e = x - x_ref,   δu = u - u_ref

correct what the feed-forward misses.  With the rotor lag in the model the state carries four
more entries, the wrench the rotors deliver, and the command reference leads the delivered one
by the motor time constant (`model_reference`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mavquad.linear import DiscreteModel
from mavquad.lqr import dlqr
from mavquad.mixer import Mixer
from mavquad.model import NX
from mavquad.vehicle import Vehicle


@dataclass(frozen=True)
class Weights:
    """Diagonal cost weights on errors from the reference; position dominates, as in the paper."""

    position: float = 150.0
    attitude: float = 40.0
    velocity: float = 15.0
    rates: float = 0.5
    thrust: float = 0.05
    torque: float = 20.0
    delivered_wrench: float = 0.0

    def q_matrix(self, nx: int) -> np.ndarray:
        diag = [self.position] * 3 + [self.attitude] * 3 + [self.velocity] * 3 + [self.rates] * 3
        diag += [self.delivered_wrench] * (nx - NX)
        return np.diag(diag)

    def r_matrix(self) -> np.ndarray:
        return np.diag([self.thrust, self.torque, self.torque, self.torque])


@dataclass
class ControlOutput:
    """One tick's command and what it cost to find it."""

    wrench: np.ndarray
    rotor_thrusts_n: np.ndarray
    saturated: bool
    fallback: bool = False
    solve_ms: float = 0.0
    predicted_state: np.ndarray | None = None  # the model's 12-state one tick ahead
    info: dict = field(default_factory=dict)


def model_reference(model: DiscreteModel, tau_m_s: float, ref_state, ref_wrench, ref_wrench_rate):
    """(x_ref (L, nx), u_ref (L, 4)): the flat reference in the controller model's coordinates.

    A command is held for one period, so it leads by half a period to match the reference's
    average over it, and by the motor time constant when the model knows the rotor lag.
    """
    lead_s = 0.5 * model.dt_s + (tau_m_s if model.motor_lag else 0.0)
    u_ref = ref_wrench + lead_s * ref_wrench_rate
    if not model.motor_lag:
        return ref_state, u_ref
    return np.hstack([ref_state, ref_wrench]), u_ref


def state_error(x: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
    """x - x_ref with the yaw difference wrapped to (-π, π]."""
    error = x - x_ref
    error[..., 5] = (error[..., 5] + np.pi) % (2 * np.pi) - np.pi
    return error


def saturated_output(mixer: Mixer, wrench: np.ndarray, **kwargs) -> ControlOutput:
    """Wrench command clipped to what the rotors can make."""
    thrusts, saturated = mixer.saturate(wrench)
    return ControlOutput(mixer.wrench(thrusts), thrusts, saturated, **kwargs)


class LQRController:
    """Discrete LQR on the error dynamics: u = u_ref - K (x - x_ref), then saturated."""

    name = "lqr"
    horizon = 1

    def __init__(self, vehicle: Vehicle, model: DiscreteModel, weights: Weights = Weights()):
        self.model = model
        self.tau_m_s = vehicle.motor_time_constant_s
        self.mixer = Mixer.for_vehicle(vehicle)
        self.gain, self.riccati = dlqr(
            model.a, model.b, weights.q_matrix(model.nx), weights.r_matrix()
        )

    def law(self, x: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
        return u_ref - self.gain @ state_error(x, x_ref)

    def predict(self, x, x_ref, u_ref, u) -> np.ndarray:
        """The model's 12-state one tick ahead under command u (refs hold two samples)."""
        error = self.model.a @ state_error(x, x_ref[0]) + self.model.b @ (u - u_ref[0])
        return x_ref[1, :NX] + error[:NX]

    def command(self, x, ref_state, ref_wrench, ref_wrench_rate) -> ControlOutput:
        """The LQR law for this tick; the ref arrays hold at least two samples."""
        started = time.perf_counter()
        x_ref, u_ref = model_reference(
            self.model, self.tau_m_s, ref_state[:2], ref_wrench[:2], ref_wrench_rate[:2]
        )
        u = self.law(x, x_ref[0], u_ref[0])
        return saturated_output(
            self.mixer,
            u,
            solve_ms=(time.perf_counter() - started) * 1e3,
            predicted_state=self.predict(x, x_ref, u_ref, u),
        )


class OpenLoopController:
    """No feedback: the reference wrench fed forward, to show the open-loop instability."""

    name = "openloop"
    horizon = 0

    def __init__(self, vehicle: Vehicle):
        self.mixer = Mixer.for_vehicle(vehicle)

    def command(self, x, ref_state, ref_wrench, ref_wrench_rate) -> ControlOutput:
        return saturated_output(self.mixer, ref_wrench[0])
