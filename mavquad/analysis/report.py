"""`mavquad report` and `mavquad plot`: metrics, a readable table and figures of a log folder.

A folder holds flight CSVs (`mavquad fly`, the experiments) or, failing those, .tlog files
(ours or any autopilot's, rebuilt by `mavquad.analysis.tlog`).  Its summary.json, written by
`mavquad fly`, adds the lines fly printed, the plots' title and the flight's phases; every
field of it is optional, so older or partial summaries still report.
"""

from __future__ import annotations

import json
from pathlib import Path

from mavquad.analysis.flightlog import Phase, read_csv
from mavquad.analysis.metrics import flight_metrics
from mavquad.analysis.tlog import read_tlog


def read_flights(log_dir: Path) -> dict:
    """Every flight in a log folder, by file stem: its CSVs, else its .tlog files."""
    if not log_dir.is_dir():
        raise ValueError(f"{log_dir}: not a folder")
    logs = {p.stem: read_csv(p) for p in sorted(log_dir.glob("*.csv"))}
    if not logs:
        logs = {p.stem: read_tlog(p) for p in sorted(log_dir.glob("*.tlog"))}
    if not logs:
        raise ValueError(f"{log_dir}: no flight CSV or .tlog in it: give a folder `fly` wrote")
    return logs


def report(log_dir: Path, logs: dict | None = None, ground_z_ned: float | None = None) -> dict:
    """Metrics of each flight in log_dir (or of logs already read from them, by file stem);
    also written to log_dir/metrics.json.  The ticks whose reference lies below the ground
    (ground_z_ned, else summary.json's) are left out of the tracking errors."""
    logs = read_flights(log_dir) if logs is None else logs
    if ground_z_ned is None:
        ground_z_ned = read_summary(log_dir).get("ground_z_ned")
    metrics = {name: flight_metrics(log, ground_z_ned=ground_z_ned) for name, log in logs.items()}
    (log_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def read_summary(log_dir: Path) -> dict:
    """log_dir/summary.json, or {} if there is none or it is not JSON."""
    try:
        return json.loads((log_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


def report_text(log_dir: Path, metrics: dict) -> str:
    """What a pilot reads: the flight's lines (from summary.json) and a table of the metrics."""
    summary = read_summary(log_dir)
    lines = [f"{log_dir}: {title(summary) or 'no summary.json: metrics of the logs only'}"]
    lines += flight_lines(summary)
    untracked = [name for name, m in metrics.items() if m.get("rmse_m") is None]
    if untracked:
        lines.append(f"no position reference in {', '.join(untracked)}: no tracking error")
    return "\n".join([*lines, "", metrics_table(metrics)])


def title(summary: dict) -> str | None:
    """'helix with MPC over rates (px4)', from as much of summary.json as there is."""
    if "trajectory" not in summary:
        return None
    text = summary["trajectory"]
    if "controller" in summary:
        text += f" with {summary['controller'].upper()}"
    if "output" in summary:
        text += f" over {summary['output']}"
    if "autopilot" in summary:
        text += f" ({summary['autopilot']})"
    return text


def flight_lines(summary: dict) -> list[str]:
    """The lines `mavquad fly` printed after the flight, rebuilt from its summary.json."""
    lines = []
    if "flown_s" in summary and "wall_s" in summary:
        lines.append(
            f"flew {summary['flown_s']:.1f} s in {summary['wall_s']:.1f} s at "
            f"{summary.get('rate_hz', float('nan')):g} Hz"
            f"{', lockstep' if summary.get('lockstep') else ''}"
            f": {summary.get('ticks', '?')} ticks, {summary.get('missed_deadlines', '?')} missed "
            f"deadlines ({_pct(summary.get('deadline_share'))} on time), tick late p99 "
            f"{_ms(summary.get('tick_late_ms', {}).get('p99'))}"
        )
    pattern = summary.get("pattern", {})
    if pattern:
        lines.append(
            f"{summary.get('trajectory', 'pattern')} alone (take-off and landing left out): RMSE "
            f"{_mm(pattern.get('rmse_m'))}, max error {_mm(pattern.get('max_error_m'))}"
        )
    for axis, step in summary.get("step", {}).items():
        lines.append(
            f"step {axis}: rise {_unit(step.get('rise_s'), 's')}, settle "
            f"{_unit(step.get('settle_s'), 's')}, overshoot {_unit(step.get('overshoot_pct'), '%')}"
        )
    if "latency_ms" in summary:
        latency = summary["latency_ms"]
        lines.append(
            f"telemetry to setpoint p50 {_ms(latency.get('p50'))}, p99 {_ms(latency.get('p99'))}"
        )
    delay = summary.get("delay", {})
    if delay:
        lines.append(
            f"link round trip {_ms(delay.get('round_trip_ms'))} ({delay.get('source', '?')}), "
            f"compensated {delay.get('compensated_ticks', '?')} ticks"
        )
    if summary.get("stale_episodes"):
        lines.append(
            f"telemetry lost {summary['stale_episodes']} time(s): {summary.get('safe_ticks', '?')} "
            f"safe ticks, {len(summary.get('retakes_s', []))} take-over(s) after a failsafe"
        )
    return lines


# (label, how to get the value from one flight's metrics, how to show it)
ROWS = (
    ("duration", lambda m: m.get("duration_s"), lambda v: _unit(v, "s", 1)),
    ("tracking RMSE", lambda m: m.get("rmse_m"), lambda v: _mm(v)),
    ("  north (x)", lambda m: m.get("rmse_axis_m", {}).get("x"), lambda v: _mm(v)),
    ("  east (y)", lambda m: m.get("rmse_axis_m", {}).get("y"), lambda v: _mm(v)),
    ("  down (z)", lambda m: m.get("rmse_axis_m", {}).get("z"), lambda v: _mm(v)),
    ("max error", lambda m: m.get("max_error_m"), lambda v: _mm(v)),
    ("max tilt", lambda m: m.get("max_tilt_deg"), lambda v: _unit(v, "deg", 1)),
    ("solve p50", lambda m: m.get("solve_ms", {}).get("p50"), lambda v: _ms(v)),
    ("solve p99", lambda m: m.get("solve_ms", {}).get("p99"), lambda v: _ms(v)),
    ("solve max", lambda m: m.get("solve_ms", {}).get("max"), lambda v: _ms(v)),
    ("saturated ticks", lambda m: m.get("motor_saturation_ticks"), lambda v: _count(v)),
    ("fallback ticks", lambda m: m.get("fallback_ticks"), lambda v: _count(v)),
    ("control energy", lambda m: m.get("control_energy"), lambda v: _unit(v, "s", 2)),
)


def metrics_table(metrics: dict) -> str:
    """Flights as columns, metrics as rows, values rounded to what they mean; n/a if absent."""
    header = ["", *metrics]
    body = [[label, *(show(get(m)) for m in metrics.values())] for label, get, show in ROWS]
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]
    return "\n".join(
        "  ".join(
            cell.ljust(w) if i == 0 else cell.rjust(w)
            for i, (cell, w) in enumerate(zip(row, widths, strict=True))
        ).rstrip()
        for row in [header, *body]
    )


def phases(summary: dict, end_s: float) -> list[Phase]:
    """The flight's phases: summary.json "phases" ({name: [start_s, end_s]}) if there, else
    take-off, the pattern and landing around its "pattern" span; [] without either."""
    spans = summary.get("phases")
    if isinstance(spans, dict):
        return [Phase(name, float(a), float(b)) for name, (a, b) in spans.items()]
    span = summary.get("pattern", {}).get("span_s")
    if not span:
        return []
    start_s, stop_s = map(float, span)
    return [
        Phase("take-off", 0.0, start_s),
        Phase(summary.get("trajectory", "pattern"), start_s, stop_s),
        Phase("landing", stop_s, end_s),
    ]


def plot(log_dir: Path) -> list[Path]:
    """Paper-style figures of the flights in log_dir, written beside them."""
    from mavquad.analysis.plots import plot_flight  # matplotlib: 0.5 s, only when plotting

    logs = read_flights(log_dir)
    summary = read_summary(log_dir)
    end_s = max((float(log["t"][-1]) for log in logs.values() if len(log["t"])), default=0.0)
    return plot_flight(
        logs,
        log_dir,
        title(summary) or log_dir.name,
        phases(summary, end_s),
        summary.get("ground_z_ned"),
    )


def _unit(value, unit: str, decimals: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{decimals}f} {unit}"


def _mm(value_m) -> str:
    return "n/a" if value_m is None else f"{value_m * 1e3:.1f} mm"


def _ms(value) -> str:
    return _unit(value, "ms")


def _pct(share) -> str:
    return "n/a" if share is None else f"{100 * share:.1f} %"


def _count(value) -> str:
    return "n/a" if value is None else str(value)
