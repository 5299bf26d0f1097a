"""`mavquad campaign`: its arguments, and what it does with them (fly, summarize, replay)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

DESCRIPTION = (
    "Fly a campaign of seeded, randomized flights (a TOML spec) on Dask, each drawn set of "
    "conditions flown by every controller of the spec; rows go to OUT/flights/*.parquet as "
    "flights finish, then the summary (Markdown table, summary.json, plots) to OUT."
)
EXAMPLES = """examples:
  mavquad campaign campaigns/paper-robustness.toml --workers 2
  mavquad campaign campaigns/stress.toml --scheduler tcp://10.0.0.5:8786 --out out/stress
  mavquad campaign campaigns/stress.toml --out out/stress --resume
  mavquad campaign campaigns/stress.toml --replay 17 --out out/stress/replay-17
"""


def add_arguments(parser) -> None:
    parser.add_argument("spec", help="campaign spec (TOML), e.g. campaigns/stress.toml")
    parser.add_argument("--flights", type=int, help="draws to fly (default: the spec's)")
    parser.add_argument("--seed", type=int, help="campaign seed (default: the spec's)")
    parser.add_argument("--out", help="output folder (default: out/campaign-NAME)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        type=int,
        help="local worker processes (default: the cores; 0: in this process, without Dask)",
    )
    where.add_argument("--scheduler", help="a running Dask scheduler, e.g. tcp://host:8786")
    parser.add_argument(
        "--over-mavlink",
        action="store_true",
        help="fly each draw as a mavquad-sitl + mavquad fly pair in lockstep on loopback "
        "(take-off, pattern, landing), not in process",
    )
    parser.add_argument("--resume", action="store_true", help="fly only what OUT is missing")
    parser.add_argument(
        "--replay", type=int, metavar="INDEX", help="fly draw INDEX alone, write its log and plots"
    )


def _replay(spec, index: int, out: Path) -> int:
    """Fly one draw with every controller; write CSVs and plots; print the rows."""
    from mavquad.analysis.campaign.flight import fly_one
    from mavquad.analysis.flightlog import write_csv
    from mavquad.analysis.plots import plot_flight

    out.mkdir(parents=True, exist_ok=True)
    logs, rows = {}, []
    for controller in spec.controllers:
        row, log = fly_one(spec, index, controller)
        rows.append(row)
        if log is not None:
            logs[controller] = log
            write_csv(out / f"{controller}.csv", log)
    if logs:
        plot_flight(logs, out, title=f"{spec.name} draw {index} (seed {spec.seed})")
    print(json.dumps(rows, indent=2))
    print(f"wrote {out}")
    return 0


def run_from_args(args) -> int:
    from mavquad.analysis.campaign.runner import run_campaign
    from mavquad.analysis.campaign.spec import SpecError, load_spec
    from mavquad.analysis.campaign.summary import summarize

    spec = load_spec(args.spec, args.flights, args.seed)
    if args.over_mavlink:
        from mavquad.analysis.campaign.over_mavlink import check

        if errors := check(spec):
            raise SpecError("\n".join(f"{spec.path}: {line}" for line in errors))
        spec = replace(spec, over_mavlink=True)
    out = Path(args.out or f"out/campaign-{spec.name}")
    if args.replay is not None:
        return _replay(spec, args.replay, out)
    if args.workers is not None and args.workers < 0:
        raise ValueError(f"--workers must be >= 0, got {args.workers}")
    run_campaign(spec, out, args.workers, args.scheduler, args.resume)
    _, table = summarize(out, spec)
    print(table)
    print(f"\nwrote {out}/ (flights/*.parquet, summary.md, summary.json, *.png)")
    return 0
