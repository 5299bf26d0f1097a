"""Paper-style PNG figures of flight logs: 3-D path, position, attitude and control inputs.

Logs are mappings of equal-length numpy columns (NED positions, radians, normalised motor
commands). Several logs can be overlaid by passing ``{controller_name: log}``; the
reference is drawn once, black dashed, from the first log that has it. Missing columns
are skipped, and a figure with nothing to show is not written.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

Log = Mapping[str, np.ndarray]
Logs = dict[str, Log]

DPI = 110
ROW_HEIGHT_IN = 1.9
INPUT_ROW_HEIGHT_IN = 1.3
FIG_WIDTH_IN = 8.0
REF_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.0}

# (column, reference column, y label, scale applied to both columns)
POSITION_ROWS = (
    ("x", "x_ref", "x (m, north)", 1.0),
    ("y", "y_ref", "y (m, east)", 1.0),
    ("z", "z_ref", "altitude (m, up)", -1.0),
)
ATTITUDE_ROWS = (
    ("roll", None, "roll (deg)", np.degrees(1.0)),
    ("pitch", None, "pitch (deg)", np.degrees(1.0)),
    ("yaw", "yaw_ref", "yaw (deg)", np.degrees(1.0)),
)
OPENLOOP_POSITION_ROWS = (
    ("x", None, "x (north)", 1.0),
    ("y", None, "y (east)", 1.0),
    ("z", None, "altitude (up)", -1.0),
)
INPUT_ROWS = (
    ("m1", None, "m1 (0..1)", 1.0),
    ("m2", None, "m2 (0..1)", 1.0),
    ("m3", None, "m3 (0..1)", 1.0),
    ("m4", None, "m4 (0..1)", 1.0),
    ("thrust_n", None, "thrust (N)", 1.0),
    ("tau_x", None, "tau_x (N·m)", 1.0),
    ("tau_y", None, "tau_y (N·m)", 1.0),
    ("tau_z", None, "tau_z (N·m)", 1.0),
)


def _as_logs(log_or_logs: Log | Mapping[str, Log]) -> Logs:
    """Normalise one log or a {name: log} mapping to a {name: log} dict."""
    if all(isinstance(v, Mapping) for v in log_or_logs.values()):
        return dict(log_or_logs)
    return {"measured": log_or_logs}


def _save(fig: plt.Figure, path: Path) -> Path:
    """Write a figure to PNG and close it so repeated plotting does not grow memory."""
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _first_with(logs: Logs, *names: str) -> Log | None:
    """First log holding all named columns (used to draw a shared reference once)."""
    return next((log for log in logs.values() if all(n in log for n in names)), None)


def _plot_row(ax: plt.Axes, logs: Logs, row: tuple) -> None:
    """Draw one time-series row: each log's column plus the reference, if any."""
    col, ref_col, label, scale = row
    for i, (name, log) in enumerate(logs.items()):
        if col in log:
            ax.plot(log["t"], scale * np.asarray(log[col]), color=f"C{i}", label=name)
    ref_log = _first_with(logs, "t", ref_col) if ref_col else None
    if ref_log is not None:
        ax.plot(ref_log["t"], scale * np.asarray(ref_log[ref_col]), label="reference", **REF_STYLE)
    ax.set_ylabel(label)
    ax.grid(True, alpha=0.3)


def _legend_once(axes: np.ndarray) -> None:
    """Put a single legend on the first axis showing more than one labelled line."""
    ax = next((a for a in axes if len(a.get_legend_handles_labels()[1]) > 1), None)
    if ax is not None:
        ax.legend(loc="upper right", fontsize="small")


def _time_figure(
    logs: Logs, rows: tuple, title: str | None, path: Path, row_height_in: float = ROW_HEIGHT_IN
) -> Path | None:
    """Stacked time-series figure of the rows any log has data for; None if there are none."""
    rows = tuple(r for r in rows if any(r[0] in log for log in logs.values()))
    if not rows:
        return None
    fig, axes = plt.subplots(
        len(rows), 1, sharex=True, squeeze=False, figsize=(FIG_WIDTH_IN, row_height_in * len(rows))
    )
    for ax, row in zip(axes[:, 0], rows, strict=True):
        _plot_row(ax, logs, row)
    _legend_once(axes[:, 0])
    axes[-1, 0].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _path3d_figure(logs: Logs, title: str | None, path: Path) -> Path | None:
    """3-D trajectory (north, east, altitude up) with the dashed reference path."""
    if _first_with(logs, "x", "y", "z") is None:
        return None
    fig = plt.figure(figsize=(7.0, 6.0))
    ax = fig.add_subplot(projection="3d")
    for i, (name, log) in enumerate(logs.items()):
        if all(c in log for c in ("x", "y", "z")):
            ax.plot(log["x"], log["y"], -np.asarray(log["z"]), color=f"C{i}", label=name)
    ref = _first_with(logs, "x_ref", "y_ref", "z_ref")
    if ref is not None:
        ref_alt = -np.asarray(ref["z_ref"])
        # The final setpoint is marked so a constant (single-point) reference stays visible.
        ax.plot(ref["x_ref"], ref["y_ref"], ref_alt, label="reference", **REF_STYLE)
        ax.scatter(ref["x_ref"][-1], ref["y_ref"][-1], ref_alt[-1], color="black", marker="x")
    ax.set_xlabel("x (m, north)")
    ax.set_ylabel("y (m, east)")
    ax.set_zlabel("altitude (m, up)")
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_flight(
    log_or_logs: Log | Mapping[str, Log], out_dir: str | Path, title: str | None = None
) -> list[Path]:
    """Write path3d.png, position.png, attitude.png and inputs.png; return the paths written.

    Pass one log, or {controller_name: log} to overlay controllers with a legend.
    """
    logs = _as_logs(log_or_logs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [
        _path3d_figure(logs, title, out / "path3d.png"),
        _time_figure(logs, POSITION_ROWS, title, out / "position.png"),
        _time_figure(logs, ATTITUDE_ROWS, title, out / "attitude.png"),
        _time_figure(logs, INPUT_ROWS, title, out / "inputs.png", INPUT_ROW_HEIGHT_IN),
    ]
    return [p for p in written if p is not None]


def _group_axis(ax: plt.Axes, log: Log, rows: tuple, ylabel: str) -> None:
    """Draw several columns of one log on a shared axis, each labelled by its row label."""
    for col, _, label, scale in rows:
        if col in log:
            ax.plot(log["t"], scale * np.asarray(log[col]), label=label)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def plot_openloop(log: Log, out_dir: str | Path) -> Path:
    """Write openloop.png: positions and angles of an uncontrolled run diverging over time."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig, (ax_pos, ax_att) = plt.subplots(2, 1, sharex=True, figsize=(FIG_WIDTH_IN, 6.0))
    _group_axis(ax_pos, log, OPENLOOP_POSITION_ROWS, "position (m; altitude up)")
    _group_axis(ax_att, log, ATTITUDE_ROWS, "angle (deg)")
    ax_pos.set_title("open loop")
    ax_att.set_xlabel("time (s)")
    fig.tight_layout()
    return _save(fig, out / "openloop.png")
