"""The MPC's QP condensed (states eliminated) and dense, on DAQP (dual active set) or PIQP
(proximal interior point).

With e_k = Φ_k e_0 + Γ_k δU (`horizon.condensed_prediction`) and the inputs written as rotor
thrust corrections v_k = M⁻¹ δu_k, the variables are y = (v_0 … v_{N-1}, tilt slacks s_1 … s_N,
floor slacks): 6N numbers. The rotor limits become simple bounds on v; the cost Hessian is
fixed and only the linear cost (through e_0) and the bounds change per tick:

    min ½ yᵀ H y + (F e_0 + c)ᵀ y
    s.t. f_min - f_ref ≤ v ≤ f_max - f_ref,   s ≥ 0
         T Γ M v - s ≤ tilt_up - T Φ e_0,   T Γ M v + s ≥ tilt_lo - T Φ e_0   (per stage)
         Z Γ M v - s_f ≤ floor - Z Φ e_0

Most ticks touch no constraint, and there the answer is known in closed form: the slacks at 0
and v minimizing the rest, linear in e_0. Both backends check that plan first
(`CondensedQP.free_answer`, a few matrix-vector products) and call their solver only when it
breaks a limit: DAQP's update alone (its LDP transform of the new cost and bounds) costs more
than the check. DAQP keeps its workspace (`daqp.Model`, the Cholesky factor of H computed
once) and its working set from the last solve, so a tick whose active constraints did not
change takes one iteration or none.
"""

from __future__ import annotations

import daqp
import numpy as np
from scipy.linalg import block_diag

from mavquad.control.horizon import condensed_prediction
from mavquad.control.qp import (
    FLOOR_SLACK_LINEAR,
    ITERATION_LIMIT,
    SLACK_QUADRATIC,
    SOLVED,
    TILT_NORMALS,
    TIMED_OUT,
    Answer,
    Problem,
    TickData,
)
from mavquad.core.dynamics import NU

# DAQP's exit flags (https://darnstrom.github.io/daqp/parameters): > 0 solved (2: with a soft
# constraint relaxed, not used here); these are the ones with a name of our own
DAQP_ITERATION_LIMIT = -4
DAQP_TIME_LIMIT = -7
# DAQP's bound for "no bound" (DAQP_INF)
DAQP_INF = 1e30


class CondensedQP:
    """The condensed QP's matrices, and the per-tick vectors from a tick's data."""

    def __init__(self, problem: Problem):
        self.problem = problem
        n, nx = problem.grid.stages, problem.nx
        phi, gamma = condensed_prediction(problem.models)
        mixer = block_diag(*[problem.mixer.matrix] * n)  # δU = M̄ v
        # node k + 1's error is stage k + 1's cost (node N's: the terminal one); node 0's is a
        # constant
        q_bar = block_diag(*problem.stage_q[1:], problem.terminal)
        r_bar = block_diag(*problem.stage_r)
        g_all = gamma.reshape(n * nx, n * NU) @ mixer  # errors (nodes 1..N) per v
        phi_all = phi.reshape(n * nx, nx)
        self._corrections_of_v, self._errors_of_v = mixer, g_all
        self._errors_of_error0 = phi_all
        h_v = g_all.T @ q_bar @ g_all + mixer.T @ r_bar @ mixer
        self.nv = n * NU
        self.variables = self.nv + 2 * n
        hessian = np.zeros((self.variables, self.variables))
        hessian[: self.nv, : self.nv] = 0.5 * (h_v + h_v.T)
        hessian[self.nv :, self.nv :] = SLACK_QUADRATIC * np.eye(2 * n)
        self.hessian = hessian
        self.linear_of_error0 = np.zeros((self.variables, nx))
        self.linear_of_error0[: self.nv] = g_all.T @ q_bar @ phi_all
        self.linear_constant = np.zeros(self.variables)
        self.linear_constant[self.nv : self.nv + n] = problem.tilt_slack_linear
        self.linear_constant[self.nv + n :] = FLOOR_SLACK_LINEAR
        sides = len(TILT_NORMALS)
        tilt_of_error = np.zeros((sides, nx))
        tilt_of_error[:, 3:5] = TILT_NORMALS
        tilt_v = np.einsum("sx,kxv->ksv", tilt_of_error, g_all.reshape(n, nx, -1)).reshape(
            n * sides, -1
        )
        self.tilt_of_error0 = np.einsum("sx,kxy->ksy", tilt_of_error, phi).reshape(n * sides, nx)
        self.floor_of_error0 = phi[:, 2, :]
        per_stage = np.kron(np.eye(n), np.ones((sides, 1)))
        zeros_n = np.zeros((n * sides, n))
        floor_v = g_all.reshape(n, nx, -1)[:, 2, :]
        self.rows = np.block(
            [
                [tilt_v, -per_stage, zeros_n],
                [tilt_v, per_stage, zeros_n],
                [floor_v, np.zeros((n, n)), -np.eye(n)],
            ]
        )
        self.tilt_rows = n * sides
        # the plan with no constraint active: the slacks at 0, v = -H_vv⁻¹ F_v e_0 (no constant
        # term: the linear constant is the slacks' alone)
        free_v = -np.linalg.solve(hessian[: self.nv, : self.nv], self.linear_of_error0[: self.nv])
        self._free_limits = np.vstack(  # per e_0: v, then the tilt rows, then the floor rows
            [free_v, tilt_v @ free_v + self.tilt_of_error0, floor_v @ free_v + self.floor_of_error0]
        )
        self._free_corrections = mixer @ free_v  # δU per e_0
        self._free_errors = phi_all + g_all @ free_v  # errors at nodes 1..N per e_0
        self._no_floor_lower = np.full(n, -np.inf)
        # the bounds that no tick changes (slacks ≥ 0, the open side of each row), filled once
        t = self.tilt_rows
        self._open_lower = np.concatenate(
            [np.zeros(self.nv + 2 * n), np.full(t, -DAQP_INF), np.zeros(t), np.full(n, -DAQP_INF)]
        )
        self._open_upper = np.concatenate(
            [
                np.zeros(self.nv),
                np.full(2 * n, DAQP_INF),
                np.zeros(t),
                np.full(t, DAQP_INF),
                np.zeros(n),
            ]
        )

    def linear_cost(self, error0: np.ndarray) -> np.ndarray:
        return self.linear_of_error0 @ error0 + self.linear_constant

    def bounds(self, data: TickData) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of the simple bounds (v, s) then the rows, ±DAQP_INF where open."""
        nv, t = self.nv, self.tilt_rows
        rows = self.variables  # where the rows' bounds begin
        tilt0 = self.tilt_of_error0 @ data.error0
        lower, upper = self._open_lower.copy(), self._open_upper.copy()
        lower[:nv] = data.rotor_lower_n.ravel()
        upper[:nv] = data.rotor_upper_n.ravel()
        upper[rows : rows + t] = data.tilt_upper_rad.ravel() - tilt0
        lower[rows + t : rows + 2 * t] = data.tilt_lower_rad.ravel() - tilt0
        upper[rows + 2 * t :] = data.floor_upper_m - self.floor_of_error0 @ data.error0
        return lower, upper

    def answer(self, status: str, iterations: int, y: np.ndarray, error0: np.ndarray) -> Answer:
        """The plan (δu, errors at nodes 1..N) of a solution y."""
        n, nx = self.problem.grid.stages, self.problem.nx
        v = y[: self.nv]
        corrections = (self._corrections_of_v @ v).reshape(n, NU)
        errors = self._errors_of_error0 @ error0 + self._errors_of_v @ v
        return Answer(status, iterations, corrections, errors.reshape(n, nx))

    def free_answer(self, data: TickData) -> Answer | None:
        """The plan with no constraint active, when it keeps every limit of this tick (then it
        is the QP's solution: no multiplier is needed); None when it breaks one."""
        error0 = data.error0
        limited = self._free_limits @ error0
        lower = np.concatenate(
            (data.rotor_lower_n.ravel(), data.tilt_lower_rad.ravel(), self._no_floor_lower)
        )
        upper = np.concatenate(
            (data.rotor_upper_n.ravel(), data.tilt_upper_rad.ravel(), data.floor_upper_m)
        )
        if not ((limited >= lower) & (limited <= upper)).all():
            return None
        n, nx = self.problem.grid.stages, self.problem.nx
        corrections = (self._free_corrections @ error0).reshape(n, NU)
        return Answer(SOLVED, 0, corrections, (self._free_errors @ error0).reshape(n, nx))


class DenseDAQP:
    """The condensed QP on one DAQP workspace, hot-started from the last solve's working set."""

    name = "daqp"

    def __init__(self, problem: Problem, tolerance: float, max_iter: int, time_limit_s: float):
        self.qp = CondensedQP(problem)
        self.variables, self.constraints = self.qp.variables, self.qp.variables + len(self.qp.rows)
        lower, upper = self.qp.bounds(_neutral(problem))
        self._model = daqp.Model()
        exitflag, _ = self._model.setup(
            self.qp.hessian,
            self.qp.linear_constant,
            self.qp.rows,
            upper,
            lower,
            np.zeros(len(upper), dtype=np.int32),
        )
        if exitflag < 0:
            raise RuntimeError(f"DAQP setup failed with exit flag {exitflag}")
        # time_limit 0 is none in DAQP: an infinite limit (in process, lockstep) is no limit
        self._model.settings = {
            "primal_tol": tolerance,
            "iter_limit": max_iter,
            "time_limit": time_limit_s if np.isfinite(time_limit_s) else 0.0,
        }

    def set_iteration_limit(self, max_iter: int) -> None:
        self._model.settings = {"iter_limit": max_iter}

    def solve(self, data: TickData, started_s: float) -> Answer:
        if (free := self.qp.free_answer(data)) is not None:
            return free
        lower, upper = self.qp.bounds(data)
        self._model.update(f=self.qp.linear_cost(data.error0), bupper=upper, blower=lower)
        y, _, exitflag, info = self._model.solve()
        iterations = int(info["iterations"])
        if exitflag > 0:
            return self.qp.answer(SOLVED, iterations, np.asarray(y), data.error0)
        if exitflag == DAQP_ITERATION_LIMIT:
            return Answer(ITERATION_LIMIT, iterations)
        if exitflag == DAQP_TIME_LIMIT:
            return Answer(TIMED_OUT, iterations)
        return Answer(f"DAQP exit flag {exitflag}", iterations)


class DensePIQP:
    """The condensed QP on PIQP's dense interior-point solver (no time limit of its own: its
    iteration count is small and fixed by the tolerance, 10-20 per tick).  PIQP is a test
    extra (pyproject.toml), imported only when chosen."""

    name = "piqp"

    def __init__(self, problem: Problem, tolerance: float, max_iter: int, time_limit_s: float):
        import piqp

        self._piqp = piqp
        self.qp = CondensedQP(problem)
        self.variables, self.constraints = self.qp.variables, self.qp.variables + len(self.qp.rows)
        nb = self.qp.variables
        lower, upper = self.qp.bounds(_neutral(problem))
        self._nb = nb
        self._solver = piqp.DenseSolver()
        self._solver.settings.verbose = False
        self._solver.settings.eps_abs = tolerance
        self._solver.settings.eps_rel = tolerance
        self._solver.settings.max_iter = max_iter
        self._solver.setup(
            np.asfortranarray(self.qp.hessian),
            self.qp.linear_constant,
            None,
            None,
            np.asfortranarray(self.qp.rows),
            _open(lower[nb:]),
            _open(upper[nb:]),
            _open(lower[:nb]),
            _open(upper[:nb]),
        )

    def set_iteration_limit(self, max_iter: int) -> None:
        self._solver.settings.max_iter = max_iter

    def solve(self, data: TickData, started_s: float) -> Answer:
        if (free := self.qp.free_answer(data)) is not None:
            return free
        lower, upper = self.qp.bounds(data)
        nb = self._nb
        self._solver.update(
            c=self.qp.linear_cost(data.error0),
            h_l=_open(lower[nb:]),
            h_u=_open(upper[nb:]),
            x_l=_open(lower[:nb]),
            x_u=_open(upper[:nb]),
        )
        status = self._solver.solve()
        iterations = int(self._solver.result.info.iter)
        if status == self._piqp.PIQP_SOLVED:
            return self.qp.answer(SOLVED, iterations, self._solver.result.x.copy(), data.error0)
        if status == self._piqp.PIQP_MAX_ITER_REACHED:
            return Answer(ITERATION_LIMIT, iterations)
        return Answer(f"PIQP {status.name}", iterations)


def _open(bound: np.ndarray) -> np.ndarray:
    """DAQP's ±1e30 as ±inf, PIQP's word for no bound."""
    return np.where(np.abs(bound) >= DAQP_INF, np.copysign(np.inf, bound), bound)


def _neutral(problem: Problem) -> TickData:
    """A tick at the reference, every constraint slack: the data a backend is set up with."""
    n, sides = problem.grid.stages, len(TILT_NORMALS)
    return TickData(
        np.zeros(problem.nx),
        -np.ones((n, NU)),
        np.ones((n, NU)),
        np.ones((n, sides)),
        -np.ones((n, sides)),
        np.ones(n),
    )
