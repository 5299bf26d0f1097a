"""Paper-style PNG figures of flight logs: 3-D path, position and tracking error, attitude,
control inputs.

Logs are mappings of equal-length numpy columns (NED positions, radians, normalised motor
commands). Several logs can be overlaid by passing ``{controller_name: log}``: each keeps its
colour, the first is drawn widest and the later ones on top, narrower, so coinciding lines all
show; the reference is drawn once, thin black dashed over them, from the first log that has
it.
The tracking error (mm) shows what the position rows cannot when the lines coincide. Phases
(take-off, pattern, landing, ...) are shaded; ticks flagged `safe` (telemetry lost: the safe
command) or `guard` are marked in red. Missing columns are skipped, and a figure with nothing
to show is not written.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from mavquad.analysis.flightlog import Phase, reference_below_ground
from mavquad.core.frames import tilt_rad
from mavquad.core.vehicle import GRAVITY_MPS2
from mavquad.planning.flatness import attitude_and_thrust

Log = Mapping[str, np.ndarray]
Logs = dict[str, Log]

DPI = 110
ROW_HEIGHT_IN = 1.9
INPUT_ROW_HEIGHT_IN = 1.3
FIG_WIDTH_IN = 8.0
# the reference is drawn thin and dashed over the (wider) flight lines, so both always show
REF_STYLE = {"color": "0.1", "linestyle": (0, (4, 3)), "linewidth": 0.9, "zorder": 10}
OTHER_REF_DASHES = ((0, (1, 1.5)), (0, (6, 2, 1, 2)))  # of a second, third reference
WIDEST_LINE, NARROWEST_LINE = 3.6, 1.2  # pt: an overlay's first log and its last
UNDER_ALPHA = 0.55  # of every overlaid log but the last, so the ones beneath show through
PHASE_COLORS = ("0.93", "0.85")  # alternating shades of successive phases
# a position reference whose flat attitude tilts beyond this jumps (a step): it has none to draw
FLAT_TILT_MAX_DEG = 80.0
FLAG_SPANS = {  # column: label
    "safe": "safe command (telemetry lost)",
    "guard": "guard trip",
    "below_ground": "reference below the ground (left out of the errors)",
}


# (column, reference column, y label, scale applied to both columns)
POSITION_ROWS = (
    ("x", "x_ref", "x (m, north)", 1.0),
    ("y", "y_ref", "y (m, east)", 1.0),
    ("z", "z_ref", "altitude (m, up)", -1.0),
)
ERROR_ROWS = (  # position minus reference, mm (altitude up, as the rows above)
    ("error_x", None, "error x (mm)", 1e3),
    ("error_y", None, "error y (mm)", 1e3),
    ("error_up", None, "error alt. (mm)", 1e3),
    ("error_norm", None, "|error| (mm)", 1e3),
)
ATTITUDE_ROWS = (
    ("roll", "roll_ref", "roll (deg)", np.degrees(1.0)),
    ("pitch", "pitch_ref", "pitch (deg)", np.degrees(1.0)),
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


def with_errors(log: Log, ground_z_ned: float | None = None) -> Log:
    """log plus error_x, error_y, error_up, error_norm (m) where it has a position reference,
    left out (NaN) where the reference lies below the ground at ground_z_ned, those ticks
    flagged in below_ground (`reference_below_ground`, as the metrics leave them out)."""
    if not all(c in log for c in ("x", "y", "z", "x_ref", "y_ref", "z_ref")):
        return log
    error = np.column_stack([np.asarray(log[a]) - np.asarray(log[f"{a}_ref"]) for a in "xyz"])
    error[:, 2] *= -1.0  # up, as the altitude row
    below = reference_below_ground(log, ground_z_ned)
    error[below] = np.nan
    norm = np.linalg.norm(error, axis=1)
    return {
        **log,
        "error_x": error[:, 0],
        "error_y": error[:, 1],
        "error_up": error[:, 2],
        "error_norm": norm,
        "below_ground": below.astype(float),
    }


def with_tilt_reference(log: Log) -> Log:
    """log plus roll_ref and pitch_ref where it has a position reference but not them: the
    attitude that points the thrust along m (g - a_ref), a_ref differentiated from it; none
    for a reference that jumps (its flat attitude would tilt beyond FLAT_TILT_MAX_DEG)."""
    if "roll_ref" in log or not all(c in log for c in ("t", "x_ref", "y_ref", "z_ref")):
        return log
    t = np.asarray(log["t"], dtype=float)
    if t.size < 3 or np.any(np.diff(t) <= 0):
        return log
    position = np.column_stack([np.asarray(log[f"{a}_ref"], dtype=float) for a in "xyz"])
    acceleration = np.gradient(np.gradient(position, t, axis=0), t, axis=0)
    yaw = np.asarray(log.get("yaw_ref", np.zeros_like(t)), dtype=float)
    euler, _ = attitude_and_thrust(np.array([0.0, 0.0, GRAVITY_MPS2]) - acceleration, yaw)
    cos_tilt = np.cos(euler[:, 0]) * np.cos(euler[:, 1])
    if np.any(cos_tilt < np.cos(np.radians(FLAT_TILT_MAX_DEG))):
        return log
    return {**log, "roll_ref": euler[:, 0], "pitch_ref": euler[:, 1]}


def _save(fig: plt.Figure, path: Path) -> Path:
    """Write a figure to PNG and close it so repeated plotting does not grow memory."""
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _first_with(logs: Logs, *names: str) -> Log | None:
    """First log holding all named columns (used to draw a shared reference once)."""
    return next((log for log in logs.values() if all(n in log for n in names)), None)


def _line_style(i: int, count: int) -> dict:
    """Log i of count: widest and see-through first, narrowest and opaque last, so a later line
    on top of an earlier one leaves it visible on both sides."""
    if count == 1:
        return {"color": "C0", "linewidth": 1.6}
    width = WIDEST_LINE - (WIDEST_LINE - NARROWEST_LINE) * i / (count - 1)
    return {"color": f"C{i}", "linewidth": width, "alpha": 1.0 if i == count - 1 else UNDER_ALPHA}


def _references(logs: Logs, *columns: str) -> list[tuple[str, Log, dict]]:
    """(label, log, style) for each different reference among the logs holding columns:
    "reference" for the first, "reference (name)" dotted for one that differs from those
    before it."""
    drawn: list[tuple[str, Log, dict]] = []
    for name, log in logs.items():
        if not all(c in log for c in columns):
            continue
        if any(_same(log, other, columns) for _, other, _ in drawn):
            continue
        if not drawn:
            drawn.append(("reference", log, REF_STYLE))
        else:
            dashes = OTHER_REF_DASHES[(len(drawn) - 1) % len(OTHER_REF_DASHES)]
            drawn.append((f"reference ({name})", log, {**REF_STYLE, "linestyle": dashes}))
    return drawn


def _same(a: Log, b: Log, columns) -> bool:
    return all(
        np.shape(a[c]) == np.shape(b[c]) and np.allclose(a[c], b[c], equal_nan=True)
        for c in columns
    )


def _plot_row(ax: plt.Axes, logs: Logs, row: tuple) -> None:
    """Draw one time-series row: each log's column over the reference, if any."""
    col, ref_col, label, scale = row
    for i, (name, log) in enumerate(logs.items()):
        if col in log:
            style = _line_style(i, len(logs))
            ax.plot(log["t"], scale * np.asarray(log[col]), label=name, zorder=2 + i, **style)
    for ref_label, ref_log, ref_style in _references(logs, "t", ref_col) if ref_col else []:
        ax.plot(ref_log["t"], scale * np.asarray(ref_log[ref_col]), label=ref_label, **ref_style)
    ax.set_ylabel(label)
    ax.grid(True, alpha=0.3)


def _flag_spans(log: Log) -> list[Phase]:
    """Runs of ticks with a FLAG_SPANS column set, as phases named by their label."""
    spans = []
    t = np.asarray(log.get("t", []), dtype=float)
    for column, label in FLAG_SPANS.items():
        if column not in log or t.size == 0:
            continue
        flagged = np.asarray(log[column]) > 0
        edges = np.flatnonzero(np.diff(np.concatenate([[0], flagged.astype(int), [0]])))
        spans += [
            Phase(label, t[a], t[b - 1]) for a, b in zip(edges[::2], edges[1::2], strict=True)
        ]
    return spans


def _mark_phases(axes, phases: list[Phase], flags: list[Phase]) -> None:
    """Shade phases on every axis, name them above the top one; mark flagged spans in red."""
    for i, phase in enumerate(phases):
        for ax in axes:
            ax.axvspan(phase.start_s, phase.end_s, color=PHASE_COLORS[i % 2], zorder=0, lw=0)
        axes[0].text(
            (phase.start_s + phase.end_s) / 2,
            1.02,
            phase.name,
            transform=axes[0].get_xaxis_transform(),
            ha="center",
            va="bottom",
            fontsize="small",
            color="0.3",
        )
    labelled = set()
    for flag in flags:
        label = None if flag.name in labelled else flag.name
        labelled.add(flag.name)
        for j, ax in enumerate(axes):
            ax.axvspan(
                flag.start_s,
                max(flag.end_s, flag.start_s + 1e-3),
                color="tab:red",
                alpha=0.25,
                zorder=0,
                lw=0,
                label=label if j == 0 else None,
            )


def _legend(fig: plt.Figure, axes) -> None:
    """One legend below the axes, outside them, so it never covers a curve."""
    handles, labels = {}, {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
            labels[label] = label
    if len(handles) > 1:
        fig.legend(
            handles.values(),
            labels.values(),
            loc="outside lower center",
            ncol=min(len(handles), 5),
            fontsize="small",
            frameon=False,
        )


def _time_figure(
    logs: Logs,
    rows: tuple,
    title: str | None,
    path: Path,
    phases: list[Phase],
    row_height_in: float = ROW_HEIGHT_IN,
) -> Path | None:
    """Stacked time-series figure of the rows any log has data for; None if there are none."""
    fig = time_figure(logs, rows, title, phases, row_height_in)
    return None if fig is None else _save(fig, path)


def time_figure(
    logs: Logs,
    rows: tuple,
    title: str | None,
    phases: list[Phase],
    row_height_in: float = ROW_HEIGHT_IN,
) -> plt.Figure | None:
    """The figure _time_figure writes (open: the caller saves or closes it)."""
    rows = tuple(r for r in rows if any(r[0] in log for log in logs.values()))
    if not rows:
        return None
    fig, axes = plt.subplots(
        len(rows),
        1,
        sharex=True,
        squeeze=False,
        layout="constrained",
        figsize=(FIG_WIDTH_IN, row_height_in * len(rows) + 0.6),
    )
    axes = axes[:, 0]
    for ax, row in zip(axes, rows, strict=True):
        _plot_row(ax, logs, row)
    first = next(iter(logs.values()))
    _mark_phases(axes, phases, _flag_spans(first))
    _legend(fig, axes)
    axes[-1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    return fig


def _path3d_figure(logs: Logs, title: str | None, path: Path) -> Path | None:
    fig = path3d_figure(logs, title)
    return None if fig is None else _save(fig, path)


def path3d_figure(logs: Logs, title: str | None) -> plt.Figure | None:
    """3-D trajectory (north, east, altitude up) under the dashed reference path; the start of
    each flight and the reference's final setpoint are marked and named in the legend."""
    if _first_with(logs, "x", "y", "z") is None:
        return None
    fig = plt.figure(figsize=(7.0 + 2.5 * math.ceil(len(logs) / 20), 6.0), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    for i, (name, log) in enumerate(logs.items()):
        if all(c in log for c in ("x", "y", "z")):
            x, y, alt = np.asarray(log["x"]), np.asarray(log["y"]), -np.asarray(log["z"])
            style = _line_style(i, len(logs))
            ax.plot(x, y, alt, label=name, **style)
            start_label = "start" if i == 0 else None  # one legend entry for all the starts
            ax.scatter(x[:1], y[:1], alt[:1], color=style["color"], marker="o", label=start_label)
    for ref_label, ref, ref_style in _references(logs, "x_ref", "y_ref", "z_ref"):
        ref_alt = -np.asarray(ref["z_ref"])
        ax.plot(ref["x_ref"], ref["y_ref"], ref_alt, label=ref_label, **ref_style)
        # marked so that a constant (single-point) reference stays visible
        end_label = "final setpoint" if ref_label == "reference" else None
        ax.scatter(
            ref["x_ref"][-1],
            ref["y_ref"][-1],
            ref_alt[-1],
            color="black",
            marker="x",
            label=end_label,
        )
    ax.set_xlabel("x (m, north)")
    ax.set_ylabel("y (m, east)")
    ax.set_zlabel("altitude (m, up)")
    # beside the axes, not on them: the heading experiment overlays 30 flights
    fig.legend(loc="outside right upper", fontsize="small", ncols=math.ceil(len(logs) / 20))
    if title:
        ax.set_title(title)
    return fig


def plot_flight(
    log_or_logs: Log | Mapping[str, Log],
    out_dir: str | Path,
    title: str | None = None,
    phases: list[Phase] | None = None,
    ground_z_ned: float | None = None,
) -> list[Path]:
    """Write path3d.png, position.png (with the tracking error), attitude.png and inputs.png;
    return the paths written.

    Pass one log, or {controller_name: log} to overlay controllers with a legend; phases
    (on the logs' clock) are shaded and named; with ground_z_ned (the ground's z, NED) the
    ticks whose reference lies below the ground are shaded and left out of the error rows.
    """
    logs = {
        name: with_tilt_reference(with_errors(log, ground_z_ned))
        for name, log in _as_logs(log_or_logs).items()
    }
    phases = phases or []
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [
        _path3d_figure(logs, title, out / "path3d.png"),
        _time_figure(logs, POSITION_ROWS + ERROR_ROWS, title, out / "position.png", phases, 1.5),
        _time_figure(logs, ATTITUDE_ROWS, title, out / "attitude.png", phases),
        _time_figure(logs, INPUT_ROWS, title, out / "inputs.png", phases, INPUT_ROW_HEIGHT_IN),
    ]
    return [p for p in written if p is not None]


def plot_side_by_side(
    logs: Mapping[str, Log],
    path: str | Path,
    tilt_max_deg: float,
    rotor_share_min: float,
    title: str | None = None,
) -> Path:
    """One column per flight (e.g. MPC, LQR on the same step), on shared axes: the position
    against its reference, the tilt against the controller's limit, each rotor's thrust
    command (share of its maximum) against its idle and full thrust; written to path."""
    names = list(logs)
    fig, axes = plt.subplots(
        5,
        len(names),
        sharex=True,
        sharey="row",
        squeeze=False,
        layout="constrained",
        figsize=(4.2 * len(names), 9.0),
    )
    for column, name in enumerate(names):
        log = logs[name]
        t = np.asarray(log["t"])
        for row, (col, ref_col, label, scale) in enumerate(POSITION_ROWS):
            ax = axes[row, column]
            ax.plot(t, scale * np.asarray(log[col]), color="C0", label="flown")
            ax.plot(t, scale * np.asarray(log[ref_col]), label="set-point", **REF_STYLE)
            ax.set_ylabel(label if column == 0 else "")
        ax = axes[3, column]
        tilt = tilt_rad(np.asarray(log["roll"]), np.asarray(log["pitch"]))
        ax.plot(t, np.degrees(tilt), color="C0", label="flown")
        ax.axhline(tilt_max_deg, color="tab:red", linestyle="--", linewidth=1.0, label="limit")
        ax.set_ylabel("tilt (deg)" if column == 0 else "")
        ax = axes[4, column]
        for i in range(4):
            ax.plot(t, np.asarray(log[f"m{i + 1}"]), color=f"C{i + 1}", label=f"rotor {i + 1}")
        for bound in (rotor_share_min, 1.0):
            ax.axhline(bound, color="tab:red", linestyle="--", linewidth=1.0, label="limit")
        ax.set_ylabel("rotor thrust (share)" if column == 0 else "")
        ax.set_xlabel("time (s)")
        axes[0, column].set_title(name)
        for ax in axes[:, column]:
            ax.grid(True, alpha=0.3)
    _legend(fig, axes.ravel())
    if title:
        fig.suptitle(title)
    return _save(fig, Path(path))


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
