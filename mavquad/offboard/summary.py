"""After `mavquad fly`: summary.json (loop, latency, tracking, step) and the lines printed."""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path

from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.metrics import flight_metrics, percentile_stats
from mavquad.analysis.report import report
from mavquad.offboard.rate_check import TICK_SHARE_MAX

LOOP_PERCENTILES = (50, 99, 99.9)  # of tick lateness, work and latency in summary.json


def _finite_or_none(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


def _tick_check(cost) -> dict | None:
    """The tick timed before take-off and the verdict flown on (the share it was judged
    against with it: a later threshold must not re-judge an old flight); None in lockstep."""
    if cost is None:
        return None
    return {**asdict(cost), "fits": cost.fits, "tick_share_max": TICK_SHARE_MAX}


def _settings(config) -> dict:
    """The flight's controller settings (ControllerConfig), as JSON takes them: an unbounded
    solve time limit (lockstep) as "inf"."""
    settings = asdict(config)
    if settings["solve_time_limit_s"] == math.inf:
        settings["solve_time_limit_s"] = "inf"
    return settings


def summarize(flight, log_dir: Path) -> str:
    """Write metrics.json and summary.json of a flown flight; return a few lines about it."""
    loop, options = flight.loop, flight.options
    log = read_csv(log_dir / "flight.csv")
    ground_z_ned = float(flight.home[2])  # the ground under the plan's origin (the landing's)
    metrics = report(log_dir, {"flight": log}, ground_z_ned)["flight"]
    stats = loop.stats
    wall_s = (stats.ended_s or time.monotonic()) - stats.started_s
    flown_s = float(log["t"][-1]) + loop.period_s
    summary = {
        "trajectory": options.trajectory,
        "controller": loop.config.controller,
        "output": flight.output_name,
        "autopilot": flight.autopilot.name,
        "lockstep": options.lockstep,
        "rate_hz": loop.config.rate_hz,
        # real time: the period the loop ticked at by the end, locked to the vehicle's samples
        "tick_period_ms": None if options.lockstep else loop.tick_period_s * 1e3,
        "controller_settings": _settings(loop.config),
        # the tick timed before take-off (`mavquad.offboard.rate_check`; None in lockstep)
        "tick_check": _tick_check(flight.tick_cost),
        **asdict(stats),
        "deadline_share": stats.on_time_share,
        "flown_s": flown_s,
        "wall_s": wall_s,
        "real_time_factor": flown_s / wall_s if wall_s > 0 else None,
        "tick_late_ms": percentile_stats(log["tick_late_ms"], LOOP_PERCENTILES),
        "work_ms": percentile_stats(log["work_ms"], LOOP_PERCENTILES),
        "latency_ms": percentile_stats(log["latency_ms"], LOOP_PERCENTILES),  # NaN: no sample
        "solve_ms": metrics["solve_ms"],
        "link": flight.link.stats.as_dict(),
        "signed": flight.link.signing,
        "delay": _delay_summary(flight),
        "retakes_s": flight.retakes_s,
        # the vehicle's hover thrust over its file's, learned in flight (None: not learned)
        "hover_thrust_scale": _finite_or_none(loop.learned_scale),
        "outcome": flight.outcome,  # flown, interrupted, guard, error
        "outcome_reason": flight.outcome_reason,
        "ended_at_s": flight.ended_at_s,  # flight time of the interruption, trip or error
        "started": "in the air" if flight.airborne else "on the ground",
        "end": options.end,  # land or hold, as asked
        "landed_by": flight.landed_by,  # autopilot, mavquad, or None (still flying, or not)
        "handback": flight.handback,  # the hand-back ladder's steps
        "states": flight.states.transitions,  # (s since start, state) per transition
        "phases": _phases(flight.mission, flight.ended_at_s),
        "ground_z_ned": ground_z_ned,  # references below it are left out of the errors
    }
    lines = [
        f"flew {options.trajectory} with {loop.config.controller} over {flight.output_name} "
        f"({flight.autopilot.name}, {loop.config.rate_hz:g} Hz"
        f"{', lockstep' if options.lockstep else ''}): {flown_s:.1f} s in {wall_s:.1f} s, "
        f"{stats.ticks} ticks, {stats.missed_deadlines} missed deadlines "
        f"({100 * summary['deadline_share']:.1f} % on time), tick late p99 "
        f"{_fmt(summary['tick_late_ms']['p99'], 'ms')}",
        f"tracking RMSE {metrics['rmse_m']:.3f} m (x {metrics['rmse_axis_m']['x']:.3f}, "
        f"y {metrics['rmse_axis_m']['y']:.3f}, z {metrics['rmse_axis_m']['z']:.3f}), "
        f"max error {metrics['max_error_m']:.3f} m, max tilt {metrics['max_tilt_deg']:.1f} deg",
    ]
    if flight.outcome != "flown":
        lines.insert(
            0,
            f"not flown to the end: {flight.outcome} at {flight.ended_at_s or 0:.1f} s"
            f" ({flight.outcome_reason})",
        )
    summary["pattern"] = _pattern_metrics(log, summary["phases"].get("pattern"))
    pattern = summary["pattern"]
    lines.append(
        f"{options.trajectory} alone (take-off and landing left out): RMSE "
        f"{_fmt_mm(pattern['rmse_m'])}, max error {_fmt_mm(pattern['max_error_m'])}"
    )
    if "step" in [segment.name for segment in flight.mission.segments]:
        summary["step"] = _step_metrics(log, flight.mission.span_s("step"))
        for axis, m in summary["step"].items():
            lines.append(
                f"step {axis}: rise {_fmt(m['rise_s'], 's')}, settle {_fmt(m['settle_s'], 's')}, "
                f"overshoot {_fmt(m['overshoot_pct'], '%')}"
            )
    solve, latency = metrics["solve_ms"], summary["latency_ms"]
    lines.append(
        f"solve p50 {_fmt(solve['p50'], 'ms')}, p99 {_fmt(solve['p99'], 'ms')}; telemetry to "
        f"setpoint p50 {_fmt(latency['p50'], 'ms')}, p99 {_fmt(latency['p99'], 'ms')}"
    )
    delay = summary["delay"]
    lines.append(
        f"link round trip {_fmt(delay['round_trip_ms'], 'ms')} ({delay['source']}), "
        f"compensated {delay['compensated_ticks']} ticks"
    )
    if stats.stale_episodes:
        lines.append(
            f"telemetry lost {stats.stale_episodes} time(s): {stats.safe_ticks} safe ticks, "
            f"{len(flight.retakes_s)} take-over(s) after a failsafe"
        )
    (log_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    lines.append(f"logs: {log_dir}/ flight.csv, flight.tlog, metrics.json, summary.json")
    return "\n".join(lines)


def _delay_summary(flight) -> dict:
    """The measured link delay and the one compensated (ms, ticks), and where it came from."""
    round_trip_s, loop = flight.telemetry.round_trip_s, flight.loop
    if flight.options.telemetry_delay_ms is not None:
        source = "override"
    else:
        source = "timesync" if round_trip_s is not None else "none"
    return {
        "source": source,
        "round_trip_ms": None if round_trip_s is None else round_trip_s * 1e3,
        "one_way_ms": None if round_trip_s is None else round_trip_s * 1e3 / 2,
        "compensated_ms": loop.delay_s * 1e3,
        "compensated_at_start_ms": None if loop.start_delay_s is None else loop.start_delay_s * 1e3,
        "compensated_ticks": loop.delay_ticks,
        "samples_dropped": loop.estimator.dropped,  # older than one already fused
    }


def _part(log, span_s: tuple[float, float]) -> dict:
    """The rows of log with start <= t < end."""
    start_s, end_s = span_s
    inside = (log["t"] >= start_s) & (log["t"] < end_s)
    return {k: v[inside] for k, v in log.items()}


def _step_metrics(log, span_s: tuple[float, float]) -> dict:
    """Step response per axis over one span of the flight."""
    return flight_metrics(_part(log, span_s), step_axes=("x", "y", "z"))["step"]


def _phases(mission, ended_at_s: float | None) -> dict:
    """Flight-time spans (s) of the lead-in (take-off and its settle, or the hold of a
    take-over in the air), pattern and landing (absent with --end hold) as planned, each cut
    at the end (interruption, trip, error) if the flight ended early; a phase never reached is
    absent."""
    first = mission.segments[0].name  # takeoff or takeover
    lead_in = {first: mission.span_s(first)}
    if first == "takeoff":
        lead_in["settle"] = mission.span_s("settle")
    pattern_start = max(end for _, end in lead_in.values())
    try:
        landing = mission.span_s("landing")
    except KeyError:  # --end hold: the pattern runs to the plan's end
        landing = None
    spans = {
        **lead_in,
        "pattern": (pattern_start, landing[0] if landing else mission.duration_s),
        **({"landing": landing} if landing else {}),
    }
    if ended_at_s is None:
        return {name: list(span) for name, span in spans.items()}
    return {
        name: [start, min(end, ended_at_s)]
        for name, (start, end) in spans.items()
        if start < ended_at_s
    }


def _pattern_metrics(log, span_s) -> dict:
    """Tracking over the flown pattern alone: from the end of the take-off to the start of the
    landing (or the flight's early end). The landing's reference ends below the ground and the
    vehicle stops on it, and how long it sits there before the disarm depends on the vehicle's
    land detector, not on control."""
    keys = ("rmse_m", "rmse_axis_m", "max_error_m", "max_tilt_deg")
    part = None if span_s is None else _part(log, span_s)
    if part is None or not len(part["t"]):
        return {"span_s": span_s, **dict.fromkeys(keys)}
    metrics = flight_metrics(part)
    return {"span_s": list(span_s), **{key: metrics[key] for key in keys}}


def _fmt(value, unit: str) -> str:
    return "n/a" if value is None else f"{value:.2f} {unit}"


def _fmt_mm(value_m: float | None) -> str:
    return "n/a" if value_m is None else f"{value_m * 1e3:.1f} mm"
