"""Heading invariance: the step and the helix flown from any start heading, and references whose
yaw moves, track as the north-facing case does: in process, through `mavquad.tick`, and over
MAVLink against `mavquad-sitl` in lockstep."""

import json
import math
import random
import subprocess

import numpy as np
import pytest
from test_integration import fly_command, start_sitl

from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.metrics import flight_metrics
from mavquad.control.config import ControllerConfig
from mavquad.core.frames import paper_to_ned, turn_xy_pairs
from mavquad.core.vehicle import load_vehicle
from mavquad.loopback import free_udp_port, stop
from mavquad.planning.heading import NoseAlongPath, Spinning, Turned
from mavquad.planning.paper import step_trajectory
from mavquad.planning.trajectories import HELIX_PERIOD_S, Helix, Hover, Segment, Sequence
from mavquad.sim.physics import Plant
from mavquad.sim.runner import fly

VEHICLE = load_vehicle("default")
RANDOM_HEADING_DEG = random.uniform(-180.0, 180.0)  # a new one each run, in the test's id
HEADINGS_DEG = (0.0, 45.0, 90.0, 180.0, -135.0, round(RANDOM_HEADING_DEG, 1))
STEP_S, HELIX_S = 5.0, 3 * HELIX_PERIOD_S
HELIX = Helix(paper_to_ned((0.0, 0.0, 1.0)), 1.0, HELIX_PERIOD_S, 0.1)


def _fly(controller: str, pattern, duration_s: float, heading_rad: float):
    """Fly pattern turned to heading_rad from rest at its start, facing that heading; returns
    the log with positions turned back into the pattern's own frame."""
    config = ControllerConfig(controller=controller)
    first = pattern.sample(np.arange(0.0, 1.0, 0.01))  # a grid: the nose needs a direction
    start = first.pos[0]
    trajectory = Sequence(start, [Segment(Turned(pattern, heading_rad), duration_s)], heading_rad)
    initial = np.zeros(12)
    initial[:3], initial[5] = start, first.yaw[0] + heading_rad
    plant = Plant(VEHICLE, state=initial, ground_z_ned_m=5.0)  # in the air, as the paper's
    result = fly(
        VEHICLE,
        plant,
        config.build_controller(VEHICLE),
        config.build_estimator(VEHICLE, initial),
        trajectory,
        duration_s,
        config.dt_s,
    )
    log = dict(result.log)
    for names in (("x", "y"), ("x_ref", "y_ref")):
        xy = turn_xy_pairs(
            np.column_stack([log[n] - start[i] for i, n in enumerate(names)]), (0,), -heading_rad
        )
        log[names[0]], log[names[1]] = xy[:, 0] + start[0], xy[:, 1] + start[1]
    return log, result.trip


@pytest.fixture(scope="module")
def north():
    """The north-facing references: step metrics (MPC, LQR) and the helix RMSE."""
    step = step_trajectory(VEHICLE, ControllerConfig())
    return {
        c: flight_metrics(_fly(c, step, STEP_S, 0.0)[0], step_axes=("x", "y", "z"))["step"]
        for c in ("mpc", "lqr")
    } | {"helix": flight_metrics(_fly("mpc", HELIX, HELIX_S, 0.0)[0], rmse_after_s=8.0)}


@pytest.mark.parametrize("controller", ["mpc", "lqr"])
@pytest.mark.parametrize("heading_deg", HEADINGS_DEG)
def test_step_at_any_heading_matches_north(north, controller, heading_deg):
    step = step_trajectory(VEHICLE, ControllerConfig())
    log, trip = _fly(controller, step, STEP_S, math.radians(heading_deg))
    assert trip is None
    metrics = flight_metrics(log, step_axes=("x", "y", "z"))["step"]
    for axis, m in metrics.items():
        ref = north[controller][axis]
        assert m["overshoot_pct"] == pytest.approx(ref["overshoot_pct"], abs=0.1), axis
        assert m["settle_s"] == pytest.approx(ref["settle_s"], abs=0.010), axis
        assert m["rise_s"] == pytest.approx(ref["rise_s"], abs=0.010), axis


@pytest.mark.parametrize("heading_deg", HEADINGS_DEG)
def test_helix_at_any_heading_matches_north(north, heading_deg):
    log, trip = _fly("mpc", HELIX, HELIX_S, math.radians(heading_deg))
    assert trip is None
    rmse = flight_metrics(log, rmse_after_s=8.0)["rmse_m"]
    # 0.40 mm north; the same within 0.05 mm (12 %) at any heading
    assert rmse == pytest.approx(north["helix"]["rmse_m"], abs=5e-5)


@pytest.mark.parametrize(
    "label, pattern",
    [
        ("nose along the helix", NoseAlongPath(HELIX)),
        ("hover turning 360 deg in 8 s", Spinning(Hover(paper_to_ned((0.0, 0.0, 1.0))), 8.0)),
    ],
)
def test_references_whose_yaw_moves_track_as_the_plain_helix(north, label, pattern):
    log, trip = _fly("mpc", pattern, HELIX_S, 0.0)
    assert trip is None, label
    yaw_span = np.ptp(np.unwrap(log["yaw_ref"]))
    assert yaw_span > 2 * math.pi, label  # it really turned, at least a full circle
    assert np.max(np.abs(np.angle(np.exp(1j * (log["yaw"] - log["yaw_ref"]))))) < 0.05, label
    rmse = flight_metrics(log, rmse_after_s=8.0)["rmse_m"]
    assert rmse <= 2 * north["helix"]["rmse_m"], label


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
    heading = math.radians(heading_deg)
    for names in (("x", "y"), ("x_ref", "y_ref")):
        xy = turn_xy_pairs(np.column_stack([log[n] for n in names]), (0,), -heading)
        log[names[0]], log[names[1]] = xy[:, 0], xy[:, 1]
    start_s, end_s = json.loads((log_dir / "summary.json").read_text())["phases"]["pattern"]
    inside = (log["t"] >= start_s) & (log["t"] < end_s)
    return flight_metrics({k: v[inside] for k, v in log.items()}, step_axes=("x", "y", "z"))["step"]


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
