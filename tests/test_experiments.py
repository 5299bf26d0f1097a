"""What the in-process experiments must show (1 kHz physics, rotor lag, 100 Hz control)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mavquad.analysis.experiments import experiment_runs, fly_run, run_experiment
from mavquad.control.config import ControllerConfig
from mavquad.core.vehicle import load_vehicle

VEHICLE = load_vehicle()


def _run(name, label, seed=0):
    run = next(
        r for r in experiment_runs(name, VEHICLE, seed, ControllerConfig()) if r.label == label
    )
    return fly_run(VEHICLE, run)


def test_step_beats_the_paper_within_limits():
    _, m = _run("step", "mpc")
    for axis, step in m["step"].items():
        assert step["rise_s"] <= 0.6, axis
        assert step["settle_s"] <= 1.2, axis
        assert step["overshoot_pct"] <= 1.0, axis
    assert m["max_tilt_deg"] <= 45.0
    assert m["fallback_ticks"] == 0


def test_raw_step_mpc_keeps_the_limits_the_lqr_breaks():
    """The paper's unshaped set-point step: only the MPC plans within tilt and rotor limits."""
    _, mpc = _run("step", "mpc_raw")
    _, lqr = _run("step", "lqr_raw")
    assert mpc["max_tilt_deg"] <= 45.0 and mpc["motor_saturation_ticks"] == 0
    assert lqr["max_tilt_deg"] > 45.0 and lqr["motor_saturation_ticks"] > 0


def test_helix_tracks_within_a_millimetre():
    _, m = _run("helix", "mpc")
    assert m["rmse_m"] <= 0.0012  # measured 0.40 mm


def test_wind_offset_is_removed_by_the_force_estimate():
    _, with_estimate = _run("wind", "mpc")
    _, plain = _run("wind", "mpc_plain")
    assert with_estimate["steady_state_error_m"] <= 0.01
    assert plain["steady_state_error_m"] > 0.1  # the paper's plain MPC keeps an offset
    assert with_estimate["max_tilt_deg"] <= 45.5


def test_model_mismatch_stays_stable():
    _, m = _run("mismatch", "mpc_helix")
    assert m["rmse_m"] <= 0.0015  # measured 0.47 mm


def test_seeded_runs_reproduce():
    log_a, _ = _run("noise", "lqr", seed=3)
    log_b, _ = _run("noise", "lqr", seed=3)
    log_c, _ = _run("noise", "lqr", seed=4)
    np.testing.assert_array_equal(log_a["x"], log_b["x"])
    assert not np.array_equal(log_a["x"], log_c["x"])


def test_openloop_experiment_writes_its_files(tmp_path):
    result = run_experiment("openloop", tmp_path, VEHICLE)
    folder = tmp_path / "openloop"
    assert json.loads((folder / "metrics.json").read_text())["eigenvalues"]
    assert (folder / "openloop.csv").read_text().startswith("t,x,y,z,roll,pitch,yaw")
    assert (folder / "openloop.png").stat().st_size > 1000
    assert result["runs"]["openloop"]["max_error_m"] > 0.1  # it does not hold on its own


def test_cli_writes_step_results(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "mavquad.cli",
            "experiment",
            "step",
            "--controller",
            "lqr",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    metrics = json.loads((tmp_path / "step" / "metrics.json").read_text())
    assert set(metrics["runs"]) == {"lqr", "lqr_raw"}
    assert (tmp_path / "step" / "path3d.png").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["experiment", "nope"], "unknown experiment 'nope'"),
        (["experiment", "step", "--vehicle", "no-such-vehicle"], "unknown vehicle"),
    ],
)
def test_cli_bad_input_is_one_line(args, message, tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "mavquad.cli", *args, "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
