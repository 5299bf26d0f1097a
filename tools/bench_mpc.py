"""Benchmark the MPC's QP backends and horizon grids on the same replayed ticks.

    python tools/bench_mpc.py --json          # JSON
    python tools/bench_mpc.py --markdown      # the README's tables
    python tools/bench_mpc.py --markdown --from-json FILE   # the tables of a saved JSON run
    python tools/bench_mpc.py --quick ...     # 150 ticks a set, one replay, no flight

Each set is the first TICKS_PER_SET ticks of its flight (5 s at 100 Hz), so that the exact
reference (Clarabel, ~10 ms a tick) stays a few minutes over the fifteen candidates.

Ticks: five recorded flights (the shaped step and the helix, where no constraint binds; the
paper's raw set-point step, hover in 50 km/h wind with light turbulence, a 3 m offset, where
they do), flown once by the MPC that plans the move (`PLANNED_MOVE`); each tick keeps its
estimate and a reference preview long enough for every grid, so each candidate sees the same
ticks, sampled at its own grid's nodes, in the flight's order (warm and hot starts as in
flight).

Per candidate (solver x grid) and tick set: tick time (`MPCController.command`: the QP's data,
the solve, the plan; best of `--repeats` replays, the one least disturbed by the machine),
fallbacks, the worst rotor-limit excess of a solved tick's first command, and the distance of
its first command from the exact solution of the same QP (cvxpy on Clarabel at 1e-10, the QP
written in its natural form with the states as variables, independent of both the sparse and
the condensed matrices), as a share of each wrench axis's full scale. Ticks where the exact
plan touches a constraint are reported apart from those where it does not. No time limit
(in process), so the figures depend on the ticks alone. Plus the wall time of a 20 s in-process
flight (1 kHz physics, Kalman filter) per grid.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mavquad.analysis.experiments import Run, experiment_runs, fly_run
from mavquad.control.config import PLANNED_MOVE, ControllerConfig
from mavquad.control.mpc import ROTOR_LIMITS_MISSED, MPCController
from mavquad.control.qp import TIMED_OUT
from mavquad.control.qp_exact import ExactQP
from mavquad.core.frames import paper_to_ned
from mavquad.core.vehicle import load_vehicle
from mavquad.planning.trajectories import Helix, Hover
from mavquad.sim.physics import Plant
from mavquad.sim.runner import fly

# (set name, experiment, run label): the flights whose ticks are replayed, set by set
TICK_SETS = (
    ("step", "step", "mpc"),  # shaped: no constraint binds
    ("helix", "helix", "mpc"),
    ("raw_step", "step", "mpc_raw"),  # the setpoint jumps: rotors and tilt bind
    ("wind", "wind", "mpc_dryden"),  # 50 km/h takes 41.5° of 45°: gusts push it to the limit
    ("large_offset", None, None),  # hover, released 3 m off to the side
)
LARGE_OFFSET_M = 3.0
TICKS_PER_SET = 500
SOLVERS = ("osqp", "daqp", "piqp")
# The grids compared: (name, horizon stages, fine stages, coarse step s); today's first
GRIDS = (
    ("20 x 0.01 s (0.2 s)", 20, 20, None),
    ("2 + 18 x 0.05 s (0.92 s)", 20, 2, 0.05),
    ("2 + 18 x 0.1 s (1.82 s)", 20, 2, 0.1),
    ("2 + 38 x 0.05 s (1.92 s)", 40, 2, 0.05),
    ("2 + 28 x 0.1 s (2.82 s)", 30, 2, 0.1),
)


def grid_config(base: ControllerConfig, stages: int, fine: int, step_s) -> ControllerConfig:
    return replace(base, horizon=stages, horizon_fine_stages=fine, horizon_step_s=step_s)


class Recorder:
    """Flies its controller and keeps every tick's estimate and a preview of `span` ticks."""

    def __init__(self, controller, span_ticks: int):
        self.controller, self.ticks = controller, []
        self.horizon = span_ticks
        self.preview_ticks = np.arange(span_ticks + 1)

    def command(self, x, *window):
        self.ticks.append((x.copy(), *(w.copy() for w in window)))
        nodes = self.controller.preview_ticks
        return self.controller.command(x, *(w[nodes] for w in window))


def tick_set_run(vehicle, config, experiment, label) -> Run:
    """The flight one tick set replays."""
    if experiment is None:
        hover = Hover(paper_to_ned((0.0, 0.0, 2.0)))
        return Run("large_offset", config, hover, 5.0, initial_offset=((1, LARGE_OFFSET_M),))
    return next(r for r in experiment_runs(experiment, vehicle, 0, config) if r.label == label)


def record_ticks(vehicle, run, span_ticks, max_ticks=None):
    recorder = Recorder(run.config.build_controller(vehicle), span_ticks)
    fly_run(vehicle, run, recorder)
    return recorder.ticks[:max_ticks]


def percentiles_ms(samples_s) -> dict:
    ms = np.asarray(samples_s) * 1e3
    if not ms.size:
        return {"median": None, "p99": None, "max": None, "n": 0}
    return {
        "median": float(np.median(ms)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(ms.max()),
        "n": int(ms.size),
    }


def replay(make_controller, ticks):
    """A fresh controller over the recorded ticks at its grid's nodes: (s per tick, outputs)."""
    controller = make_controller()
    nodes = controller.preview_ticks
    seconds, outputs = [], []
    for x, *window in ticks:
        sampled = [w[nodes] for w in window]
        started = time.perf_counter()
        outputs.append(controller.command(x, *sampled))
        seconds.append(time.perf_counter() - started)
    return seconds, outputs


def best_of(repeats, make_controller, ticks):
    return min(
        (replay(make_controller, ticks) for _ in range(repeats)), key=lambda run: np.median(run[0])
    )


def exact_answers(config, vehicle, ticks):
    """The exact first command and whether a constraint binds, tick by tick, for config's QP
    (its grid, and its solver's tilt penalty)."""
    mpc = config.build_controller(vehicle)
    exact = ExactQP(mpc)
    nodes = mpc.preview_ticks
    return [exact.solve(x, [w[nodes] for w in window]) for x, *window in ticks]


GROUPS = (("constrained", True), ("unconstrained", False))


def candidate_summary(mpc, seconds, outputs, exact, scale) -> dict:
    """One candidate on one tick set: time, fallbacks, rotor excess, distance from exact, with
    the ticks whose exact plan touches a constraint apart."""
    summary = {"ticks": len(outputs)}
    for group, constrained in GROUPS:
        picked = [i for i, (_, active) in enumerate(exact) if active == constrained]
        solved = [i for i in picked if not outputs[i].fallback]
        distance = [
            float(np.max(np.abs(outputs[i].info["planned_wrench"] - exact[i][0]) / scale))
            for i in solved
        ]
        summary[group] = {
            "ticks": len(picked),
            "tick_ms": percentiles_ms([seconds[i] for i in picked]),
            "fallbacks": len(picked) - len(solved),
            "timeouts": sum(outputs[i].info["status"] == TIMED_OUT for i in picked),
            "rotor_limits_missed": sum(
                outputs[i].info["status"] == ROTOR_LIMITS_MISSED for i in picked
            ),
            "max_rotor_excess_solved_n": max(
                (mpc.rotor_excess_n(outputs[i].info["planned_wrench"]) for i in solved),
                default=None,
            ),
            "max_distance_from_exact_of_full_scale": max(distance, default=None),
            "p99_distance_from_exact_of_full_scale": float(np.percentile(distance, 99))
            if distance
            else None,
        }
    summary["tick_ms"] = percentiles_ms(seconds)
    return summary


def closed_loop_wall_s(vehicle, config) -> float:
    """Wall time of a 20 s helix: 1 kHz physics, 100 Hz MPC, Kalman filter, in process."""
    helix = Helix([0.0, 0.0, -1.0])
    initial = np.zeros(12)
    initial[:3] = helix.start_ned
    result = fly(vehicle, Plant(vehicle, state=initial), config, helix, 20.0)
    return result.wall_s


def bench(quick: bool, repeats: int, grids=GRIDS, solvers=SOLVERS) -> dict:
    vehicle = load_vehicle()
    base = ControllerConfig(controller="mpc", **PLANNED_MOVE)  # flies the recorded flights
    configs = {name: grid_config(base, *spec) for name, *spec in grids}
    span = max(c.grid.span_ticks for c in configs.values())
    probe = base.build_controller(vehicle)
    scale = np.concatenate([[4 * probe.mixer.thrust_max_n], probe.mixer.torque_scale_nm])
    result = {
        "default": {
            "solver": ControllerConfig().solver,
            "grid": ControllerConfig().grid.steps_ticks,
        },
        "recorded_with": {"solver": base.solver, "grid": base.grid.steps_ticks},
        "load_average_1min_start": os.getloadavg()[0],
        "repeats": repeats,
        "solver_tolerance": {s: MPCController(vehicle, probe.model, solver=s).eps for s in solvers},
        "tick_sets": [name for name, *_ in TICK_SETS],
        "candidates": {},
    }
    recorded = {}
    for name, experiment, label in TICK_SETS:
        run = tick_set_run(vehicle, base, experiment, label)
        recorded[name] = record_ticks(vehicle, run, span, 150 if quick else TICKS_PER_SET)
    exact_cache = {}
    for grid_name, config in configs.items():
        for solver in solvers:
            candidate = replace(config, solver=solver)
            penalty = candidate.build_controller(vehicle).problem.tilt_slack_linear
            if (grid_name, penalty) not in exact_cache:
                exact_cache[grid_name, penalty] = {
                    name: exact_answers(candidate, vehicle, ticks)
                    for name, ticks in recorded.items()
                }
            exact = exact_cache[grid_name, penalty]
            sets, pooled_s = {}, {group: [] for group, _ in GROUPS}
            for name, ticks in recorded.items():
                seconds, outputs = best_of(
                    repeats, lambda c=candidate: c.build_controller(vehicle), ticks
                )
                mpc = candidate.build_controller(vehicle)
                sets[name] = candidate_summary(mpc, seconds, outputs, exact[name], scale)
                for group, constrained in GROUPS:
                    pooled_s[group] += [
                        t
                        for t, (_, active) in zip(seconds, exact[name], strict=True)
                        if active == constrained
                    ]
            mpc = candidate.build_controller(vehicle)
            result["candidates"][f"{solver} | {grid_name}"] = {
                "solver": solver,
                "grid": grid_name,
                "steps_ticks": list(candidate.grid.steps_ticks),
                "span_s": candidate.grid.span_ticks * candidate.dt_s,
                "variables": mpc.backend.variables,
                "constraints": mpc.backend.constraints,
                "tick_sets": sets,
                "all": pooled(sets, pooled_s),
                "flight_20s_wall_s": None if quick else closed_loop_wall_s(vehicle, candidate),
            }
    result["load_average_1min_end"] = os.getloadavg()[0]
    return result


def pooled(sets: dict, seconds: dict) -> dict:
    """Over all tick sets, constrained and unconstrained ticks apart: tick time, the worst
    distance and rotor excess, fallbacks."""
    out = {}
    for group, _ in GROUPS:
        groups = [s[group] for s in sets.values()]
        out[group] = {
            key: max((g[key] for g in groups if g[key] is not None), default=None)
            for key in ("max_rotor_excess_solved_n", "max_distance_from_exact_of_full_scale")
        }
        out[group]["fallbacks"] = sum(g["fallbacks"] for g in groups)
        out[group]["ticks"] = sum(g["ticks"] for g in groups)
        out[group]["tick_ms"] = percentiles_ms(seconds[group])
    return out


def _ms(stats) -> str:
    if not stats["n"]:
        return "-"
    return f"{stats['median']:.3f} / {stats['p99']:.2f} / {stats['max']:.1f}"


def _pct(value) -> str:
    return "-" if value is None else f"{100 * value:.2g} %"


def markdown(result: dict) -> str:
    """The solver table (each solver on each grid, constrained and unconstrained ticks apart)
    and the tick cost per grid (DAQP)."""
    lines = [
        f"Load average {result['load_average_1min_start']:.2f} at the start, "
        f"{result['load_average_1min_end']:.2f} at the end; best of {result['repeats']} "
        "replays; tick times median / p99 / max in ms; distance: the first command's largest "
        "difference from the exact solution, share of full scale.",
        "",
        "| solver | grid | ticks with a constraint active: tick | max distance | "
        "without: tick | max distance | fallbacks | worst rotor-limit excess |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for cand in result["candidates"].values():
        pool = cand["all"]
        excess = max((pool[g]["max_rotor_excess_solved_n"] or 0.0 for g, _ in GROUPS), default=0.0)
        fallbacks = sum(pool[g]["fallbacks"] for g, _ in GROUPS)
        lines.append(
            f"| {cand['solver']} | {cand['grid']} | {_ms(pool['constrained']['tick_ms'])} "
            f"| {_pct(pool['constrained']['max_distance_from_exact_of_full_scale'])} "
            f"| {_ms(pool['unconstrained']['tick_ms'])} "
            f"| {_pct(pool['unconstrained']['max_distance_from_exact_of_full_scale'])} "
            f"| {fallbacks} | {excess:.1e} N |"
        )
    lines += [
        "",
        "| grid (DAQP) | span | QP variables / rows | tick median / p99 / max, ms, by set: "
        + ", ".join(result["tick_sets"])
        + " | 20 s flight in process, wall s |",
        "|---|---|---|---|---|",
    ]
    for cand in result["candidates"].values():
        if cand["solver"] != "daqp":
            continue
        by_set = "; ".join(_ms(s["tick_ms"]) for s in cand["tick_sets"].values())
        wall = cand["flight_20s_wall_s"]
        lines.append(
            f"| {cand['grid']} | {cand['span_s']:.2f} s | {cand['variables']} / "
            f"{cand['constraints']} | {by_set} | {'-' if wall is None else f'{wall:.2f}'} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    form = parser.add_mutually_exclusive_group(required=True)
    form.add_argument("--json", action="store_true", help="print JSON")
    form.add_argument("--markdown", action="store_true", help="print the Markdown tables")
    parser.add_argument("--quick", action="store_true", help="150 ticks a set, one replay")
    parser.add_argument("--repeats", type=int, default=3, help="replays per candidate, best kept")
    parser.add_argument(
        "--from-json", metavar="FILE", help="print the tables of a saved --json run, run nothing"
    )
    args = parser.parse_args()
    if args.from_json:
        result = json.loads(Path(args.from_json).read_text())
    else:
        result = bench(args.quick, 1 if args.quick else args.repeats)
    print(json.dumps(result, indent=2) if args.json else markdown(result))


if __name__ == "__main__":
    main()
