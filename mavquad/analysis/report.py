"""`mavquad report` and `mavquad plot`: metrics and figures from a flight log folder."""

from __future__ import annotations

import json
from pathlib import Path

from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.metrics import flight_metrics
from mavquad.analysis.plots import plot_flight


def _logs(log_dir: Path) -> dict:
    """Every flight CSV in a log folder, by file stem."""
    if not log_dir.is_dir():
        raise ValueError(f"{log_dir}: not a folder")
    logs = {p.stem: read_csv(p) for p in sorted(log_dir.glob("*.csv"))}
    if not logs:
        raise ValueError(f"{log_dir}: no flight CSV in it")
    return logs


def report(log_dir: Path, logs: dict | None = None) -> dict:
    """Metrics of each flight CSV in log_dir (or of logs already read from them, by file stem);
    also written to log_dir/metrics.json."""
    logs = _logs(log_dir) if logs is None else logs
    metrics = {name: flight_metrics(log) for name, log in logs.items()}
    (log_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def plot(log_dir: Path) -> list[Path]:
    """Paper-style figures of the flights in log_dir, written beside them."""
    return plot_flight(_logs(log_dir), log_dir, title=log_dir.name)
