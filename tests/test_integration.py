"""The two daemons together: `mavquad-sitl` and `mavquad fly` as real processes on loopback.

Both profiles fly the paper's step and the helix in lockstep and in real time, with metrics
within margins of the in-process results; the SITL fails safe when the controller is killed,
and a second controller then flies it again; the tlog holds both directions.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from mavquad import loopback
from mavquad.analysis.flightlog import read_csv
from mavquad.loopback import free_udp_port, sitl_command, sitl_links, spawn, stop
from mavquad.offboard.rate_check import TICK_SHARE_MAX

FLY_TIMEOUT_S = 300  # a real-time flight on a loaded host; a hang fails here, not in CI's limit


def start_sitl(
    port: int,
    profile: str,
    lockstep: bool,
    gcs_port: int | None = None,
    *extra: str,
    log_path: Path | None = None,
) -> subprocess.Popen:
    """mavquad-sitl sending to 127.0.0.1:port, its log (stdout and stderr) written to log_path
    or dropped: never a pipe, which a daemon blocks on once it is full and nobody reads it."""
    flags = ["--profile", profile, *sitl_links(port, 0, gcs_port)]
    command = sitl_command(*flags, *(["--lockstep"] if lockstep else []), *extra)
    if log_path is None:
        return spawn(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with open(log_path, "w") as log:  # the daemon holds its own copy of the descriptor
        return spawn(command, stdout=log, stderr=subprocess.STDOUT)


def fly_command(port: int, log_dir, trajectory: str, lockstep: bool, *extra):
    return loopback.fly_command(
        port, "--trajectory", trajectory, *extra, log_dir=log_dir, lockstep=lockstep
    )


def run_fly(port: int, log_dir, trajectory: str, lockstep: bool, *extra):
    """`mavquad fly` (fly_command's) run to its end, its output captured as text."""
    command = fly_command(port, log_dir, trajectory, lockstep, *extra)
    return subprocess.run(
        command, capture_output=True, text=True, timeout=FLY_TIMEOUT_S, check=False
    )


def fly(
    tmp_path, profile: str, trajectory: str, lockstep: bool, *extra, sitl_flags=()
) -> tuple[dict, dict]:
    """Both daemons, `mavquad fly` with extra, the SITL with sitl_flags: (summary, metrics)."""
    port, sitl_log = free_udp_port(), tmp_path / "sitl.log"
    sitl = start_sitl(port, profile, lockstep, None, *sitl_flags, log_path=sitl_log)
    try:
        done = run_fly(port, tmp_path, trajectory, lockstep, *extra)
    finally:
        sitl_rc = stop(sitl)
    assert done.returncode == 0, done.stderr[-2000:]
    assert sitl_rc == 0, sitl_log.read_text()[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    metrics = json.loads((tmp_path / "metrics.json").read_text())["flight"]
    return summary, metrics


@pytest.mark.parametrize("profile", ["generic", "px4"])
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_step_over_mavlink(tmp_path, profile, lockstep):
    """In process: rise 0.59 s, settle 1.07 s, overshoot 0.9 % (generic: the same controller
    command path; px4: rates and thrust through the SITL's own inner loops)."""
    summary, metrics = fly(tmp_path, profile, "step", lockstep)
    # lockstep is deterministic; real time shares two cores with whatever else runs, so a
    # late tick now and then is allowed for
    rise_s, settle_s, overshoot_pct = (0.7, 1.3, 2.0) if lockstep else (0.8, 2.5, 3.0)
    for axis, step in summary["step"].items():
        assert step["rise_s"] <= rise_s, axis
        assert step["settle_s"] <= settle_s, axis
        assert step["overshoot_pct"] <= overshoot_pct, axis
    assert metrics["max_tilt_deg"] <= 46.0
    if lockstep:
        assert summary["missed_deadlines"] == 0
        assert summary["tick_check"] is None  # no deadlines: not timed
    else:  # the tick timed before take-off, at the flight's rate
        check = summary["tick_check"]
        assert check["rate_hz"] == 100.0 and check["ticks"] == 300
        assert check["fits"] and check["tick_share_max"] == TICK_SHARE_MAX  # the verdict flown


def test_step_with_attitude_setpoints_through_the_px4_loops(tmp_path):
    """--output attitude: the controller reads the px4 profile's attitude P gains (MC_*_P
    parameters), so the P loop asks for the rates the rates output would send and the step
    flies as with rates (measured overshoot 1.2 %; with PX4's default gains assumed, 7 %)."""
    summary, metrics = fly(tmp_path, "px4", "step", True, "--output", "attitude")
    assert summary["output"] == "attitude"
    for axis, step in summary["step"].items():
        assert step["settle_s"] <= 1.3 and step["overshoot_pct"] <= 2.5, axis
    assert metrics["max_tilt_deg"] <= 46.0


# helix RMSE bounds (m) by profile and lockstep; real time shares two cores with what else runs
# measured here: lockstep 0.35 mm (generic), 0.73 mm (px4); real time 0.37 / 0.68 mm.  Lockstep
# is deterministic: 3x.  Real time shares two cores with whatever else runs, and one late tick
# adds about half a millimetre: 5x.
HELIX_RMSE_M = {
    ("generic", True): 0.0011,
    ("px4", True): 0.0022,
    ("generic", False): 0.0019,
    ("px4", False): 0.0034,
}


@pytest.mark.parametrize("profile", ["generic", "px4"])
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_helix_over_mavlink(tmp_path, profile, lockstep):
    summary, _ = fly(tmp_path, profile, "helix", lockstep)
    assert summary["pattern"]["rmse_m"] <= HELIX_RMSE_M[profile, lockstep]
    if lockstep:
        assert summary["real_time_factor"] > 1.0  # lockstep runs faster than real time


@pytest.mark.parametrize("speed_factor", [0.97, 1.03])
def test_a_vehicle_streaming_slower_or_faster_than_asked_is_followed(tmp_path, speed_factor):
    """mavquad-sitl at 0.97 (1.03) x real time streams every 10.3 (9.7) ms of wall time for
    100 Hz: the loop locks to the vehicle's rate, so that its ticks answer fresh samples when
    they arrive.  PX4 1.15 streams at 48.6-49.3 Hz when asked for 50: locked to the phase
    alone, the loop lagged it by 6 ms, past its window, and ran a third of its ticks on the
    sample before."""
    speed = ("--speed-factor", str(speed_factor))
    summary, _ = fly(tmp_path, "generic", "hover", False, "--duration", "6", sitl_flags=speed)
    assert summary["tick_period_ms"] == pytest.approx(10.0 / speed_factor, rel=0.003)
    log = read_csv(tmp_path / "flight.csv")
    # measured 0.12-0.15 ms (the phase lock alone: 1.4 ms late at 0.97, 2.1 ms early at 1.03).
    # Not the share of ticks on an old sample (0-0.1 % quiet, 4.1-7.1 % for the phase lock
    # alone): beside two test workers and a busy process the locked loop had 5-7 % too
    assert abs(np.median(log["tick_late_ms"])) < 0.5


def test_tlog_holds_both_directions(tmp_path):
    fly(tmp_path, "generic", "hover", lockstep=True)
    log = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    sources, names = set(), set()
    while (msg := log.recv_match()) is not None:
        sources.add((msg.get_srcSystem(), msg.get_srcComponent()))
        names.add(msg.get_type())
    assert (1, 1) in sources and (1, 191) in sources
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "SET_ACTUATOR_CONTROL_TARGET"} <= names


def _watch_modes(gcs: mavutil.mavfile, until, timeout_s: float) -> list:
    """(custom_mode, armed) from the vehicle's heartbeats until `until(history)` or timeout."""
    history = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until(history):
        msg = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
        if msg is not None and msg.get_srcComponent() == 1:
            armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            history.append((msg.custom_mode, armed))
    return history


def test_a_killed_controller_leaves_the_vehicle_safe_and_a_second_one_flies_it(tmp_path):
    """kill -9 of the controller in flight: the SITL holds, then lands and disarms, and the CSV
    written up to the kill reads back whole; a new `mavquad fly` on the same port then flies
    the vehicle again, and it ends landed and disarmed."""
    port, gcs_port = free_udp_port(), free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255)
    sitl_log, first = tmp_path / "sitl.log", tmp_path / "first"
    sitl = start_sitl(
        port, "generic", False, gcs_port, "--hold-before-land-s", "1.0", log_path=sitl_log
    )
    with open(tmp_path / "first.log", "w") as log:
        command = fly_command(port, first, "hover", False, "--duration", "60")
        controller = spawn(command, stdout=log, stderr=subprocess.STDOUT)
    try:
        flying = _watch_modes(gcs, lambda h: h and h[-1] == (1, True), 30.0)  # armed, EXTERNAL
        assert flying and flying[-1] == (1, True), flying[-5:]
        off_the_ground = "LOCAL_POSITION_NED.z < -0.5"  # half the 1 m take-off, NED
        climbed = gcs.recv_match(condition=off_the_ground, blocking=True, timeout=30.0)
        assert climbed is not None, "the vehicle did not climb"
        controller.send_signal(signal.SIGKILL)
        controller.wait(timeout=10)
        after = _watch_modes(gcs, lambda h: h and not h[-1][1], 60.0)
        modes = [mode for mode, _ in after]
        assert 2 in modes and 3 in modes, after  # HOLD, then LAND
        assert modes.index(2) < modes.index(3)
        assert after[-1][1] is False  # disarmed on the ground
        rows = (first / "flight.csv").read_text().strip().splitlines()
        assert len(rows) > 10 and all(len(r.split(",")) == len(rows[0].split(",")) for r in rows)
        done = run_fly(port, tmp_path / "second", "hover", False, "--duration", "2")
        assert done.returncode == 0, done.stderr[-3000:]
        summary = json.loads((tmp_path / "second" / "summary.json").read_text())
        assert summary["ticks"] > 300  # take-off, the 2 s hover and the landing at 100 Hz
        while gcs.recv_match(blocking=False) is not None:  # what queued during the flight
            pass
        landed = _watch_modes(gcs, lambda h: bool(h), 10.0)
        assert landed and landed[-1][1] is False, landed  # disarmed again
    finally:
        controller.kill()
        sitl_rc = stop(sitl)
        gcs.close()
    assert sitl_rc == 0, sitl_log.read_text()[-3000:]
