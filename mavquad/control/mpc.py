"""Linear MPC over a horizon that can span the move, on a sparse or a dense QP solver.

Decision variables are errors from the flat reference over the horizon
(`mavquad.control.common`), so the cost is fixed and the reference preview enters the bounds:

    min  Σ_k e_kᵀ Q_k e_k + δu_kᵀ R_k δu_k + e_Nᵀ P e_N          P: the LQR's Riccati solution
    s.t. e_0 = x̂ - x_ref,0,   e_{k+1} = A_k e_k + B_k δu_k        A_k, B_k: step k's model
         f_min ≤ M⁻¹ (u_ref,k + δu_k) ≤ f_max                    every rotor within its limits
         x_ref,k + e_k inside the tilt polygon and above the floor   for k = 1 … N (soft)

The grid (`mavquad.control.horizon`) is N stages of whole control periods: a uniform grid of
single periods, or a few single periods then coarse steps, so that the plan sees the whole
move (1.8 s in 20 stages).  Each coarse stage's weights keep the LQR's cost-to-go, so on
every grid the MPC equals the LQR wherever no constraint is active.  Backends
(`ControllerConfig.solver`): "daqp", the QP condensed and dense on DAQP's dual active set,
hot-started (`qp_dense`); "osqp", the sparse QP on OSQP's ADMM, warm-started (`qp_sparse`);
"piqp", the condensed QP on PIQP's interior point.

A solve that fails, hits its iteration or time limit, or plans a first command outside the rotor
limits by more than ROTOR_TOLERANCE_N falls back for that tick: to the last solved plan,
shifted to this tick, with the LQR's feedback on the departure from it; to the saturated LQR
alone once no stage of the plan is left. The shifted plan keeps to the tilt limit where the LQR
would not: on PX4's step at the tilt limit, timed-out solves under load handed over to the LQR,
which tilted to 53° and lost the track.
"""

from __future__ import annotations

import math
import time

import numpy as np

from mavquad.control.common import (
    ControlOutput,
    Weights,
    model_reference,
    saturated_output,
    state_error,
)
from mavquad.control.horizon import HorizonGrid, lqr_consistent_costs
from mavquad.control.lqr import LQRController
from mavquad.control.qp import (
    ROTOR_TOLERANCE_N,
    SOLVED,
    TILT_INSCRIBED,
    TILT_NORMALS,
    TILT_SLACK_LINEAR,
    TILT_SLACK_LINEAR_OSQP,
    TIMED_OUT,
    Problem,
    TickData,
)
from mavquad.control.qp_dense import DenseDAQP, DensePIQP
from mavquad.control.qp_sparse import SparseOSQP
from mavquad.core.dynamics import NX
from mavquad.core.linear import DiscreteModel
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import Vehicle

BACKENDS = {"daqp": DenseDAQP, "osqp": SparseOSQP, "piqp": DensePIQP}
# Each backend's stopping tolerance and iteration limit by default: OSQP's ADMM stops at a
# relative residual (see qp_sparse), DAQP's active set at a primal feasibility, PIQP's interior
# point at a residual; iteration limits are deterministic, so in process (no time limit) a run's
# fallbacks depend only on its configuration
DEFAULT_TOLERANCE = {"daqp": 1e-6, "osqp": 1e-4, "piqp": 1e-7}
DEFAULT_MAX_ITER = {"daqp": 1000, "osqp": 4000, "piqp": 100}
ROTOR_LIMITS_MISSED = "solved outside rotor limits"
# The solve's share of the control period by default: the tick also runs the estimator, the
# reference window, this controller's Python around the solver, the LQR if it falls back, and
# the output; and in real time the MAVLink I/O and the scheduler's jitter.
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
        horizon: int | HorizonGrid = 20,
        tilt_max_rad: float = math.radians(45.0),
        floor_altitude_m: float = 0.0,
        eps: float | None = None,
        max_iter: int | None = None,
        solve_time_limit_s: float | None = None,
        solver: str = "osqp",
    ):
        """`horizon`: stages of one control period each, or a grid; `eps`, `max_iter`: the
        backend's tolerance and iteration limit (None: DEFAULT_TOLERANCE, DEFAULT_MAX_ITER);
        `solve_time_limit_s`: the solver's time limit per tick, None: SOLVE_SHARE_OF_PERIOD of
        dt, inf: none (in process, lockstep)."""
        grid = horizon if isinstance(horizon, HorizonGrid) else HorizonGrid.graded(horizon)
        if grid.steps_ticks[0] != 1:
            raise ValueError(f"the MPC horizon's first step must be one period, got {grid}")
        if solver not in BACKENDS:
            raise ValueError(f"MPC solver must be one of {tuple(BACKENDS)}, got {solver!r}")
        if solve_time_limit_s is None:
            solve_time_limit_s = SOLVE_SHARE_OF_PERIOD * model.dt_s
        if not solve_time_limit_s > 0:
            raise ValueError(f"MPC solve time limit must be > 0 s, got {solve_time_limit_s}")
        self.lqr = LQRController(vehicle, model, weights)
        q, r, riccati = weights.q_matrix(model.nx), weights.r_matrix(), self.lqr.riccati
        grid, models, stage_q, stage_r = lqr_consistent_costs(vehicle, model, grid, q, r, riccati)
        self.vehicle, self.model, self.grid = vehicle, model, grid
        self.stages = grid.stages
        self.horizon = grid.span_ticks  # reference samples a tick needs, less one
        self.preview_ticks = grid.node_ticks  # the ticks ahead the reference is sampled at
        self.tau_m_s = vehicle.motor_time_constant_s
        self.mixer = Mixer.for_vehicle(vehicle)
        penalty = TILT_SLACK_LINEAR_OSQP if solver == "osqp" else TILT_SLACK_LINEAR
        self.problem = Problem(grid, models, stage_q, stage_r, riccati, self.mixer, penalty)
        # each node's command is held over its step: it leads the reference by half of it
        self._hold_s = model.dt_s * np.append(grid.steps_ticks, grid.steps_ticks[-1])
        self.fallback_count = self.timeout_count = 0
        self._plan: tuple[np.ndarray, np.ndarray] | None = None  # the last solved (e, δu)
        self._plan_age = 0  # commands since it was solved
        self._last_solved = None  # (TickData, corrections, errors) of the last solved tick
        self.solver = solver
        self.eps = DEFAULT_TOLERANCE[solver] if eps is None else eps
        self.max_iter = DEFAULT_MAX_ITER[solver] if max_iter is None else max_iter
        self.solve_time_limit_s = solve_time_limit_s
        self.tilt_bound_rad = TILT_INSCRIBED * tilt_max_rad
        self._floor_z_ned = -floor_altitude_m
        self.backend = BACKENDS[solver](self.problem, self.eps, self.max_iter, solve_time_limit_s)

    def tick_data(self, x, ref_state, ref_wrench, ref_wrench_rate):
        """(the QP's data for this tick, x_ref, u_ref): the ref arrays hold one sample per node."""
        x_ref, u_ref = model_reference(
            self.model, self.tau_m_s, ref_state, ref_wrench, ref_wrench_rate, self._hold_s
        )
        n, mixer = self.stages, self.mixer
        rotor_ref = u_ref[:n] @ mixer.inverse.T
        tilt_ref = x_ref[1:, 3:5] @ TILT_NORMALS.T
        data = TickData(
            state_error(x, x_ref[0]),
            mixer.thrust_min_n - rotor_ref,
            mixer.thrust_max_n - rotor_ref,
            self.tilt_bound_rad - tilt_ref,
            -self.tilt_bound_rad - tilt_ref,
            max(self._floor_z_ned, x[2]) - x_ref[1:, 2],
        )
        return data, x_ref, u_ref

    def active_constraints(self, data: TickData, corrections, errors) -> tuple[str, ...]:
        """The constraint groups ("rotors", "tilt", "floor") a plan touches (ACTIVE_MARGIN)."""
        thrusts = corrections @ self.mixer.inverse.T
        tilt = errors[:, 3:5] @ TILT_NORMALS.T
        touching = {
            "rotors": np.any(thrusts >= data.rotor_upper_n - ACTIVE_MARGIN)
            or np.any(thrusts <= data.rotor_lower_n + ACTIVE_MARGIN),
            "tilt": np.any(tilt >= data.tilt_upper_rad - ACTIVE_MARGIN)
            or np.any(tilt <= data.tilt_lower_rad + ACTIVE_MARGIN),
            "floor": np.any(errors[:, 2] >= data.floor_upper_m - ACTIVE_MARGIN),
        }
        return tuple(name for name, active in touching.items() if active)

    def last_active_constraints(self) -> tuple[str, ...]:
        """The constraint groups the last solved plan touches (`active_constraints`)."""
        if self._last_solved is None:
            return ()
        return self.active_constraints(*self._last_solved)

    def rotor_excess_n(self, wrench: np.ndarray) -> float:
        """How far the rotor thrusts a wrench needs lie outside the limits (0 when inside)."""
        mixer = self.mixer
        thrusts = mixer.rotor_thrusts(wrench)
        above = float(thrusts.max()) - mixer.thrust_max_n
        return max(0.0, above, mixer.thrust_min_n - float(thrusts.min()))

    def _fallback(self, x, x_ref0, u_ref0) -> np.ndarray:
        """The last solved plan at this tick (errors from the reference, so it moves with it,
        interpolated between nodes) under the LQR's feedback on the departure from it; the LQR
        alone without one."""
        self._plan_age += 1
        age = self._plan_age
        if self._plan is None or age >= self.grid.span_ticks:
            return self.lqr.law(x, x_ref0, u_ref0)
        errors, corrections = self._plan  # errors at nodes 0..N, corrections per stage
        nodes = self.grid.node_ticks
        k = self.grid.stage_of_tick(age)
        share = (age - nodes[k]) / (nodes[k + 1] - nodes[k])
        error = (1 - share) * errors[k] + share * errors[k + 1]
        return self.lqr.law(x, x_ref0 + error, u_ref0 + corrections[k])

    def command(self, x, ref_state, ref_wrench, ref_wrench_rate) -> ControlOutput:
        """Solve for this tick; the ref arrays hold a sample per node (`preview_ticks`).

        info: "status" (SOLVED, the backend's, TIMED_OUT or ROTOR_LIMITS_MISSED),
        "iterations", "planned_wrench" (before the mixer clips it); on a solved tick also
        "planned_states" (the plan's 12-states at nodes 1..N).  Which constraints the plan
        touches is asked after (`last_active_constraints`): no tick needs it to fly.
        """
        started = time.perf_counter()
        data, x_ref, u_ref = self.tick_data(x, ref_state, ref_wrench, ref_wrench_rate)
        answer = self.backend.solve(data, started)
        status = answer.status
        if status == SOLVED:
            u = u_ref[0] + answer.corrections[0]
            if self.rotor_excess_n(u) > ROTOR_TOLERANCE_N:
                status = ROTOR_LIMITS_MISSED
        info = {"status": status, "iterations": answer.iterations}
        solved = status == SOLVED
        if solved:
            plan = x_ref[1:, :NX] + answer.errors[:, :NX]
            predicted = plan[0]
            info["planned_states"] = plan
            self._last_solved = (data, answer.corrections, answer.errors)
            errors = np.vstack([data.error0, answer.errors])
            self._plan, self._plan_age = (errors, answer.corrections.copy()), 0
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
