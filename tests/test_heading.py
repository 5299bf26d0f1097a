"""Heading invariance: the step and the helix flown from any start heading, and references whose
yaw moves, track as the north-facing case does: in process, through `mavquad.tick`, and over
MAVLink against `mavquad-sitl` in lockstep."""

import json
import math
import os
import random
import subprocess

import numpy as np
import pytest
from test_integration import fly_command, start_sitl

from mavquad.analysis.experiments import HEADINGS_DEG, fly_run, heading_runs
from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.metrics import flight_metrics
from mavquad.control.config import ControllerConfig
from mavquad.core.vehicle import load_vehicle
from mavquad.loopback import free_udp_port, stop

VEHICLE = load_vehicle("default")
# a new one each run, in the ids; the same in each of a run's pytest-xdist workers (they must
# collect the same tests), which share the run's id
_RUN_ID = os.environ.get("PYTEST_XDIST_TESTRUNUID")
RANDOM_HEADING_DEG = round(random.Random(_RUN_ID).uniform(-180.0, 180.0), 1)
HEADINGS_DEG = (*HEADINGS_DEG, RANDOM_HEADING_DEG)


@pytest.fixture(scope="module")
def flown():
    """The heading experiment's runs, at its headings and the random one: label -> metrics."""
    runs = heading_runs(VEHICLE, ControllerConfig(), HEADINGS_DEG)
    return {run.label: fly_run(VEHICLE, run)[1] for run in runs}


@pytest.mark.parametrize("controller", ["mpc", "lqr"])
@pytest.mark.parametrize("heading_deg", HEADINGS_DEG[1:])
def test_step_at_any_heading_matches_north(flown, controller, heading_deg):
    north = flown[f"{controller}_step_0"]["step"]
    metrics = flown[f"{controller}_step_{heading_deg:g}"]["step"]
    for axis, m in metrics.items():
        ref = north[axis]
        assert m["overshoot_pct"] == pytest.approx(ref["overshoot_pct"], abs=0.1), axis
        assert m["settle_s"] == pytest.approx(ref["settle_s"], abs=0.010), axis
        assert m["rise_s"] == pytest.approx(ref["rise_s"], abs=0.010), axis


@pytest.mark.parametrize("heading_deg", HEADINGS_DEG[1:])
def test_helix_at_any_heading_matches_north(flown, heading_deg):
    # 0.40 mm north; the same within 0.05 mm (12 %) at any heading
    rmse = flown[f"mpc_helix_{heading_deg:g}"]["rmse_m"]
    assert rmse == pytest.approx(flown["mpc_helix_0"]["rmse_m"], abs=5e-5)


@pytest.mark.parametrize("label", ["mpc_helix_nose", "mpc_hover_spin"])
def test_references_whose_yaw_moves_track_as_the_plain_helix(flown, label):
    assert flown[label]["rmse_m"] <= 2 * flown["mpc_helix_0"]["rmse_m"], label


def test_the_yaw_moving_references_turn_and_are_followed():
    """The nose-along helix and the spinning hover really turn (a full circle at least), and
    the vehicle's yaw follows within 3 deg."""
    for run in heading_runs(VEHICLE, ControllerConfig(), ())[-2:]:
        log, _ = fly_run(VEHICLE, run)
        assert np.ptp(np.unwrap(log["yaw_ref"])) > 2 * math.pi, run.label
        error = np.angle(np.exp(1j * (log["yaw"] - log["yaw_ref"])))
        assert np.max(np.abs(error)) < math.radians(3.0), run.label


def _fly_over_mavlink(tmp_path, heading_deg: float) -> dict:
    """mavquad-sitl armed at heading_deg and `mavquad fly --lockstep --trajectory step
    --pattern-frame heading`: the step metrics per axis in the heading frame."""
    port = free_udp_port()
    log_dir = tmp_path / f"yaw{heading_deg:g}"
    sitl = start_sitl(port, "generic", True, None, "--start-yaw-deg", str(heading_deg))
    try:
        done = subprocess.run(
            fly_command(port, log_dir, "step", True, "--pattern-frame", "heading"),
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        stop(sitl)
    assert done.returncode == 0, done.stderr[-3000:]
    log = read_csv(log_dir / "flight.csv")
    start_s, end_s = json.loads((log_dir / "summary.json").read_text())["phases"]["pattern"]
    inside = (log["t"] >= start_s) & (log["t"] < end_s)
    pattern = {k: v[inside] for k, v in log.items()}
    heading = math.radians(heading_deg)
    return flight_metrics(pattern, step_axes=("x", "y", "z"), heading_rad=heading)["step"]


@pytest.fixture(scope="module")
def north_over_mavlink(tmp_path_factory):
    return _fly_over_mavlink(tmp_path_factory.mktemp("north"), 0.0)


@pytest.mark.parametrize("heading_deg", HEADINGS_DEG[1:])
def test_step_over_mavlink_at_any_heading_matches_north(north_over_mavlink, tmp_path, heading_deg):
    metrics = _fly_over_mavlink(tmp_path, heading_deg)
    for axis, m in metrics.items():
        ref = north_over_mavlink[axis]
        assert m["overshoot_pct"] == pytest.approx(ref["overshoot_pct"], abs=0.1), axis
        assert m["settle_s"] == pytest.approx(ref["settle_s"], abs=0.010), axis
