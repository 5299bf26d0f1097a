"""The `mavquad` command: experiments in process, flying a vehicle over MAVLink, reports, plots.

Bad input ends with one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from importlib.metadata import version
from pathlib import Path

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse, but an error is one line naming the fix (no usage block)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"mavquad: error: {message} (see {self.prog} --help)\n")


def _experiment(args) -> int:
    from mavquad.analysis.experiments import NAMES, run_experiment
    from mavquad.analysis.tables import table_heading, table_ii, table_iii
    from mavquad.control.config import load_controller_config
    from mavquad.core.vehicle import load_vehicle

    if args.name not in (*NAMES, "all"):
        raise ValueError(f"unknown experiment {args.name!r}: choose from {', '.join(NAMES)}, all")
    controllers = ("mpc", "lqr") if args.controller == "both" else (args.controller,)
    base = load_controller_config(args.controller_config) if args.controller_config else None
    out = Path(args.out)
    vehicle = load_vehicle(args.vehicle)
    names = NAMES if args.name == "all" else (args.name,)
    results = {}
    for number, name in enumerate(names, 1):
        print(f"mavquad: experiment {number}/{len(names)}: {name} ...", file=sys.stderr, flush=True)
        started_s = time.monotonic()
        results[name] = run_experiment(name, out, vehicle, args.seed, controllers, base)
        took_s = time.monotonic() - started_s
        print(f"mavquad: experiment {name} done in {took_s:.1f} s", file=sys.stderr, flush=True)
    if args.name != "all":
        print(json.dumps(results[args.name]["runs"], indent=2))
        print(f"wrote {out / args.name}")
        return 0
    summary = (
        "Table II: step to (1, 1, 1) m\n\n" + table_ii(results) + "\n\n"
        "Table III, measured\n\n" + table_iii(results) + "\n\n"
        "Start headings\n\n" + table_heading(results) + "\n"
    )
    (out / "summary.md").write_text(summary)
    (out / "summary.json").write_text(json.dumps(results, indent=2))
    print(summary)
    print(f"wrote {out}/<experiment>/ (metrics.json, CSV, PNG) and {out}/summary.md")
    return 0


def _report(args) -> int:
    from mavquad.analysis.report import report, report_text

    log_dir = Path(args.log_dir)
    metrics = report(log_dir)
    print(json.dumps(metrics, indent=2) if args.json else report_text(log_dir, metrics))
    return 0


def _plot(args) -> int:
    from mavquad.analysis.report import plot

    for path in plot(Path(args.log_dir)):
        print(path)
    return 0


def _identify(args) -> int:
    from mavquad.analysis.identify import write_identified
    from mavquad.core.vehicle import FLOWN_VEHICLE, load_vehicle

    log_dir = Path(args.log_dir)
    flown = log_dir / FLOWN_VEHICLE
    base = args.vehicle or (flown if flown.is_file() else "default")
    write_identified(log_dir, load_vehicle(base), Path(args.out))
    print(Path(args.out).read_text(), end="")
    return 0


def _campaign(args) -> int:
    from mavquad.analysis.campaign.command import run_from_args

    return run_from_args(args)


def _fly(args) -> int:
    from mavquad.offboard.args import run_from_args

    return run_from_args(args)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mavquad", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {version('mavquad')}")
    sub = parser.add_subparsers(dest="command", required=True)

    exp = sub.add_parser("experiment", help="reproduce the paper's experiments in process")
    exp.add_argument(
        "name", help="openloop, step, line, helix, noise, wind, mismatch, heading or all"
    )
    exp.add_argument("--controller", choices=("mpc", "lqr", "both"), default="both")
    exp.add_argument("--out", default="out", help="output folder (default: out)")
    exp.add_argument("--seed", type=int, default=0)
    exp.add_argument("--vehicle", default="default", help="shipped vehicle name or TOML path")
    exp.add_argument(
        "--controller-config",
        metavar="FILE",
        help="controller settings (TOML, examples/controller.toml): solver, horizon, weights ...",
    )
    exp.set_defaults(func=_experiment)

    rep = sub.add_parser(
        "report",
        help="the metrics of a flight log folder as a table (writes metrics.json)",
        description="Metrics of the flights in a log folder: its CSVs, or its .tlog files when "
        "it has no CSV (mavquad's or any autopilot's), with the lines `mavquad fly` printed "
        "when it holds that flight's summary.json.",
    )
    rep.add_argument("log_dir", help="folder written by mavquad fly (or holding a .tlog)")
    rep.add_argument("--json", action="store_true", help="print the metrics as JSON instead")
    rep.set_defaults(func=_report)

    plot = sub.add_parser("plot", help="write paper-style figures of a flight log folder")
    plot.add_argument("log_dir", help="folder written by mavquad fly (or holding a .tlog)")
    plot.set_defaults(func=_plot)

    ident = sub.add_parser("identify", help="estimate a vehicle file from a `fly --log` folder")
    ident.add_argument("log_dir")
    ident.add_argument(
        "--vehicle",
        help="base vehicle, the file the flight was flown with: name or TOML path (default: "
        "the folder's vehicle.toml, which `mavquad fly` writes; without one, default)",
    )
    ident.add_argument("--out", required=True, help="vehicle TOML to write")
    ident.set_defaults(func=_identify)

    from mavquad.analysis.campaign import command as campaign

    camp = sub.add_parser(
        "campaign",
        help="thousands of seeded, randomized flights on Dask: success rates, worst cases",
        description=campaign.DESCRIPTION,
        epilog=campaign.EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    campaign.add_arguments(camp)
    camp.set_defaults(func=_campaign)

    from mavquad.offboard.args import DESCRIPTION, EXAMPLES, add_arguments

    fly = sub.add_parser(
        "fly",
        help="fly a MAVLink vehicle offboard (mavquad-sitl, PX4, ...)",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )

    add_arguments(fly)
    fly.set_defaults(func=_fly)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:  # VehicleError is a ValueError
        print(f"mavquad: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
