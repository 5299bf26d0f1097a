"""Headless tests that the flight figures are written as real PNG files."""

import matplotlib.figure
import matplotlib.pyplot as plt
import numpy as np
import pytest

from mavquad.analysis.flightlog import Phase
from mavquad.analysis.plots import (
    ERROR_ROWS,
    POSITION_ROWS,
    path3d_figure,
    plot_flight,
    plot_openloop,
    plot_side_by_side,
    time_figure,
    with_errors,
    with_tilt_reference,
)
from mavquad.core.vehicle import GRAVITY_MPS2

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FLIGHT_PNGS = {"path3d.png", "position.png", "attitude.png", "inputs.png"}


def synthetic_log(n: int = 2000, lag_s: float = 0.5) -> dict:
    """Closed-loop-looking log: a 1 m climb and a 2 m north move tracked with a lag."""
    t = np.linspace(0.0, 20.0, n)
    approach = 1.0 - np.exp(-t / lag_s)
    log = {
        "t": t,
        "x_ref": np.full(n, 2.0),
        "y_ref": np.zeros(n),
        "z_ref": np.full(n, -1.0),
        "yaw_ref": np.zeros(n),
        "x": 2.0 * approach,
        "y": 0.05 * np.sin(t),
        "z": -approach,
        "roll": 0.02 * np.sin(2 * t),
        "pitch": -0.1 * np.exp(-t),
        "yaw": 0.01 * t,
        "thrust_n": np.full(n, 14.7),
        "tau_x": np.zeros(n),
        "tau_y": np.zeros(n),
        "tau_z": np.zeros(n),
    }
    log.update({f"m{i}": np.full(n, 0.45 + 0.01 * i) for i in range(1, 5)})
    return log


def assert_pngs(paths, expected_names) -> None:
    """Fail unless exactly the expected PNG files were written and each is a real PNG."""
    assert {p.name for p in paths} == set(expected_names)
    for p in paths:
        data = p.read_bytes()
        assert data.startswith(PNG_MAGIC), p
        assert len(data) > 5000, p  # more than an empty canvas header


@pytest.fixture(autouse=True)
def no_leaked_figures():
    """Every plotting call must close the figures it opened."""
    plt.close("all")
    yield
    assert plt.get_fignums() == []


def test_single_log_writes_all_figures(tmp_path):
    paths = plot_flight(synthetic_log(), tmp_path / "single", title="MPC step")
    assert_pngs(paths, FLIGHT_PNGS)
    assert all(p.parent == tmp_path / "single" for p in paths)


def test_overlaid_logs_write_all_figures(tmp_path):
    logs = {"MPC": synthetic_log(lag_s=0.4), "LQR": synthetic_log(n=1500, lag_s=0.8)}
    paths = plot_flight(logs, tmp_path)
    assert_pngs(paths, FLIGHT_PNGS)


def test_overlay_differs_from_single_log(tmp_path):
    single = plot_flight(synthetic_log(), tmp_path / "a")
    overlay = plot_flight({"MPC": synthetic_log(), "LQR": synthetic_log(lag_s=2.0)}, tmp_path / "b")
    by_name = {p.name: p.read_bytes() for p in single}
    assert any(by_name[p.name] != p.read_bytes() for p in overlay)


def test_missing_optional_columns_are_skipped(tmp_path):
    log = synthetic_log()
    for col in ("x_ref", "y_ref", "z_ref", "yaw_ref", "thrust_n", "tau_x", "tau_y", "tau_z"):
        del log[col]
    assert_pngs(plot_flight(log, tmp_path), FLIGHT_PNGS)


def test_figure_without_any_data_is_not_written(tmp_path):
    log = {k: v for k, v in synthetic_log().items() if not k.startswith(("m", "thrust", "tau"))}
    paths = plot_flight(log, tmp_path)
    assert_pngs(paths, FLIGHT_PNGS - {"inputs.png"})
    assert not (tmp_path / "inputs.png").exists()


def test_openloop_figure(tmp_path):
    n = 500
    t = np.linspace(0.0, 3.0, n)
    log = {
        "t": t,
        "x": 0.5 * t**2,
        "y": -0.2 * t**3,
        "z": 4.9 * t**2,
        "roll": 0.3 * t**2,
        "pitch": -0.1 * t**3,
        "yaw": 0.05 * t,
    }
    path = plot_openloop(log, tmp_path / "ol")
    assert path == tmp_path / "ol" / "openloop.png"
    assert_pngs([path], {"openloop.png"})


def _axis(fig, ylabel: str):
    return next(ax for ax in fig.axes if ax.get_ylabel() == ylabel)


def _line(ax, label: str):
    return next(line for line in ax.get_lines() if line.get_label() == label)


def test_error_rows_are_position_minus_reference_in_mm():
    log = synthetic_log()
    fig = time_figure({"mpc": with_errors(log)}, POSITION_ROWS + ERROR_ROWS, None, [])
    try:
        north = _line(_axis(fig, "error x (mm)"), "mpc").get_ydata()
        up = _line(_axis(fig, "error alt. (mm)"), "mpc").get_ydata()
        norm = _line(_axis(fig, "|error| (mm)"), "mpc").get_ydata()
    finally:
        plt.close(fig)
    assert np.allclose(north, 1e3 * (log["x"] - log["x_ref"]))
    assert np.allclose(up, -1e3 * (log["z"] - log["z_ref"]))  # altitude up, like its row
    error = np.column_stack([log[a] - log[f"{a}_ref"] for a in "xyz"])
    assert np.allclose(norm, 1e3 * np.linalg.norm(error, axis=1))


def test_tilt_reference_of_a_constant_acceleration():
    t = np.linspace(0.0, 4.0, 401)
    acceleration = 2.0  # m/s² north: nose down by atan(a / g)
    log = {"t": t, "x_ref": 0.5 * acceleration * t**2, "y_ref": 0 * t, "z_ref": 0 * t - 1}
    tilted = with_tilt_reference(log)
    inside = slice(2, -2)  # np.gradient is one-sided at the ends
    assert np.allclose(tilted["pitch_ref"][inside], -np.arctan(acceleration / GRAVITY_MPS2))
    assert np.allclose(tilted["roll_ref"][inside], 0.0)


def test_a_step_reference_gets_no_tilt_reference():
    log = synthetic_log()  # constant references from t = 0: no motion
    stepped = {**log, "x_ref": np.where(log["t"] < 5.0, 0.0, 2.0)}
    assert "roll_ref" not in with_tilt_reference(stepped)
    assert np.allclose(with_tilt_reference(log)["roll_ref"], 0.0)


def test_overlaid_lines_all_show_and_the_reference_is_drawn_on_top():
    fig = time_figure({"mpc": synthetic_log(), "lqr": synthetic_log()}, POSITION_ROWS, None, [])
    try:
        ax = _axis(fig, "x (m, north)")
        mpc, lqr, ref = _line(ax, "mpc"), _line(ax, "lqr"), _line(ax, "reference")
        assert mpc.get_linewidth() > lqr.get_linewidth() + 1.5  # mpc shows around lqr
        assert mpc.get_alpha() < 1 and lqr.get_alpha() == 1
        assert ref.get_zorder() > max(mpc.get_zorder(), lqr.get_zorder())
        assert ref.get_linewidth() < lqr.get_linewidth()
        assert all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1
    finally:
        plt.close(fig)


def test_each_different_reference_is_drawn_once():
    other = synthetic_log()
    other["x_ref"] = other["x_ref"] + 1.0
    logs = {"a": synthetic_log(), "b": synthetic_log(), "c": other}
    fig = time_figure(logs, POSITION_ROWS, None, [])
    try:
        labels = [line.get_label() for line in _axis(fig, "x (m, north)").get_lines()]
    finally:
        plt.close(fig)
    assert labels.count("reference") == 1 and labels.count("reference (c)") == 1
    assert "reference (b)" not in labels


def test_phases_named_and_safe_ticks_marked():
    log = synthetic_log()
    log["safe"] = ((log["t"] > 12.0) & (log["t"] < 13.0)).astype(float)
    phases = [Phase("take-off", 0.0, 3.0), Phase("helix", 3.0, 15.0), Phase("landing", 15.0, 20.0)]
    fig = time_figure({"flight": log}, POSITION_ROWS, None, phases)
    try:
        top = fig.axes[0]
        assert [text.get_text() for text in top.texts] == ["take-off", "helix", "landing"]
        legend = [text.get_text() for text in fig.legends[0].get_texts()]
        assert "safe command (telemetry lost)" in legend
        marked = [p for p in top.patches if p.get_label() == "safe command (telemetry lost)"]
        x0, x1 = marked[0].get_x(), marked[0].get_x() + marked[0].get_width()
        assert 12.0 <= x0 < 12.1 and 12.9 < x1 <= 13.0
    finally:
        plt.close(fig)


def test_3d_markers_are_named():
    fig = path3d_figure({"mpc": synthetic_log(), "lqr": synthetic_log(lag_s=1.0)}, "step")
    try:
        legend = [text.get_text() for text in fig.legends[0].get_texts()]
    finally:
        plt.close(fig)
    assert legend == ["mpc", "start", "lqr", "reference", "final setpoint"]


def test_side_by_side_figure_draws_each_flight_against_the_limits(tmp_path, monkeypatch):
    """One column per flight; the tilt row carries the tilt limit and the rotor row the idle
    and full thrust, each as a dashed red line (the figure is kept as it is saved)."""
    figures = []
    save = matplotlib.figure.Figure.savefig

    def keep(fig, *args, **kwargs):
        figures.append(fig)
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    logs = {"MPC, raw step": synthetic_log(lag_s=0.4), "LQR, raw step": synthetic_log()}
    path = plot_side_by_side(logs, tmp_path / "raw_step.png", 45.0, 0.02)
    assert_pngs([path], {"raw_step.png"})
    [fig] = figures
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == list(logs)
    limits = {
        round(line.get_ydata()[0], 3)
        for ax in fig.axes
        for line in ax.get_lines()
        if line.get_color() == "tab:red"
    }
    assert limits == {45.0, 0.02, 1.0}


def test_a_reference_below_the_ground_is_shaded_and_left_out_of_the_error_rows():
    log = synthetic_log()
    log["z_ref"] = np.where(log["t"] > 15.0, 0.15, log["z_ref"])  # 0.15 m under the ground at 0
    fig = time_figure({"mpc": with_errors(log, 0.0)}, POSITION_ROWS + ERROR_ROWS, None, [])
    try:
        norm = _line(_axis(fig, "|error| (mm)"), "mpc").get_ydata()
        labels = [h.get_label() for ax in fig.axes for h in ax.get_legend_handles_labels()[0]]
    finally:
        plt.close(fig)
    below = log["t"] > 15.0
    assert np.isnan(norm[below]).all() and np.isfinite(norm[~below]).all()
    assert any(label.startswith("reference below the ground") for label in labels)


def test_the_3d_legend_of_many_flights_sits_beside_the_axes():
    """The heading experiment overlays 30 flights: their legend must not cover the path."""
    logs = {f"flight {i}": synthetic_log(200) for i in range(30)}
    fig = path3d_figure(logs, None)
    try:
        fig.canvas.draw()
        legend = fig.legends[0].get_window_extent()
        axes = fig.axes[0].get_window_extent()
    finally:
        plt.close(fig)
    assert legend.x0 >= axes.x1 - 1.0  # right of the axes, not over them
