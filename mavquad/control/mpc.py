"""Linear MPC on OSQP: the QP is built once; each tick only updates vectors and warm-starts.

Decision variables z = (e_0 … e_N, δu_0 … δu_{N-1}): errors from the flat reference over the
horizon (`mavquad.control.common`), so the cost is fixed and the reference preview enters the
bounds:

    min  Σ_k e_kᵀ Q e_k + δu_kᵀ R δu_k + e_Nᵀ P e_N               P: discrete Riccati solution
    s.t. e_0 = x̂ - x_ref,0,   e_{k+1} = A e_k + B δu_k
         f_min ≤ M⁻¹ (u_ref,k + δu_k) ≤ f_max                    every rotor within its limits
         x_ref,k + e_k inside the tilt polygon and above the floor   for k = 1 … N (soft)

With P from the Riccati equation the MPC equals the LQR wherever no constraint is active.
A solve that fails, hits its iteration or time limit, or plans a first command outside the rotor
limits by more than ROTOR_TOLERANCE_N (after one refinement: a tighter tolerance and a polish, in
the time left) falls back for that tick: to the last solved plan, shifted to this tick, with the
LQR's feedback on the departure from it; to the saturated LQR alone once no stage of the plan is
left. The shifted plan keeps to the tilt limit where the LQR would not: on PX4's step at the tilt
limit, timed-out solves under load handed over to the LQR, which tilted to 53° and lost the track.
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
from mavquad.core.dynamics import NU, NX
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
# the QP stays feasible when the state starts outside them (a gust) and returns inside. The
# penalty is exact only while it exceeds the constraint's multiplier, which grows with the error
# through the terminal cost: at 1e3 a 2 m offset planned its last stages past 45°; 1e4 holds the
# plan from 2 m and 1 m/s off per axis (both checked in tests/test_controllers.py), not from 2 m
# off moving away at 2.8 m/s. A larger penalty loosens OSQP's relative dual tolerance instead.
# The floor keeps 1e3: at 1e4 a take-off from the floor needed 800-1500 iterations on its first
# ticks instead of 25-210.
TILT_SLACK_LINEAR = 1e4
FLOOR_SLACK_LINEAR = 1e3
SLACK_QUADRATIC = 1e4
# Warm-started ticks converge in a few iterations; OSQP's default test every 25 wastes ~20
CHECK_TERMINATION_EVERY = 5
# OSQP stops when ‖Ax - z‖∞ ≤ eps_abs + eps_rel·max(‖Ax‖∞, ‖z‖∞): one large row (a reference
# wrench of 10³ N·m on an infeasible move) loosens every row, rotor rows included, to 0.1 N.
# A plan whose first command is further out than ROTOR_TOLERANCE_N is refined in the time left:
# ADMM goes on at a REFINE_FACTOR tighter tolerance, then polishes (an active-set solve that puts
# the plan on its limits; OSQP's clock does not see it, and it doubles a median tick, so only
# then). Still out, the plan is not trusted and the tick falls back.
ROTOR_TOLERANCE_N = 1e-3
REFINE_FACTOR = 1e-2
ROTOR_LIMITS_MISSED = "solved outside rotor limits"
# OSQP's own word for it; it says "solved inaccurate" instead when time runs out near the answer
TIMED_OUT = "run time limit reached"
# The solve's share of the control period by default: the tick also runs the estimator, the
# reference window, this controller's Python around OSQP (which OSQP's clock does not see), the
# LQR if it falls back, and the output; and in real time the MAVLink I/O and the scheduler's jitter.
SOLVE_SHARE_OF_PERIOD = 0.4
# A planned row this close to its bound (N, rad or m) counts as an active constraint.
ACTIVE_MARGIN = 1e-3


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
        solve_time_limit_s: float | None = None,
    ):
        """`solve_time_limit_s`: OSQP's time limit per tick; None: SOLVE_SHARE_OF_PERIOD of dt."""
        if horizon < 1:
            raise ValueError(f"MPC horizon must be >= 1, got {horizon}")
        if solve_time_limit_s is None:
            solve_time_limit_s = SOLVE_SHARE_OF_PERIOD * model.dt_s
        if not solve_time_limit_s > 0:
            raise ValueError(f"MPC solve time limit must be > 0 s, got {solve_time_limit_s}")
        self.vehicle = vehicle
        self.model = model
        self.horizon = horizon
        self.tau_m_s = vehicle.motor_time_constant_s
        self.mixer = Mixer.for_vehicle(vehicle)
        self.lqr = LQRController(vehicle, model, weights)
        self.q = weights.q_matrix(model.nx)
        self.r = weights.r_matrix()
        self.fallback_count = self.timeout_count = 0
        self._plan: tuple[np.ndarray, np.ndarray] | None = None  # the last solved (e, δu)
        self._plan_age = 0  # commands since it was solved
        self.eps, self.max_iter = eps, max_iter
        self.solve_time_limit_s = solve_time_limit_s
        self._floor_z_ned = -floor_altitude_m
        self._build(tilt_max_rad, eps, max_iter, solve_time_limit_s)

    def _build(self, tilt_max_rad: float, eps: float, max_iter: int, time_limit_s: float) -> None:
        n, nx, nu = self.horizon, self.model.nx, NU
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
        linear_cost[-2 * n : -n] = TILT_SLACK_LINEAR
        linear_cost[-n:] = FLOOR_SLACK_LINEAR
        self.tilt_normals = tilt_rows[:, 3:5]
        self.tilt_bound_rad = _TILT_INSCRIBED * tilt_max_rad
        self.inputs = slice(self._nxv, self._nxv + n * nu)  # δu_0 … δu_{N-1}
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
        # OSQP counts the setup into the first solve's time: spend it here, on the trivial
        # problem the zero bounds pose, before the limit applies
        self._solver.solve(raise_error=False)
        self._solver.update_settings(time_limit=time_limit_s)
        self._solved = osqp.SolverStatus.OSQP_SOLVED
        self._out_of_time = (
            osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED,
            osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
        )
        self._inequality_rows = slice(self.rotor_rows.start, self.floor_rows.stop)
        self._inequalities = constraints[self._inequality_rows]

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

    def active_constraints(self, solution: np.ndarray) -> tuple[str, ...]:
        """The constraint groups ("rotors", "tilt", "floor") the plan touches (ACTIVE_MARGIN)."""
        rows = self._inequalities @ solution
        lower = self._lower[self._inequality_rows]
        upper = self._upper[self._inequality_rows]
        touching = (rows >= upper - ACTIVE_MARGIN) | (rows <= lower + ACTIVE_MARGIN)
        start = self._inequality_rows.start
        groups = {
            "rotors": self.rotor_rows,
            "tilt": slice(self.tilt_upper_rows.start, self.tilt_lower_rows.stop),
            "floor": self.floor_rows,
        }
        return tuple(
            name
            for name, rows_of in groups.items()
            if touching[rows_of.start - start : rows_of.stop - start].any()
        )

    def rotor_excess_n(self, wrench: np.ndarray) -> float:
        """How far the rotor thrusts a wrench needs lie outside the limits (0 when inside)."""
        mixer = self.mixer
        thrusts = mixer.rotor_thrusts(wrench)
        return float(
            max(0.0, np.max(thrusts - mixer.thrust_max_n), np.max(mixer.thrust_min_n - thrusts))
        )

    def _solve(self, u_ref0: np.ndarray, started_s: float):
        """(OSQP's result, status: OSQP's or TIMED_OUT or ROTOR_LIMITS_MISSED, iterations)."""
        result = self._solver.solve(raise_error=False)
        iterations = result.info.iter
        if result.info.status_val == self._solved and self._misses_rotor_limits(u_ref0, result):
            left_s = self.solve_time_limit_s - (time.perf_counter() - started_s)
            if left_s > 0:
                tight = self.eps * REFINE_FACTOR
                self._solver.update_settings(
                    eps_abs=tight, eps_rel=tight, time_limit=left_s, polishing=True
                )
                result = self._solver.solve(raise_error=False)
                iterations += result.info.iter
                self._solver.update_settings(
                    eps_abs=self.eps,
                    eps_rel=self.eps,
                    time_limit=self.solve_time_limit_s,
                    polishing=False,
                )
        status = result.info.status
        if result.info.status_val == self._solved and self._misses_rotor_limits(u_ref0, result):
            status = ROTOR_LIMITS_MISSED
        elif result.info.status_val in self._out_of_time and result.info.iter < self.max_iter:
            status = TIMED_OUT
        return result, status, iterations

    def _misses_rotor_limits(self, u_ref0: np.ndarray, result) -> bool:
        return self.rotor_excess_n(u_ref0 + result.x[self.first_input]) > ROTOR_TOLERANCE_N

    def _fallback(self, x, x_ref0, u_ref0) -> np.ndarray:
        """The last solved plan's stage for this tick (errors from the reference, so it moves
        with it) under the LQR's feedback on the departure from it; the LQR alone without one."""
        self._plan_age += 1
        if self._plan is None or self._plan_age >= self.horizon:
            return self.lqr.law(x, x_ref0, u_ref0)
        errors, corrections = self._plan  # errors[k]: stage k + 1, corrections[k]: stage k
        age = self._plan_age
        return self.lqr.law(x, x_ref0 + errors[age - 1], u_ref0 + corrections[age])

    def command(self, x, ref_state, ref_wrench, ref_wrench_rate) -> ControlOutput:
        """Solve for this tick; the ref arrays hold horizon + 1 samples from now.

        info: "status" (OSQP's, TIMED_OUT or ROTOR_LIMITS_MISSED), "iterations",
        "planned_wrench" (before the mixer clips it); on a solved tick also "planned_states" (the
        plan's 12-states for stages 1..N) and "active_constraints".
        """
        started = time.perf_counter()
        n, nx = self.horizon, self.model.nx
        x_ref, u_ref = model_reference(
            self.model, self.tau_m_s, ref_state, ref_wrench, ref_wrench_rate
        )
        lower, upper = self.bounds(x, x_ref, u_ref)
        self._solver.update(l=lower, u=upper)
        result, status, iterations = self._solve(u_ref[0], started)
        info = {"status": status, "iterations": iterations}
        solved = status != ROTOR_LIMITS_MISSED and result.info.status_val == self._solved
        if solved:
            u = u_ref[0] + result.x[self.first_input]
            errors = result.x[nx : self._nxv].reshape(n, nx)
            plan = x_ref[1:, :NX] + errors[:, :NX]
            predicted = plan[0]
            info["planned_states"] = plan
            info["active_constraints"] = self.active_constraints(result.x)
            corrections = result.x[self.inputs].reshape(n, NU)
            self._plan, self._plan_age = (errors.copy(), corrections.copy()), 0
        else:
            u = self._fallback(x, x_ref[0], u_ref[0])
            predicted = self.lqr.predict(x, x_ref, u_ref, u)
            self.fallback_count += 1
            self.timeout_count += status == TIMED_OUT
        info["planned_wrench"] = u  # before the mixer clips it: what the QP or the fallback asked
        solve_ms = (time.perf_counter() - started) * 1e3
        return saturated_output(
            self.mixer,
            u,
            fallback=not solved,
            solve_ms=solve_ms,
            predicted_state=predicted,
            info=info,
        )
