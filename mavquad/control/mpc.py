"""Linear MPC on OSQP: the QP is built once; each tick only updates vectors and warm-starts.

Decision variables z = (e_0 … e_N, δu_0 … δu_{N-1}): errors from the flat reference over the
horizon (`mavquad.control.common`), so the cost is fixed and the reference preview enters the
bounds:

    min  Σ_k e_kᵀ Q e_k + δu_kᵀ R δu_k + e_Nᵀ P e_N               P: discrete Riccati solution
    s.t. e_0 = x̂ - x_ref,0,   e_{k+1} = A e_k + B δu_k
         f_min ≤ M⁻¹ (u_ref,k + δu_k) ≤ f_max                    every rotor within its limits
         x_ref,k + e_k inside the tilt polygon and above the floor   for k = 1 … N (soft)

With P from the Riccati equation the MPC equals the LQR wherever no constraint is active.
A solve that fails or hits its iteration limit falls back to the saturated LQR for that tick.
"""

from __future__ import annotations

import math
import time

import numpy as np
import osqp
from scipy import sparse

from mavquad.control.common import (
    ControlOutput,
    Weights,
    model_reference,
    saturated_output,
    state_error,
)
from mavquad.control.lqr import LQRController
from mavquad.core.dynamics import NX
from mavquad.core.linear import DiscreteModel
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import Vehicle

# The tilt limit as a 16-gon inscribed in the circle roll² + pitch² ≤ t² (which itself holds
# the true tilt acos(cos roll cos pitch) below t): 8 two-sided rows n_i · (roll, pitch) ≤ c t.
_TILT_SIDES = 16
_TILT_NORMALS = np.array(
    [(math.cos(a), math.sin(a)) for a in np.arange(_TILT_SIDES // 2) * 2 * math.pi / _TILT_SIDES]
)
_TILT_INSCRIBED = math.cos(math.pi / _TILT_SIDES)
# Tilt and floor are soft: a slack per stage with an exact (linear) and a quadratic penalty, so
# the QP stays feasible when the state starts outside them (a gust) and returns inside.
SLACK_LINEAR = 1e3
# Warm-started ticks converge in a few iterations; OSQP's default test every 25 wastes ~20
CHECK_TERMINATION_EVERY = 5
SLACK_QUADRATIC = 1e4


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
        self.eps, self.max_iter = eps, max_iter
        self._floor_z_ned = -floor_altitude_m
        self._build(tilt_max_rad, eps, max_iter)

    def _build(self, tilt_max_rad: float, eps: float, max_iter: int) -> None:
        n, nx, nu = self.horizon, self.model.nx, 4
        a, b = self.model.a, self.model.b
        sides = len(_TILT_NORMALS)
        self._nxv = (n + 1) * nx
        widths = (self._nxv, n * nu, n, n)  # errors, input corrections, tilt and floor slacks

        def block_row(*parts):
            """One block row of the constraint matrix: a part (or None) per variable group."""
            rows = next(p.shape[0] for p in parts if p is not None)
            return sparse.hstack(
                [
                    sparse.csc_matrix((rows, w)) if p is None else p
                    for p, w in zip(parts, widths, strict=True)
                ]
            )

        later = sparse.hstack([sparse.csc_matrix((n, 1)), sparse.eye(n)])  # stages 1..N
        tilt_rows = np.zeros((sides, nx))
        tilt_rows[:, 3:5] = _TILT_NORMALS
        floor_row = np.zeros((1, nx))
        floor_row[0, 2] = 1.0
        per_stage = sparse.kron(sparse.eye(n), np.ones((sides, 1)))
        tilt = sparse.kron(later, tilt_rows)
        first_input = sparse.vstack([sparse.csc_matrix((1, n)), sparse.eye(n)])
        constraints = sparse.vstack(
            [
                block_row(
                    sparse.kron(sparse.eye(n + 1), -sparse.eye(nx))
                    + sparse.kron(sparse.eye(n + 1, k=-1), a),
                    sparse.kron(first_input, b),
                    None,
                    None,
                ),
                block_row(None, sparse.kron(sparse.eye(n), self.mixer.inverse), None, None),
                block_row(tilt, None, -per_stage, None),  # n·angles - s ≤ bound
                block_row(tilt, None, per_stage, None),  # n·angles + s ≥ -bound
                block_row(sparse.kron(later, floor_row), None, None, -sparse.eye(n)),
                block_row(None, None, sparse.eye(n), None),
                block_row(None, None, None, sparse.eye(n)),
            ],
            format="csc",
        )
        cost = sparse.block_diag(
            [
                sparse.kron(sparse.eye(n), self.q),
                self.lqr.riccati,
                sparse.kron(sparse.eye(n), self.r),
                SLACK_QUADRATIC * sparse.eye(2 * n),
            ],
            format="csc",
        )
        linear_cost = np.zeros(cost.shape[0])
        linear_cost[-2 * n :] = SLACK_LINEAR
        self.tilt_normals = tilt_rows[:, 3:5]
        self.tilt_bound_rad = _TILT_INSCRIBED * tilt_max_rad
        self.first_input = slice(self._nxv, self._nxv + nu)
        self.cost_matrix, self.constraint_matrix = cost, constraints
        self._lower = np.zeros(constraints.shape[0])
        self._upper = np.zeros(constraints.shape[0])
        start = self._nxv
        self.rotor_rows = slice(start, start + n * nu)
        start += n * nu
        self.tilt_upper_rows = slice(start, start + n * sides)
        self.tilt_lower_rows = slice(start + n * sides, start + 2 * n * sides)
        start += 2 * n * sides
        self.floor_rows = slice(start, start + n)
        self._lower[self.tilt_upper_rows] = -np.inf
        self._upper[self.tilt_lower_rows] = np.inf
        self._lower[self.floor_rows] = -np.inf
        self._upper[start + n :] = np.inf  # slacks ≥ 0
        self._solver = osqp.OSQP()
        self._solver.setup(
            cost,
            linear_cost,
            constraints,
            self._lower,
            self._upper,
            verbose=False,
            warm_starting=True,
            polishing=False,
            eps_abs=eps,
            eps_rel=eps,
            max_iter=max_iter,
            check_termination=CHECK_TERMINATION_EVERY,
        )
        self._solved = osqp.SolverStatus.OSQP_SOLVED

    def bounds(self, x, x_ref, u_ref) -> tuple[np.ndarray, np.ndarray]:
        """The QP's constraint bounds (l, u) for this tick: all that changes between ticks."""
        n, nx = self.horizon, self.model.nx
        lower, upper = self._lower, self._upper
        lower[:nx] = upper[:nx] = -state_error(x, x_ref[0])
        rotor_ref = (u_ref[:n] @ self.mixer.inverse.T).ravel()
        lower[self.rotor_rows] = self.mixer.thrust_min_n - rotor_ref
        upper[self.rotor_rows] = self.mixer.thrust_max_n - rotor_ref
        tilt_ref = (x_ref[1:, 3:5] @ self.tilt_normals.T).ravel()
        upper[self.tilt_upper_rows] = self.tilt_bound_rad - tilt_ref
        lower[self.tilt_lower_rows] = -self.tilt_bound_rad - tilt_ref
        upper[self.floor_rows] = max(self._floor_z_ned, x[2]) - x_ref[1:, 2]
        return lower, upper

    def command(self, x, ref_state, ref_wrench, ref_wrench_rate) -> ControlOutput:
        """Solve for this tick; the ref arrays hold horizon + 1 samples from now."""
        started = time.perf_counter()
        nx = self.model.nx
        x_ref, u_ref = model_reference(
            self.model, self.tau_m_s, ref_state, ref_wrench, ref_wrench_rate
        )
        lower, upper = self.bounds(x, x_ref, u_ref)
        self._solver.update(l=lower, u=upper)
        result = self._solver.solve(raise_error=False)
        if result.info.status_val == self._solved:
            u = u_ref[0] + result.x[self.first_input]
            predicted = x_ref[1, :NX] + result.x[nx : nx + NX]
            fallback = False
        else:
            u = self.lqr.law(x, x_ref[0], u_ref[0])
            predicted = self.lqr.predict(x, x_ref, u_ref, u)
            fallback = True
            self.fallback_count += 1
        solve_ms = (time.perf_counter() - started) * 1e3
        return saturated_output(
            self.mixer,
            u,
            fallback=fallback,
            solve_ms=solve_ms,
            predicted_state=predicted,
            # planned_wrench: before the mixer clipped it (what the QP or the fallback asked)
            info={
                "iterations": result.info.iter,
                "status": result.info.status,
                "planned_wrench": u,
            },
        )
