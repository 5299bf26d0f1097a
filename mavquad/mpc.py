"""Linear MPC on OSQP: the QP is built once; each tick only updates vectors and warm-starts.

Decision variables z = (e_0 … e_N, δu_0 … δu_{N-1}): errors from the flat reference over the
horizon (`mavquad.control`), so the cost is fixed and the reference preview enters the bounds:

    min  Σ_k e_kᵀ Q e_k + δu_kᵀ R δu_k + e_Nᵀ P e_N               P: discrete Riccati solution
    s.t. e_0 = x̂ - x_ref,0,   e_{k+1} = A e_k + B δu_k
         f_min ≤ M⁻¹ (u_ref,k + δu_k) ≤ f_max                    every rotor within its limits
         x_ref,k + e_k inside the tilt polygon and above the floor   for k = 1 … N

With P from the Riccati equation the MPC equals the LQR wherever no constraint is active.
A solve that fails or hits its iteration limit falls back to the saturated LQR for that tick.
"""

from __future__ import annotations

import math
import time

import numpy as np
import osqp
from scipy import sparse

from mavquad.control import (
    ControlOutput,
    LQRController,
    Weights,
    model_reference,
    saturated_output,
    state_error,
)
from mavquad.linear import DiscreteModel
from mavquad.mixer import Mixer
from mavquad.vehicle import Vehicle

# The tilt limit as a 16-gon inscribed in the circle roll² + pitch² ≤ t² (which itself holds
# the true tilt acos(cos roll cos pitch) below t): 8 two-sided rows n_i · (roll, pitch) ≤ c t.
_TILT_SIDES = 16
_TILT_NORMALS = np.array(
    [(math.cos(a), math.sin(a)) for a in np.arange(_TILT_SIDES // 2) * 2 * math.pi / _TILT_SIDES]
)
_TILT_INSCRIBED = math.cos(math.pi / _TILT_SIDES)


class MPCController:
    """Constrained linear MPC tracking a reference preview over its whole horizon."""

    name = "mpc"

    def __init__(
        self,
        vehicle: Vehicle,
        model: DiscreteModel,
        weights: Weights = Weights(),
        horizon: int = 20,
        tilt_max_rad: float = math.radians(45.0),
        floor_altitude_m: float = 0.0,
        eps: float = 1e-4,
        max_iter: int = 4000,
    ):
        if horizon < 1:
            raise ValueError(f"MPC horizon must be >= 1, got {horizon}")
        self.vehicle = vehicle
        self.model = model
        self.horizon = horizon
        self.tau_m_s = vehicle.motor_time_constant_s
        self.mixer = Mixer.for_vehicle(vehicle)
        self.lqr = LQRController(vehicle, model, weights)
        self.q = weights.q_matrix(model.nx)
        self.r = weights.r_matrix()
        self.fallback_count = 0
        self._floor_z_ned = -floor_altitude_m
        self._build(tilt_max_rad, eps, max_iter)

    def _build(self, tilt_max_rad: float, eps: float, max_iter: int) -> None:
        n, nx, nu = self.horizon, self.model.nx, 4
        a, b = self.model.a, self.model.b
        self._nxv = (n + 1) * nx
        cost = sparse.block_diag(
            [
                sparse.kron(sparse.eye(n), self.q),
                self.lqr.riccati,
                sparse.kron(sparse.eye(n), self.r),
            ],
            format="csc",
        )
        dynamics = sparse.hstack(
            [
                sparse.kron(sparse.eye(n + 1), -sparse.eye(nx))
                + sparse.kron(sparse.eye(n + 1, k=-1), a),
                sparse.kron(sparse.vstack([sparse.csc_matrix((1, n)), sparse.eye(n)]), b),
            ]
        )
        rotor = sparse.hstack(
            [sparse.csc_matrix((n * nu, self._nxv)), sparse.kron(sparse.eye(n), self.mixer.inverse)]
        )
        tilt_rows = np.zeros((len(_TILT_NORMALS), nx))
        tilt_rows[:, 3:5] = _TILT_NORMALS
        floor_row = np.zeros((1, nx))
        floor_row[0, 2] = 1.0
        later = sparse.hstack([sparse.csc_matrix((n, 1)), sparse.eye(n)])  # stages 1..N
        state_rows = sparse.vstack([tilt_rows, floor_row])
        states = sparse.hstack(
            [sparse.kron(later, state_rows), sparse.csc_matrix((state_rows.shape[0] * n, n * nu))]
        )
        constraints = sparse.vstack([dynamics, rotor, states], format="csc")
        self._tilt_rows = tilt_rows[:, 3:5]
        self._tilt_bound = np.full(len(_TILT_NORMALS), _TILT_INSCRIBED * tilt_max_rad)
        self._lower = np.zeros(constraints.shape[0])
        self._upper = np.zeros(constraints.shape[0])
        self._rotor_rows = slice(self._nxv, self._nxv + n * nu)
        self._state_rows = slice(self._nxv + n * nu, None)
        self._solver = osqp.OSQP()
        self._solver.setup(
            cost,
            np.zeros(cost.shape[0]),
            constraints,
            self._lower,
            self._upper,
            verbose=False,
            warm_starting=True,
            polishing=False,
            eps_abs=eps,
            eps_rel=eps,
            max_iter=max_iter,
        )
        self._solved = osqp.SolverStatus.OSQP_SOLVED

    def command(self, x, ref_state, ref_wrench, ref_wrench_rate) -> ControlOutput:
        """Solve for this tick; the ref arrays hold horizon + 1 samples from now."""
        started = time.perf_counter()
        n, nx = self.horizon, self.model.nx
        x_ref, u_ref = model_reference(
            self.model, self.tau_m_s, ref_state, ref_wrench, ref_wrench_rate
        )
        error = state_error(x, x_ref[0])
        lower, upper = self._lower, self._upper
        lower[:nx] = upper[:nx] = -error
        rotor_ref = (u_ref[:n] @ self.mixer.inverse.T).ravel()
        lower[self._rotor_rows] = self.mixer.thrust_min_n - rotor_ref
        upper[self._rotor_rows] = self.mixer.thrust_max_n - rotor_ref
        tilt_ref = x_ref[1:, 3:5] @ self._tilt_rows.T
        floor = max(self._floor_z_ned, x[2]) - x_ref[1:, 2]
        states_lower = np.column_stack([-self._tilt_bound - tilt_ref, np.full(n, -np.inf)])
        states_upper = np.column_stack([self._tilt_bound - tilt_ref, floor])
        lower[self._state_rows] = states_lower.ravel()
        upper[self._state_rows] = states_upper.ravel()
        self._solver.update(l=lower, u=upper)
        result = self._solver.solve()
        if result.info.status_val == self._solved:
            du = result.x[self._nxv : self._nxv + 4]
            u = u_ref[0] + du
            fallback = False
        else:
            u = self.lqr.law(x, x_ref[0], u_ref[0])
            fallback = True
            self.fallback_count += 1
        solve_ms = (time.perf_counter() - started) * 1e3
        return saturated_output(
            self.mixer,
            u,
            fallback=fallback,
            solve_ms=solve_ms,
            info={"iterations": result.info.iter, "status": result.info.status},
        )
