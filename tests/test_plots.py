"""Headless tests that the flight figures are written as real PNG files."""

import matplotlib.pyplot as plt
import numpy as np
import pytest

from mavquad.analysis.plots import plot_flight, plot_openloop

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
