"""RotorPy's plant beside the built-in one: both daemons in lockstep, the same flights on each.

    python tools/rotorpy_table.py [--markdown] [--out out/rotorpy_table]
        [--plant builtin:default --plant rotorpy:px4_sihsim_quadx ...] [--controller mpc ...]
    python tools/rotorpy_table.py --from-json out/rotorpy_table/table.json   # its table again

For each plant (`builtin:VEHICLE_FILE` or `rotorpy:ROTORPY_VEHICLE`, flown with the vehicle file
derived from it) and controller, starts `mavquad-sitl --lockstep` and `mavquad fly --lockstep`
on loopback and flies: the step (worst-axis rise, settle, overshoot), the helix (RMSE after its
first period), hover in a 5 m/s north wind (RMS error) and the step again with the plant's mass
x1.2 and inertia x1.3 (worst-axis overshoot). Prints JSON (also written to OUT/table.json),
or with --markdown the table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.metrics import flight_metrics
from mavquad.control.config import CONTROLLERS
from mavquad.loopback import free_udp_port, stop
from mavquad.planning.trajectories import HELIX_PERIOD_S
from sitl.plants import ROTORPY_VEHICLES

BIN = Path(sys.executable).parent
PLANTS = (
    "builtin:default",
    "builtin:rotorpy_px4_sihsim_quadx",
    "rotorpy:px4_sihsim_quadx",
    "rotorpy:crazyflie",
)
WIND_NED_MPS = ("5", "0", "0")
MASS_SCALE, INERTIA_SCALE = "1.2", "1.3"
# RotorPy's integrator costs about 1 ms a step: 200 Hz physics (and the SITL's own loops at
# most that) keeps a lockstep flight at a few times real time; the built-in plant keeps 1 kHz
ROTORPY_FLAGS = ("--physics-rate-hz", "200", "--autopilot-rate-hz", "200")
# scenario -> (trajectory, extra SITL flags)
SCENARIOS = {
    "step": ("step", ()),
    "helix": ("helix", ()),
    "wind": ("hover", ("--wind-ned", *WIND_NED_MPS)),
    "mismatch": (
        "step",
        ("--plant-mass-scale", MASS_SCALE, "--plant-inertia-scale", INERTIA_SCALE),
    ),
}
FLIGHT_TIMEOUT_S = 600.0
ATTEMPTS = 3  # a flight whose lockstep did not hold is flown again, at most this often
FREE_RUN = "running in real time"  # the SITL's log lines when time runs without the controller
LOCKED = "echoes are back"


def plant_flags(plant: str) -> tuple[str, list[str]]:
    """(vehicle file the controller flies, SITL flags) of a `kind:name` plant."""
    kind, _, name = plant.partition(":")
    if kind == "builtin" and name:
        return name, ["--vehicle", name]
    if kind == "rotorpy" and name in ROTORPY_VEHICLES:
        flags = ["--physics", "rotorpy", "--rotorpy-vehicle", name, *ROTORPY_FLAGS]
        return ROTORPY_VEHICLES[name], flags
    raise ValueError(
        f"plant {plant!r}: want builtin:VEHICLE or rotorpy:NAME, NAME one of "
        f"{', '.join(ROTORPY_VEHICLES)}"
    )


def lockstep_held(sitl_log: str) -> bool:
    """Whether the SITL locked to the controller and never ran free after that.

    Before the controller's first echo the SITL may run in real time (the protocol: until a
    controller's heartbeat comes); on a loaded machine a controller slow to answer makes it run
    free again, and that flight is not the deterministic one the table stands for.
    """
    lines = sitl_log.splitlines()
    free = [i for i, line in enumerate(lines) if FREE_RUN in line]
    if not free:  # the controller answered before time ever ran free: locked from the start
        return True
    locked = [i for i, line in enumerate(lines) if LOCKED in line and i > free[0]]
    return bool(locked) and not any(i > locked[0] for i in free)


def fly(out: Path, plant: str, controller: str, scenario: str) -> dict:
    """One lockstep flight over MAVLink whose lockstep held; its summary.json."""
    for attempt in range(1, ATTEMPTS + 1):
        summary = fly_once(out, plant, controller, scenario)
        if lockstep_held((out / "sitl.log").read_text()):
            return summary | {"attempts": attempt}
    raise RuntimeError(f"{out}: lockstep did not hold in {ATTEMPTS} attempts (see sitl.log)")


def fly_once(out: Path, plant: str, controller: str, scenario: str) -> dict:
    """One lockstep flight over MAVLink; its summary.json."""
    vehicle, sitl_flags = plant_flags(plant)
    trajectory, extra = SCENARIOS[scenario]
    out.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    sitl_cmd = [
        str(BIN / "mavquad-sitl"),
        "--offboard",
        f"udpout:127.0.0.1:{port}",
        "--offboard-source-port",
        "0",
        "--gcs",
        "none",
        "--lockstep",
        *sitl_flags,
        *extra,
    ]
    fly_cmd = [
        str(BIN / "mavquad"),
        "fly",
        "--connect",
        f"udpin:127.0.0.1:{port}",
        "--controller",
        controller,
        "--trajectory",
        trajectory,
        "--vehicle",
        vehicle,
        "--log",
        str(out),
        "--lockstep",
    ]
    started = time.monotonic()
    with (out / "sitl.log").open("w") as sitl_log, (out / "fly.log").open("w") as fly_log:
        sitl = subprocess.Popen(sitl_cmd, stdout=sitl_log, stderr=subprocess.STDOUT)
        try:
            flown = subprocess.run(
                fly_cmd, stdout=fly_log, stderr=subprocess.STDOUT, timeout=FLIGHT_TIMEOUT_S
            )
        finally:
            stop(sitl)
    summary_path = out / "summary.json"
    if not summary_path.is_file():
        raise RuntimeError(f"{out}: mavquad fly wrote no summary (exit {flown.returncode})")
    summary = json.loads(summary_path.read_text())
    summary["exit_code"] = flown.returncode
    summary["wall_total_s"] = time.monotonic() - started
    return summary


def helix_rmse_after_first_period_m(log_dir: Path, span_s) -> float:
    """Tracking RMSE over the helix from the end of its first period to the landing."""
    log = read_csv(log_dir / "flight.csv")
    inside = (log["t"] >= span_s[0]) & (log["t"] < span_s[1])
    part = {key: column[inside] for key, column in log.items()}
    return flight_metrics(part, rmse_after_s=span_s[0] + HELIX_PERIOD_S)["rmse_m"]


def worst_step(step: dict) -> dict:
    """Worst axis of each step figure (None where an axis never got there)."""

    def worst(key):
        values = [axis[key] for axis in step.values()]
        return None if any(v is None for v in values) else max(values)

    return {key: worst(key) for key in ("rise_s", "settle_s", "overshoot_pct")}


def measure(out: Path, plant: str, controller: str) -> dict:
    """The four figures of one plant and controller, each from its own flight."""
    row: dict = {"plant": plant, "controller": controller, "flights": {}}
    for scenario in SCENARIOS:
        folder = out / plant.replace(":", "-") / controller / scenario
        summary = fly(folder, plant, controller, scenario)
        row["flights"][scenario] = {
            "log": str(folder),
            "exit_code": summary["exit_code"],
            "real_time_factor": summary["real_time_factor"],
            "missed_deadlines": summary["missed_deadlines"],
            "attempts": summary["attempts"],
        }
        if scenario == "step":
            row["step"] = worst_step(summary["step"])
        elif scenario == "helix":
            span = summary["pattern"]["span_s"]
            row["helix_rmse_after_first_period_m"] = helix_rmse_after_first_period_m(folder, span)
        elif scenario == "wind":
            row["wind_hover_rms_m"] = summary["pattern"]["rmse_m"]
        else:
            row["mismatch_step_overshoot_pct"] = worst_step(summary["step"])["overshoot_pct"]
    return row


def markdown(rows: list[dict]) -> str:
    """The rows as the README's table."""

    def num(value, scale=1.0, digits=2):
        return "n/a" if value is None else f"{value * scale:.{digits}f}"

    lines = [
        "| plant | controller | step rise / settle / overshoot (worst axis) | helix RMSE after "
        "1st period, mm | hover in 5 m/s wind: RMS error, mm | mass x1.2, inertia x1.3: step "
        "overshoot, % | lockstep real-time factor | landed and disarmed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        step, flights = row["step"], row["flights"].values()
        factors = [f["real_time_factor"] for f in flights]
        lines.append(
            f"| {row['plant']} | {row['controller']} | {num(step['rise_s'])} s / "
            f"{num(step['settle_s'])} s / {num(step['overshoot_pct'])} % | "
            f"{num(row['helix_rmse_after_first_period_m'], 1e3, 1)} | "
            f"{num(row['wind_hover_rms_m'], 1e3, 1)} | "
            f"{num(row['mismatch_step_overshoot_pct'])} | "
            f"{min(factors):.1f}-{max(factors):.1f}x | "
            f"{sum(f['exit_code'] == 0 for f in flights)} of {len(factors)} |"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/rotorpy_table", help="log folders go here")
    parser.add_argument(
        "--plant", action="append", help=f"kind:name, repeatable (default: {', '.join(PLANTS)})"
    )
    parser.add_argument("--controller", action="append", choices=CONTROLLERS)
    parser.add_argument("--markdown", action="store_true", help="print a markdown table")
    parser.add_argument("--from-json", help="the table of a saved OUT/table.json; fly nothing")
    args = parser.parse_args()
    if args.from_json:
        print(markdown(json.loads(Path(args.from_json).read_text())))
        return 0
    plants = args.plant or list(PLANTS)
    controllers = args.controller or ["mpc", "lqr"]
    try:
        for plant in plants:
            plant_flags(plant)
        rows = [
            measure(Path(args.out), plant, controller)
            for plant in plants
            for controller in controllers
        ]
    except (ValueError, RuntimeError, subprocess.TimeoutExpired) as exc:
        print(f"rotorpy_table: error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(rows, indent=2, default=_plain)
    (Path(args.out) / "table.json").write_text(text)
    print(markdown(rows) if args.markdown else text)
    return 0


def _plain(value):
    return value.item() if isinstance(value, np.generic) else str(value)


if __name__ == "__main__":
    sys.exit(main())
