"""Benchmark the MPC tick, the same QP written in cvxpy, and a closed-loop flight; prints JSON.

    python tools/bench_mpc.py --json            # full run (a few minutes)
    python tools/bench_mpc.py --json --quick    # a smaller sample

What is timed:
- mavquad: one MPC tick (`MPCController.command`: bounds update + OSQP solve + extraction) at
  N = 20 with every constraint (rotors, soft tilt, soft floor), with its default time limit,
  replayed over the ticks of recorded flights so that warm starts are as in flight. The ticks
  come in sets, reported apart: where no constraint binds (the shaped step, the helix) and where
  they do (the raw setpoint step, hover in 50 km/h wind with light turbulence, a 3 m offset);
  per set the share of solved ticks whose plan touches a constraint, tick p50/p99, fallbacks,
  timeouts, and the largest rotor-limit violation of a solved tick's first command (N);
- cvxpy: the same QP in cvxpy's DPP form (parameters for everything that changes per tick),
  solved with the same solver (OSQP) and the same settings; its first input is compared with
  mavquad's on every solved tick, as a share of each wrench axis's full scale (rotor thrust,
  torque); each runs its whole sequence on its own, so neither pays for the other's cache misses;
- a 20 s in-process flight (1 kHz physics, 100 Hz MPC): wall-clock time.
Each solver replays each set `--repeats` times and the replay with the lowest median is
reported (the one least disturbed by whatever else the machine runs).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mavquad.analysis.experiments import Run, experiment_runs, fly_run
from mavquad.control.common import model_reference
from mavquad.control.config import ControllerConfig
from mavquad.control.mpc import (
    CHECK_TERMINATION_EVERY,
    FLOOR_SLACK_LINEAR,
    ROTOR_LIMITS_MISSED,
    SLACK_QUADRATIC,
    TILT_SLACK_LINEAR,
    TIMED_OUT,
)
from mavquad.core.frames import paper_to_ned
from mavquad.core.vehicle import load_vehicle
from mavquad.planning.trajectories import Helix, Hover
from mavquad.sim.physics import Plant
from mavquad.sim.runner import fly


class Recorder:
    """Wraps a controller and keeps the (x̂, reference window) of every tick it is asked."""

    def __init__(self, controller):
        self.controller, self.ticks = controller, []
        self.horizon = controller.horizon

    def command(self, x, *window):
        self.ticks.append((x.copy(), *(w.copy() for w in window)))
        return self.controller.command(x, *window)


# (set name, experiment, run label): the flights whose ticks are replayed, set by set
TICK_SETS = (
    ("step", "step", "mpc"),  # shaped: no constraint binds
    ("helix", "helix", "mpc"),
    ("raw_step", "step", "mpc_raw"),  # the setpoint jumps: rotors and tilt bind
    ("wind", "wind", "mpc_dryden"),  # 50 km/h takes 41.5° of 45°: gusts push it to the limit
    ("large_offset", None, None),  # hover, released 3 m off to the side
)
LARGE_OFFSET_M = 3.0


def tick_set_run(vehicle, config, experiment, label) -> Run:
    """The flight one tick set replays."""
    if experiment is None:
        hover = Hover(paper_to_ned((0.0, 0.0, 2.0)))
        return Run("large_offset", config, hover, 5.0, initial_offset=((1, LARGE_OFFSET_M),))
    return next(r for r in experiment_runs(experiment, vehicle, 0, config) if r.label == label)


def record_ticks(vehicle, run, max_ticks=None):
    """The inputs of every MPC tick of a recorded flight."""
    recorder = Recorder(run.config.build_controller(vehicle))
    fly_run(vehicle, run, recorder)
    return recorder.ticks[:max_ticks]


class CvxpyMPC:
    """The MPC's QP in cvxpy, natural form, DPP-compliant: only parameters change per tick."""

    def __init__(self, mpc):
        import cvxpy as cp

        self.cp = cp
        self.mpc = mpc
        n, nx, nu = mpc.horizon, mpc.model.nx, 4
        a, b = mpc.model.a, mpc.model.b
        sides = len(mpc.tilt_normals)
        self.e = cp.Variable((n + 1, nx))
        self.du = cp.Variable((n, nu))
        tilt_slack = cp.Variable(n, nonneg=True)
        floor_slack = cp.Variable(n, nonneg=True)
        self.e0 = cp.Parameter(nx)
        self.rotor_lo, self.rotor_hi = cp.Parameter((n, nu)), cp.Parameter((n, nu))
        self.tilt_lo, self.tilt_hi = cp.Parameter((n, sides)), cp.Parameter((n, sides))
        self.floor_hi = cp.Parameter(n)
        q_half = np.sqrt(np.diag(mpc.q))
        r_half = np.sqrt(np.diag(mpc.r))
        riccati_half = np.linalg.cholesky(mpc.lqr.riccati + 1e-12 * np.eye(nx)).T
        cost = (
            0.5
            * (
                cp.sum_squares(self.e[:n] @ np.diag(q_half))
                + cp.sum_squares(riccati_half @ self.e[n])
                + cp.sum_squares(self.du @ np.diag(r_half))
                + SLACK_QUADRATIC * (cp.sum_squares(tilt_slack) + cp.sum_squares(floor_slack))
            )
            + TILT_SLACK_LINEAR * cp.sum(tilt_slack)
            + FLOOR_SLACK_LINEAR * cp.sum(floor_slack)
        )
        tilt = self.e[1:, 3:5] @ mpc.tilt_normals.T
        slack_columns = cp.reshape(tilt_slack, (n, 1), order="F") @ np.ones((1, sides))
        rotors = self.du @ mpc.mixer.inverse.T
        constraints = [
            self.e[0] == self.e0,
            self.e[1:] == self.e[:-1] @ a.T + self.du @ b.T,
            rotors >= self.rotor_lo,
            rotors <= self.rotor_hi,
            tilt - slack_columns <= self.tilt_hi,
            tilt + slack_columns >= self.tilt_lo,
            self.e[1:, 2] - floor_slack <= self.floor_hi,
        ]
        self.problem = cp.Problem(cp.Minimize(cost), constraints)
        assert self.problem.is_dpp()

    def command(self, x, ref_state, ref_wrench, ref_wrench_rate):
        """The commanded wrench (first input) of the cvxpy solution for this tick."""
        mpc, n, nu = self.mpc, self.mpc.horizon, 4
        x_ref, u_ref = model_reference(
            mpc.model, mpc.tau_m_s, ref_state, ref_wrench, ref_wrench_rate
        )
        lower, upper = (v.copy() for v in mpc.bounds(x, x_ref, u_ref))
        self.e0.value = -lower[: mpc.model.nx]
        self.rotor_lo.value = lower[mpc.rotor_rows].reshape(n, nu)
        self.rotor_hi.value = upper[mpc.rotor_rows].reshape(n, nu)
        self.tilt_hi.value = upper[mpc.tilt_upper_rows].reshape(n, -1)
        self.tilt_lo.value = lower[mpc.tilt_lower_rows].reshape(n, -1)
        self.floor_hi.value = upper[mpc.floor_rows]
        self.problem.solve(
            solver=self.cp.OSQP,
            warm_start=True,
            eps_abs=mpc.eps,
            eps_rel=mpc.eps,
            polishing=False,
            check_termination=CHECK_TERMINATION_EVERY,
            max_iter=mpc.max_iter,
        )
        return u_ref[0] + self.du.value[0]


def percentiles_ms(samples_s) -> dict:
    ms = np.asarray(samples_s) * 1e3
    return {
        "median": float(np.median(ms)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(ms.max()),
        "n": int(ms.size),
    }


def replay(make_controller, ticks):
    """Run a fresh controller over the recorded ticks; (seconds per tick, outputs)."""
    controller = make_controller()
    seconds, outputs = [], []
    for x, *window in ticks:
        started = time.perf_counter()
        outputs.append(controller.command(x, *window))
        seconds.append(time.perf_counter() - started)
    return seconds, outputs


def best_of(repeats, make_controller, ticks):
    """The replay with the lowest median of `repeats`: the run least disturbed by the machine."""
    return min(
        (replay(make_controller, ticks) for _ in range(repeats)), key=lambda run: np.median(run[0])
    )


def tick_set_summary(mpc, seconds, outputs) -> dict:
    """One set's replay: how often a constraint binds, tick time, fallbacks and their causes."""
    solved = [out for out in outputs if not out.fallback]
    statuses = [out.info["status"] for out in outputs]
    return {
        "ticks": len(outputs),
        # a fallback tick has no plan to look at: the share is of the solved ones
        "active_constraint_share_of_solved": float(
            np.mean([bool(out.info["active_constraints"]) for out in solved])
        )
        if solved
        else None,
        "tick_ms": percentiles_ms(seconds),
        "fallbacks": len(outputs) - len(solved),
        "timeouts": statuses.count(TIMED_OUT),
        "rotor_limits_missed": statuses.count(ROTOR_LIMITS_MISSED),
        "max_rotor_violation_solved_n": max(
            (mpc.rotor_excess_n(out.info["planned_wrench"]) for out in solved), default=None
        ),
    }


def bench(quick: bool, repeats: int) -> dict:
    vehicle = load_vehicle()
    config = ControllerConfig(controller="mpc", horizon=20)
    probe = config.build_controller(vehicle)
    mixer = probe.mixer
    scale = np.concatenate([[4 * mixer.thrust_max_n], mixer.torque_scale_nm])
    sets, ours_s, cvx_s, diffs = {}, [], [], []
    for name, experiment, label in TICK_SETS:
        run = tick_set_run(vehicle, config, experiment, label)
        ticks = record_ticks(vehicle, run, max_ticks=200 if quick else None)
        # each solver replays the whole sequence on its own, so neither pays for the other's
        # cache misses; the cvxpy twin takes its bounds from an MPC of its own
        seconds, outputs = best_of(repeats, lambda: config.build_controller(vehicle), ticks)
        cvx_seconds, cvx_wrenches = best_of(
            repeats, lambda: CvxpyMPC(config.build_controller(vehicle)), ticks
        )
        sets[name] = tick_set_summary(probe, seconds, outputs)
        ours_s += seconds
        cvx_s += cvx_seconds
        diffs += [
            np.max(np.abs(w - out.info["planned_wrench"]) / scale)
            for w, out in zip(cvx_wrenches, outputs, strict=True)
            if not out.fallback
        ]
    mpc, cvxpy = percentiles_ms(ours_s), percentiles_ms(cvx_s)
    violations = [v["max_rotor_violation_solved_n"] for v in sets.values()]
    return {
        "horizon": 20,
        "state_dim": probe.model.nx,
        "qp": {
            "variables": int(probe.cost_matrix.shape[0]),
            "constraints": int(probe.constraint_matrix.shape[0]),
        },
        "solve_time_limit_ms": probe.solve_time_limit_s * 1e3,
        "repeats": repeats,
        "tick_sets": sets,
        "mpc_tick_ms": mpc,
        "cvxpy_tick_ms": cvxpy,
        "speedup_median": cvxpy["median"] / mpc["median"],
        "solution_max_difference_of_full_scale": float(np.max(diffs)) if diffs else None,
        "solution_p99_difference_of_full_scale": float(np.percentile(diffs, 99)) if diffs else None,
        "fallback_ticks": sum(v["fallbacks"] for v in sets.values()),
        "max_rotor_violation_solved_n": max((v for v in violations if v is not None), default=None),
        "closed_loop_20s": closed_loop(vehicle, config),
    }


def closed_loop(vehicle, config) -> dict:
    """Wall time of a 20 s helix: 1 kHz physics, 100 Hz MPC, Kalman filter, in process."""
    helix = Helix([0.0, 0.0, -1.0])
    initial = np.zeros(12)
    initial[:3] = helix.start_ned
    result = fly(
        vehicle,
        Plant(vehicle, state=initial),
        config.build_controller(vehicle),
        config.build_estimator(vehicle, initial),
        helix,
        20.0,
        config.dt_s,
    )
    return {"simulated_s": 20.0, "wall_s": result.wall_s, "real_time_factor": 20.0 / result.wall_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON (the only output form)")
    parser.add_argument("--quick", action="store_true", help="fewer ticks, one repeat")
    parser.add_argument("--repeats", type=int, default=3, help="replays per solver, best kept")
    args = parser.parse_args()
    result = bench(args.quick, 1 if args.quick else args.repeats)
    print(json.dumps(result, indent=2 if args.json else None))


if __name__ == "__main__":
    main()
