"""Benchmark campaigns: flights per second serially and on 2 Dask workers, and one flight's cost.

    python tools/bench_campaign.py --json            # JSON on stdout
    python tools/bench_campaign.py --json --draws 24  # more draws for the throughput figure
    python tools/bench_campaign.py --markdown [--from-json FILE]   # the table of docs/CAMPAIGNS.md

Throughput: the same draws of a hover in random wind (the paper-robustness spec, its flights cut
to --duration-s) flown by MPC and LQR, first one after another in this process, then on a
LocalCluster of 2 single-threaded worker processes (started and warmed up before the clock
runs: startup is reported apart).  Cost: the wall time of one in-process MPC flight (hover in
8 m/s wind) against the horizon and against the flight's length, LQR beside it.  The machine's
load average is printed with the figures: on a shared machine, rerun when it is high.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

from mavquad.analysis.campaign.flight import fly_index, fly_one
from mavquad.analysis.campaign.spec import Draw, load_spec

SPEC = Path(__file__).resolve().parents[1] / "campaigns" / "paper-robustness.toml"
HORIZONS = (5, 10, 20, 40)
DURATIONS_S = (2.0, 4.0, 8.0)
COST_WIND = Draw("constant", (8.0,))


def throughput(spec, draws: int) -> dict:
    """Flights per second serially and on 2 local workers, on the same draws."""
    from distributed import Client, LocalCluster

    flights = draws * len(spec.controllers)
    fly_index(spec, draws)  # warm this process up (imports, caches) on a draw not timed
    started = time.perf_counter()
    serial_rows = [fly_index(spec, i) for i in range(draws)]
    serial_s = time.perf_counter() - started
    started = time.perf_counter()
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        Client(cluster) as client,
    ):
        client.run(fly_index, spec, draws)  # every worker imports and flies once, untimed
        startup_s = time.perf_counter() - started
        started = time.perf_counter()
        futures = client.map(partial(fly_index, spec), range(draws), pure=False)
        parallel_rows = client.gather(futures)
        parallel_s = time.perf_counter() - started
    same = [[r["rmse_m"] for r in rows] for rows in serial_rows] == [
        [r["rmse_m"] for r in rows] for rows in parallel_rows
    ]
    return {
        "draws": draws,
        "flights": flights,
        "flight_s": spec.duration_s,
        "serial_flights_per_s": flights / serial_s,
        "workers_2_flights_per_s": flights / parallel_s,
        "ratio": serial_s / parallel_s,
        "cluster_startup_s": startup_s,
        "same_rmse_serial_and_parallel": same,
    }


def flight_cost(spec) -> dict:
    """Wall seconds of one flight against horizon (MPC) and flight length (MPC and LQR)."""
    windy = replace(spec, draws={"wind_speed_mps": COST_WIND})

    def wall_s(controller, **changes):
        row, _ = fly_one(replace(windy, **changes), 0, controller)
        return row["wall_s"]

    return {
        "mpc_by_horizon_4s_flight": {h: wall_s("mpc", horizon=h, duration_s=4.0) for h in HORIZONS},
        "by_duration_s_horizon_20": {
            d: {c: wall_s(c, duration_s=d, rmse_after_s=0.0) for c in ("mpc", "lqr")}
            for d in DURATIONS_S
        },
    }


def markdown(result: dict) -> str:
    """The table of one run."""
    rate, cost = result["throughput"], result["cost_wall_s"]
    horizons, durations = cost["mpc_by_horizon_4s_flight"], cost["by_duration_s_horizon_20"]

    def seconds(values) -> str:
        return " / ".join(f"{v:.2f}" for v in values) + " s"

    rows = [
        ("serially, in process", f"{rate['serial_flights_per_s']:.2f} flights/s"),
        ("2 local workers", f"{rate['workers_2_flights_per_s']:.2f} flights/s"),
        ("ratio (goal >= 1.8 on an idle machine)", f"{rate['ratio']:.2f}"),
        ("LocalCluster start and first flight per worker", f"{rate['cluster_startup_s']:.1f} s"),
        (
            f"one 4 s MPC flight, horizon {' / '.join(str(h) for h in horizons)}",
            seconds(horizons.values()),
        ),
        *(
            (
                f"one flight of {' / '.join(f'{float(d):g}' for d in durations)} s, {c.upper()}",
                seconds(by[c] for by in durations.values()),
            )
            for c in ("mpc", "lqr")
        ),
        ("same RMSE serially and on the workers", str(rate["same_rmse_serial_and_parallel"])),
    ]
    before, after = result["load_average_before"][0], result["load_average_after"][0]
    lines = [
        f"({rate['draws']} draws of {rate['flight_s']:g} s, {rate['flights']} flights; load "
        f"average {before:.1f} before, {after:.1f} after, on {result['cpus']} cores)",
        "",
        "| measure | value |",
        "|---|---|",
        *(f"| {measure} | {value} |" for measure, value in rows),
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--markdown", action="store_true", help="print the table")
    parser.add_argument("--from-json", help="the table of a --json run; run nothing")
    parser.add_argument("--draws", type=int, default=12, help="draws for the throughput figure")
    parser.add_argument("--duration-s", type=float, default=2.0, help="flight length, s")
    args = parser.parse_args()
    if args.from_json:
        print(markdown(json.loads(Path(args.from_json).read_text())))
        return
    spec = replace(load_spec(SPEC), duration_s=args.duration_s, rmse_after_s=0.0)
    load_before = os.getloadavg()
    result = {
        "cpus": os.cpu_count(),
        "load_average_before": load_before,
        "throughput": throughput(spec, args.draws),
        "cost_wall_s": flight_cost(spec),
        "load_average_after": os.getloadavg(),
    }
    print(markdown(result) if args.markdown and not args.json else json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
