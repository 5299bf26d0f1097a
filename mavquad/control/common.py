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

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from mavquad.core.dynamics import NX
from mavquad.core.frames import wrap_angle
from mavquad.core.linear import DiscreteModel
from mavquad.core.mixer import Mixer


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
    altitude: float | None = None  # the z position's weight; None: `position`'s
    climb: float | None = None  # the z velocity's weight; None: `velocity`'s

    def q_matrix(self, nx: int) -> np.ndarray:
        z = self.position if self.altitude is None else self.altitude
        vz = self.velocity if self.climb is None else self.climb
        diag = [self.position] * 2 + [z] + [self.attitude] * 3
        diag += [self.velocity] * 2 + [vz] + [self.rates] * 3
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


class Controller(Protocol):
    """What the control tick asks of a controller (`LQRController`, `MPCController`,
    `OpenLoopController`): the reference samples it reads and the command for a tick."""

    name: str
    horizon: int  # ticks past now its reference window reaches
    preview_ticks: np.ndarray  # the ticks ahead it reads the reference at (0 first)

    def command(self, x, ref_state, ref_wrench, ref_wrench_rate) -> ControlOutput:
        """The command for state x, the reference sampled at `preview_ticks`."""


def model_reference(
    model: DiscreteModel, tau_m_s: float, ref_state, ref_wrench, ref_wrench_rate, hold_s=None
):
    """(x_ref (L, nx), u_ref (L, 4)): the flat reference in the controller model's coordinates.

    A command is held for its step (one period, or `hold_s` (L,) per sample on a coarser
    grid), so it leads by half of it to match the reference's average over it, and by the motor
    time constant when the model knows the rotor lag.
    """
    hold_s = model.dt_s if hold_s is None else np.asarray(hold_s)[:, None]
    lead_s = 0.5 * hold_s + (tau_m_s if model.motor_lag else 0.0)
    u_ref = ref_wrench + lead_s * ref_wrench_rate
    if not model.motor_lag:
        return ref_state, u_ref
    return np.hstack([ref_state, ref_wrench]), u_ref


def state_error(x: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
    """x - x_ref with the yaw difference wrapped to (-π, π]."""
    error = x - x_ref
    error[..., 5] = wrap_angle(error[..., 5])
    return error


def saturated_output(mixer: Mixer, wrench: np.ndarray, **kwargs) -> ControlOutput:
    """Wrench command clipped to what the rotors can make."""
    thrusts, saturated = mixer.saturate(wrench)
    return ControlOutput(mixer.wrench(thrusts), thrusts, saturated, **kwargs)
