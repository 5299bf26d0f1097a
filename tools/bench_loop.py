"""Benchmark `mavquad fly` against a real `mavquad-sitl` over UDP on 127.0.0.1; prints JSON.

    python tools/bench_loop.py --json            # full run (about 3.5 minutes)
    python tools/bench_loop.py --json --quick    # a fast check (about 40 s)
    python tools/bench_loop.py --markdown --from-json run.json   # the README's table

What is measured, each from its own pair of processes (SITL generic profile, controller MPC
N = 20 flying the figure-eight; numbers from the controller's summary.json and flight.csv):
- a real-time flight at 100 Hz for --seconds: the share of ticks within deadline, tick
  lateness p99 (jitter), telemetry-to-setpoint latency p50 / p99, the CPU share of each
  process over the flight (from /proc/<pid>/stat);
- the highest loop rate (of --rates) whose short flight keeps 99.9 % of deadlines, and the
  highest whose tick work (CPU time from wake to setpoint sent, 99.9th percentile) fits in its
  period: the rate the loop would hold on a host that never took the CPU away;
- a lockstep flight of --lockstep-seconds: its real-time factor (simulated / wall seconds);
- the host itself: how long a busy loop with nothing to wait for is kept off the CPU (the
  stalls every deadline above also suffers), and the load average before the runs;
- a full garbage collection with the controller's modules, MPC and estimator loaded, before
  and after `gc.freeze()` (what both daemons do once set up): how long it would stall a tick;
- the same tick in process: back to back, after sleeping as a 100 Hz loop does, and after
  twice the largest cache's worth of memory was streamed through the caches before each
  (what other programs on a shared host do while a loop sleeps): what waking costs, and why.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import mavquad.offboard.flight  # noqa: F401  (the controller daemon's modules, for gc_pause)
from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.metrics import percentile_stats
from mavquad.control.config import ControllerConfig
from mavquad.core.vehicle import load_vehicle
from mavquad.heap import freeze_heap
from mavquad.loopback import (
    ROOT,
    cpu_s,
    fly_command,
    free_udp_port,
    sitl_command,
    sitl_links,
    spawn,
)
from mavquad.offboard.rate_check import TICK_SHARE_MAX, TickCost
from mavquad.planning.missions import pattern_segments
from mavquad.planning.trajectories import Helix, Hover, mission
from mavquad.sim.physics import Plant
from mavquad.sim.runner import fly as sim_fly
from mavquad.tick import TICK_STAGES

TRAJECTORY = "figure8"
PERCENTILES = (50, 99, 99.9)
DEADLINE_SHARE = 0.999
STALL_MS = 2.0  # a busy loop that does not run for this long was kept off the CPU
POLL_S = 0.2


def pattern_seconds(flight_s: float) -> float:
    """Pattern duration that makes the whole flight (take-off, pattern, landing) flight_s."""
    vehicle, config = load_vehicle("default"), ControllerConfig()

    def total(pattern_s: float) -> float:
        segments = pattern_segments(TRAJECTORY, vehicle, config.plan_limits, pattern_s)
        return mission(segments, [0.0, 0.0, 0.0], 0.0, 1.0).duration_s

    pattern_s = flight_s
    for _ in range(3):  # the landing depends on where the pattern ends: iterate
        pattern_s = max(1.0, pattern_s + flight_s - total(pattern_s))
    return pattern_s


def fly(rate_hz: float, flight_s: float, lockstep: bool = False) -> dict:
    """One SITL + controller pair; the controller's summary plus CPU shares."""
    port = free_udp_port()
    with tempfile.TemporaryDirectory() as log_dir:
        rate = ("--rate-hz", f"{rate_hz:g}")
        sitl_cmd = sitl_command(*sitl_links(port), "--profile", "generic", *rate)
        sitl_cmd += ["--log-level", "warning", *(["--lockstep"] if lockstep else [])]
        duration = ("--duration", f"{pattern_seconds(flight_s):.3f}")
        trajectory = ("--trajectory", TRAJECTORY, *duration, *rate)
        fly_cmd = fly_command(port, *trajectory, log_dir=log_dir, lockstep=lockstep)
        if not lockstep:  # fly every rate, and keep what the check before take-off said of it
            fly_cmd.append("--no-rate-check")
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE, "text": True}
        sitl = spawn(sitl_cmd, **quiet)
        controller = spawn(fly_cmd, **quiet)
        csv = Path(log_dir) / "flight.csv"
        window = []  # (wall, controller cpu, sitl cpu) while flying
        deadline = time.monotonic() + flight_s * 3 + 60
        try:
            while controller.poll() is None:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the flight at {rate_hz:g} Hz did not end")
                sample = (time.monotonic(), cpu_s(controller.pid), cpu_s(sitl.pid))
                if csv.exists() and csv.stat().st_size > 1000 and None not in sample:
                    window.append(sample)
                time.sleep(POLL_S)
        finally:
            sitl.terminate()
            sitl_err = sitl.communicate(timeout=10)[1]
            fly_err = controller.communicate(timeout=10)[1]
        summary_path = Path(log_dir) / "summary.json"
        if not summary_path.exists():  # never flew: nothing to measure
            raise RuntimeError(f"mavquad fly failed:\n{fly_err}\n{sitl_err}")
        summary = json.loads(summary_path.read_text())  # a lost flight is a result too
        log = read_csv(csv)
    (t0, c0, s0), (t1, c1, s1) = window[0], window[-1]
    # where a tick's time goes: each stage of mavquad.tick (wall time), then the rest of the
    # tick's CPU time (receiving, sending, logging) as what work_ms holds beyond them
    stages = {s: percentile_stats(log[f"{s}_ms"], PERCENTILES) for s in TICK_STAGES}
    in_tick = sum(np.nan_to_num(log[f"{s}_ms"]) for s in TICK_STAGES)
    stages["outside_tick"] = percentile_stats(log["work_ms"] - in_tick, PERCENTILES)
    return {
        "rate_hz": rate_hz,
        "lockstep": lockstep,
        "outcome": summary["outcome"],  # flown; guard: the flight was lost
        "outcome_reason": summary["outcome_reason"],
        "flown_s": summary["flown_s"],
        "wall_s": summary["wall_s"],
        "real_time_factor": summary["real_time_factor"],
        "ticks": summary["ticks"],
        "missed_deadlines": summary["missed_deadlines"],
        "deadline_share": summary["deadline_share"],
        "tick_late_ms": summary["tick_late_ms"],
        "work_ms": summary["work_ms"],
        "stages_ms": stages,
        "compute_fits": summary["work_ms"]["p99.9"] < 1e3 / rate_hz,
        "tick_check": summary["tick_check"],  # `mavquad.offboard.rate_check`: would it fly?
        "latency_ms": summary["latency_ms"],
        "solve_ms": summary["solve_ms"],
        "cpu_share": {"controller": (c1 - c0) / (t1 - t0), "sitl": (s1 - s0) / (t1 - t0)},
    }


def gc_pause(repeats: int = 5) -> dict:
    """Median time (ms) of a full collection over the heap of a set-up controller, before and
    after freeze_heap(), and how many objects the collector tracked before."""
    vehicle, config = load_vehicle("default"), ControllerConfig()
    solver = (config.build_controller(vehicle), config.build_estimator(vehicle, np.zeros(12)))

    def collect_ms() -> float:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            gc.collect()
            times.append((time.perf_counter() - start) * 1e3)
        return statistics.median(times)

    tracked, before_ms = len(gc.get_objects()), collect_ms()
    freeze_heap()
    flight = in_process_flight(vehicle, config)  # what a flight allocates after the freeze
    after_ms = collect_ms()
    gc.unfreeze()
    del solver, flight  # kept alive, like the daemon's, until measured
    return {
        "objects_tracked": tracked,
        "full_collection_ms": before_ms,
        "frozen_ms_after_a_10s_flight": after_ms,
    }


def in_process_flight(vehicle, config) -> object:
    """A 10 s hover flown in process, kept alive so its objects stay on the heap."""
    plant = Plant(vehicle, state=np.zeros(12), ground_z_ned_m=1.0)
    return sim_fly(vehicle, plant, config, Hover(np.zeros(3)), 10.0)


class _AsleepBeforeEachTick:
    """Perfect sensors that take idle_s of sleep to measure: the tick after each wakes as a
    real-time loop's does (`sim.runner.fly` measures right before it ticks)."""

    def __init__(self, idle_s: float):
        self.idle_s = idle_s

    def measure(self, state):
        time.sleep(self.idle_s)
        return state


class _CachesFlushedBeforeEachTick:
    """Perfect sensors that stream flush_bytes of memory through the caches to measure: the
    tick after each finds its code and data in none of them, and the stream is not timed
    (`sim.runner.fly` times the tick alone)."""

    def __init__(self, flush_bytes: int):
        self.memory = np.zeros(flush_bytes // 8)

    def measure(self, state):
        self.memory += 1.0
        return state


def largest_cache_bytes(default: int = 32 << 20) -> int:
    """The largest CPU cache Linux lists for CPU 0 (its last level), default if none is."""
    sizes = []
    for path in Path("/sys/devices/system/cpu/cpu0/cache").glob("index*/size"):
        text = path.read_text().strip()
        scale = {"K": 1 << 10, "M": 1 << 20}.get(text[-1:], 1)
        sizes.append(int(text.rstrip("KM")) * scale)
    return max(sizes, default=default)


def idle_tick_cost(idle_s: float = 0.009, seconds: float = 6.0) -> dict:
    """The same tick in process (no MAVLink, no other process), CPU time p50 / p99 in ms:
    back to back, after idle_s of sleep before each, as a 100 Hz loop idles between ticks,
    and after twice the largest cache was streamed through before each: what waking to a
    tick costs on this host, apart from the tick's own work, and whether it is the caches."""
    vehicle, config = load_vehicle("default"), ControllerConfig()
    helix = Helix([0.0, 0.0, -1.0])
    start = np.zeros(12)
    start[:3] = helix.start_ned

    def cost_ms(sensors) -> dict:
        plant = Plant(vehicle, state=start)
        cpu_ms = sim_fly(vehicle, plant, config, helix, seconds, sensors).tick_cpu_ms
        return percentile_stats(cpu_ms[len(cpu_ms) // 6 :], PERCENTILES)  # past the start

    flush_bytes = 2 * largest_cache_bytes()
    return {
        "idle_s": idle_s,
        "back_to_back_ms": cost_ms(None),
        "after_idle_ms": cost_ms(_AsleepBeforeEachTick(idle_s)),
        "flush_bytes": flush_bytes,
        "after_flush_ms": cost_ms(_CachesFlushedBeforeEachTick(flush_bytes)),
    }


def host_stalls(seconds: float) -> dict:
    """Gaps in a busy loop: time the host took the CPU away from a process that never waits."""
    gaps = []
    end = time.perf_counter() + seconds
    last = time.perf_counter()
    while last < end:
        now = time.perf_counter()
        if now - last > STALL_MS * 1e-3:
            gaps.append((now - last) * 1e3)
        last = now
    return {
        "seconds": seconds,
        "stalls_over_2ms": len(gaps),
        "max_ms": max(gaps, default=0.0),
        "stalled_share": sum(gaps) / 1e3 / seconds,
    }


STAGE_ROWS = {
    "estimate": "estimate (Kalman + delay prediction)",
    "reference": "reference window (flatness under the force estimate)",
    "control": "control (heading frame, the MPC's QP, rotor check, saturation)",
    "guard": "guard",
    "outside_tick": "outside the tick (receive, send, log)",
}


def markdown(result: dict) -> str:
    """The README's table of one run."""
    rt, gc_run = result["realtime_100hz"], result["gc"]

    def pair(stats, digits=2):
        return f"{stats['p50']:.{digits}f} / {stats['p99']:.{digits}f} ms"

    missed, ticks = rt["missed_deadlines"], rt["ticks"]
    tried = ", ".join(
        f"{r['rate_hz']:g} Hz {100 * r['deadline_share']:.2f} %"
        + ("" if r.get("outcome", "flown") == "flown" else f" ({r['outcome']}: lost)")
        for r in result["rate_search"]
    )
    checked = [r for r in result["rate_search"] if r.get("tick_check")]
    allowed = ", ".join(
        f"{r['rate_hz']:g} Hz {'flies' if _fits(r['tick_check']) else 'refused'} "
        f"({r['tick_check']['p99_ms']:.2f} ms)"
        for r in checked
    )
    rows = [
        (
            "100 Hz real time, ticks within their deadline",
            f"{100 * rt['deadline_share']:.2f} % "
            f"({missed} of {ticks} missed) in {rt['flown_s']:.0f} s",
            "≥ 99.9 %",
        ),
        ("tick lateness p50 / p99", pair(rt["tick_late_ms"]), "p99 ≤ 1 ms"),
        ("telemetry-to-setpoint latency p50 / p99", pair(rt["latency_ms"]), "p99 ≤ 2 ms"),
        (
            "the controller's work per tick (CPU time, receive to setpoint sent) p50 / p99",
            pair(rt["work_ms"]),
            "p99 ≤ 0.5 ms",
        ),
        *(
            (f"of which, p50 / p99: {title}", pair(rt["stages_ms"][stage], 3), "")
            for stage, title in STAGE_ROWS.items()
        ),
        *_idle_rows(result.get("idle_tick")),
        (
            "CPU share of one core: controller / SITL",
            f"{100 * rt['cpu_share']['controller']:.0f} % / {100 * rt['cpu_share']['sitl']:.0f} %",
            "",
        ),
        (
            f"highest rate holding 99.9 % of deadlines (tried: {tried})",
            _hz(result["max_rate_hz_holding_99_9"]),
            "≥ 250 Hz",
        ),
        (
            "`mavquad fly`'s check before take-off (the tick's CPU p99 on the raw step, at most "
            f"{100 * TICK_SHARE_MAX:.0f} % of the period)",
            allowed or "not recorded",
            "refuses what is not held",
        ),
        (
            "highest rate whose work fits its period at p99.9",
            _hz(result["max_rate_hz_work_fits_99_9"]),
            "",
        ),
        (
            f"lockstep, a {result['lockstep']['flown_s']:.0f} s flight: real-time factor",
            f"{result['lockstep']['real_time_factor']:.1f}×",
            "≥ 10×",
        ),
        (
            f"a full garbage collection, {gc_run['objects_tracked']} objects tracked: before "
            "`gc.freeze()` / after it, with a 10 s flight's objects alive",
            f"{gc_run['full_collection_ms']:.1f} ms / "
            f"{gc_run['frozen_ms_after_a_10s_flight'] * 1e3:.1f} µs",
            "",
        ),
    ]
    host = result["host"]
    lines = [
        f"(load average {host['load_average_1min']:.1f} before the runs; the busy loop was kept "
        f"off the CPU {host['busy_loop']['stalls_over_2ms']} times over 2 ms)",
        "",
        "| measure | value | target |",
        "|---|---|---|",
        *(f"| {measure} | {value} | {target} |" for measure, value, target in rows),
    ]
    return "\n".join(lines)


def _idle_rows(idle: dict | None) -> list[tuple[str, str, str]]:
    """The in-process tick back to back, after idling and after the caches were flushed (no
    row for runs older than the in-process timing; no flush figure for runs older than it)."""
    if idle is None:
        return []

    def pair(key: str) -> str:
        return f"{idle[key]['p50']:.2f} / {idle[key]['p99']:.2f} ms"

    measure = (
        "the same tick in process, CPU p50 / p99: back to back / after "
        f"{idle['idle_s'] * 1e3:.0f} ms asleep before each (as at 100 Hz)"
    )
    values = [pair("back_to_back_ms"), pair("after_idle_ms")]
    if "after_flush_ms" in idle:
        measure += (
            f" / after {idle['flush_bytes'] >> 20} MiB streamed through the caches before each"
        )
        values.append(pair("after_flush_ms"))
    return [(measure, "; ".join(values), "")]


def _fits(check: dict) -> bool:
    """The verdict the flight was checked with (summary.json's tick_check); a record from
    before the verdict was kept is judged by today's `rate_check.TickCost.fits`."""
    if "fits" in check:
        return check["fits"]
    return TickCost(**check).fits


def _hz(rate):
    return "none" if rate is None else f"{rate:g} Hz"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--quick", action="store_true", help="short runs, for a fast check")
    parser.add_argument("--seconds", type=float, default=60.0, help="the 100 Hz flight, s")
    parser.add_argument(
        "--rates", default="100,150,200,250,300,400,500", help="loop rates to try, Hz"
    )
    parser.add_argument("--rate-seconds", type=float, default=15.0, help="each rate's flight")
    parser.add_argument("--lockstep-seconds", type=float, default=20.0)
    parser.add_argument("--markdown", action="store_true", help="print the README's table")
    parser.add_argument("--from-json", help="the table of a --json run; run nothing")
    args = parser.parse_args()
    if args.from_json:
        print(markdown(json.loads(Path(args.from_json).read_text())))
        return 0
    if not (ROOT / "sitl" / "cli.py").exists():
        print("bench_loop: sitl/cli.py does not exist yet: no mavquad-sitl to fly against")
        return 1
    if args.quick:
        args.seconds, args.rate_seconds, args.rates = 10.0, 8.0, "100,200,300"
    result = {
        "host": {"cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0]},
        "trajectory": TRAJECTORY,
    }
    result["host"]["busy_loop"] = host_stalls(2.0 if args.quick else 5.0)
    result["gc"] = gc_pause()
    result["idle_tick"] = idle_tick_cost()
    result["realtime_100hz"] = fly(100.0, args.seconds)
    searched = [fly(float(rate), args.rate_seconds) for rate in args.rates.split(",")]
    held = [
        r["rate_hz"]
        for r in searched
        if r["outcome"] == "flown" and r["deadline_share"] >= DEADLINE_SHARE
    ]
    fits = [r["rate_hz"] for r in searched if r["compute_fits"]]
    result["rate_search"] = searched
    result["max_rate_hz_holding_99_9"] = max(held, default=None)
    result["max_rate_hz_work_fits_99_9"] = max(fits, default=None)
    result["lockstep"] = fly(100.0, args.lockstep_seconds, lockstep=True)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    if args.markdown:
        print(markdown(result))
        return 0
    rt = result["realtime_100hz"]
    print(
        f"100 Hz real time, {rt['flown_s']:.0f} s: {100 * rt['deadline_share']:.2f} % on time, "
        f"tick late p99 {rt['tick_late_ms']['p99']:.2f} ms, latency p50 "
        f"{rt['latency_ms']['p50']:.2f} / p99 {rt['latency_ms']['p99']:.2f} ms, CPU "
        f"controller {100 * rt['cpu_share']['controller']:.0f} %, "
        f"SITL {100 * rt['cpu_share']['sitl']:.0f} %"
    )
    for r in searched:
        print(
            f"{r['rate_hz']:g} Hz: {100 * r['deadline_share']:.2f} % on time, tick work p99.9 "
            f"{r['work_ms']['p99.9']:.2f} ms"
        )
    print(f"highest rate holding 99.9 %: {result['max_rate_hz_holding_99_9']}")
    print(f"highest rate whose tick work fits 99.9 %: {result['max_rate_hz_work_fits_99_9']}")
    print(f"lockstep: real-time factor {result['lockstep']['real_time_factor']:.2f}")
    stalls = result["host"]["busy_loop"]
    print(
        f"host: busy loop stalled {stalls['stalls_over_2ms']} times, max {stalls['max_ms']:.0f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
