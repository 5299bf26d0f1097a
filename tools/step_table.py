"""The set-point steps planned by the controller: MPC and LQR on the same weights, against the
paper and the time-optimal bound; prints the table.  The MPC is the one that plans the move
(`mavquad.control.config.PLANNED_MOVE`: DAQP, 2 + 18 x 0.1 s).

    python tools/step_table.py --markdown     # the README's table
    python tools/step_table.py --json        # --markdown --from-json FILE: its table again
    python tools/step_table.py --markdown --controller-config FILE   # other weights, grid...

Each step is the paper's raw kind: the set-point jumps, no shaping, no feed-forward, so the
controller alone plans the move within the 45° tilt and the rotor limits. Steps: the paper's
(1, 1, 1) m; 5 m and 10 m north; 5 m north across a 50 km/h wind from the west (the wind has
blown for WIND_SETTLE_S before the step, so the force estimate holds it; holding the line takes
41° of the 45°). Rise (10-90 %), settle (2 %), overshoot, measured from the step; the bound
(`mavquad.planning.bound`): the time-optimal move at the tilt and thrust limits, its rise and
its arrival at rest on the target, to compare with the settle time.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, replace

import numpy as np
import table_output

from mavquad.analysis.experiments import (
    RAW_STEP_AT_S,
    WIND_50_KMH_MPS,
    WIND_RISE_S,
    Run,
    fly_run,
)
from mavquad.control.config import (
    PLANNED_MOVE,
    ControllerConfig,
    ControllerConfigError,
    load_controller_config,
)
from mavquad.core.frames import paper_to_ned
from mavquad.core.vehicle import load_vehicle
from mavquad.planning.bound import time_optimal_move
from mavquad.planning.paper import PAPER_TABLE_II, STEP_TARGET_PAPER
from mavquad.planning.trajectories import SetpointStep
from mavquad.sim.wind import ConstantWind

WIND_SETTLE_S = 8.0
HOLD_AFTER_S = 6.0  # flown after the step


def steps():
    """(name, start, end, step time s, wind, crosswind m/s for the bound or None, axes)."""
    start = np.zeros(3)
    crosswind = ConstantWind((0.0, WIND_50_KMH_MPS, 0.0), rise_s=WIND_RISE_S)
    return (
        (
            "paper (1, 1, 1) m",
            start,
            paper_to_ned(STEP_TARGET_PAPER),
            RAW_STEP_AT_S,
            None,
            None,
            ("x", "y", "z"),
        ),
        ("5 m north", start, np.array([5.0, 0.0, 0.0]), RAW_STEP_AT_S, None, 0.0, ("x",)),
        ("10 m north", start, np.array([10.0, 0.0, 0.0]), RAW_STEP_AT_S, None, 0.0, ("x",)),
        (
            "5 m north, 50 km/h wind from the west",
            start,
            np.array([5.0, 0.0, 0.0]),
            WIND_SETTLE_S,
            crosswind,
            WIND_50_KMH_MPS,
            ("x",),
        ),
    )


def table(config: ControllerConfig) -> dict:
    vehicle = load_vehicle()
    tilt = math.radians(config.tilt_max_deg)
    rows = []
    for name, start, end, at_s, wind, crosswind, axes in steps():
        row = {"step": name, "runs": {}}
        for controller in ("mpc", "lqr"):
            run = Run(
                controller,
                replace(config, controller=controller),
                SetpointStep(start, end, at_s),
                at_s + HOLD_AFTER_S,
                wind=wind,
                ground_z_ned_m=5.0,
                metrics_options={"step_axes": axes},
            )
            _, metrics = fly_run(vehicle, run)
            row["runs"][controller] = {
                "step": metrics["step"],
                "max_tilt_deg": metrics["max_tilt_deg"],
                "motor_saturation_ticks": metrics["motor_saturation_ticks"],
                "fallback_ticks": metrics["fallback_ticks"],
            }
        if crosswind is not None:
            distance_m = float(np.linalg.norm(end - start))
            try:
                bound = time_optimal_move(vehicle, distance_m, tilt, crosswind)
            except ValueError:  # a tilt limit below what holding the line takes: no move
                row["bound"] = None
            else:
                row["bound"] = {"rise_s": bound.rise_s, "arrival_s": bound.arrival_s}
        rows.append(row)
    return {
        "config": {
            "solver": config.solver,
            "grid": config.grid.steps_ticks,
            "tilt_max_deg": config.tilt_max_deg,
            "weights": asdict(config.weights),
        },
        "rows": rows,
    }


def _figures(step) -> str:
    def value(v, unit):
        return "never" if v is None else f"{v:.2f}{unit}"

    return (
        f"{value(step['rise_s'], ' s')} / {value(step['settle_s'], ' s')} / "
        f"{value(step['overshoot_pct'], ' %')}"
    )


def markdown(result: dict) -> str:
    lines = [
        "| step | axis | MPC rise / settle / overshoot | LQR | paper | time-optimal bound: "
        "rise / arrival | MPC settle / bound arrival | max tilt MPC / LQR, deg | "
        "ticks a rotor was clipped MPC / LQR | MPC fallbacks |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        mpc, lqr = row["runs"]["mpc"], row["runs"]["lqr"]
        for axis, figures in mpc["step"].items():
            paper = PAPER_TABLE_II[axis] if row["step"].startswith("paper") else None
            paper_text = f"{paper[0]:.2f} s / {paper[1]:.2f} s / {paper[2]:.1f} %" if paper else ""
            bound = row.get("bound")
            bound_text = f"{bound['rise_s']:.2f} s / {bound['arrival_s']:.2f} s" if bound else ""
            if "bound" in row and bound is None:
                bound_text = "none: holding the line takes more tilt than the limit"
            ratio = ""
            if bound and figures["settle_s"] is not None:
                ratio = f"{figures['settle_s'] / bound['arrival_s']:.2f}"
            lines.append(
                f"| {row['step']} | {axis} | {_figures(figures)} | {_figures(lqr['step'][axis])} "
                f"| {paper_text} | {bound_text} | {ratio} "
                f"| {mpc['max_tilt_deg']:.1f} / {lqr['max_tilt_deg']:.1f} "
                f"| {mpc['motor_saturation_ticks']} / {lqr['motor_saturation_ticks']} "
                f"| {mpc['fallback_ticks']} |"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    table_output.add_flags(parser)
    parser.add_argument(
        "--controller-config",
        metavar="FILE",
        help="controller settings over the planned MPC's (examples/controller.toml's keys)",
    )
    args = parser.parse_args()
    config = ControllerConfig(**PLANNED_MOVE)
    if args.controller_config:
        try:
            config = load_controller_config(args.controller_config, config)
        except ControllerConfigError as exc:
            parser.exit(2, f"step_table: {exc}\n")
    table_output.emit(args, lambda: table(config), markdown)


if __name__ == "__main__":
    main()
