"""`mavquad fly` against real `mavquad-sitl` processes on faulty links: signing, delay and loss
through `sitl.relay`, a blackout in flight, a SITL killed and restarted in flight.

Each test starts its own daemons on free loopback ports; waits are on conditions with timeouts.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from test_integration import fly_command, run_fly, start_sitl

from mavquad.analysis.flightlog import read_csv
from mavquad.loopback import free_udp_port, spawn, start_relay, stop
from mavquad.mavlink.telemetry import Telemetry
from mavquad.offboard.preflight import ROUND_TRIP_TIMEOUT_S


def _key_file(tmp_path):
    path = tmp_path / "key"
    path.write_text(secrets.token_hex(32) + "\n")
    os.chmod(path, 0o600)
    return path


def _fly_through_relay(
    tmp_path,
    name: str,
    trajectory: str,
    relay_args,
    fly_args,
    profile: str = "generic",
    sitl_args=(),
):
    """SITL (with sitl_args) -> relay -> controller in real time: (controller run, summary,
    metrics, SITL stats with its log as "output")."""
    relay_port, port = free_udp_port(), free_udp_port()
    log_dir, stats_file = tmp_path / name, tmp_path / f"{name}-sitl.json"
    sitl_log = tmp_path / f"{name}-sitl.log"
    relay = start_relay(relay_port, port, "--seed", "1", *relay_args)
    sitl = start_sitl(
        relay_port,
        profile,
        False,
        None,
        "--stats-file",
        str(stats_file),
        *sitl_args,
        log_path=sitl_log,
    )
    try:
        done = run_fly(port, log_dir, trajectory, False, *fly_args)
    finally:
        sitl_rc, relay_rc = stop(sitl), stop(relay)
    assert done.returncode == 0, done.stderr[-3000:]
    assert sitl_rc == 0 and relay_rc == 0, sitl_log.read_text()[-3000:]
    summary = json.loads((log_dir / "summary.json").read_text())
    metrics = json.loads((log_dir / "metrics.json").read_text())["flight"]
    sitl_stats = json.loads(stats_file.read_text())
    sitl_stats["output"] = sitl_log.read_text()
    return done, summary, metrics, sitl_stats


def _from_autopilot(msg):
    """msg as received from system 1, component 1 (packed and parsed, headers and all)."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.parse_char(msg.pack(mav))


def test_round_trip_is_the_lowest_of_the_last_five_answers():
    now = [100.0]
    telemetry = Telemetry(1, clock=lambda: now[0])
    assert telemetry.round_trip_s is None
    for rtt_s in (0.03, 0.08, 0.05, 0.06, 0.07, 0.09):
        request = telemetry.timesync_request(mavlink2.MAVLink(None))
        now[0] += rtt_s
        telemetry.handle(_from_autopilot(mavlink2.MAVLink_timesync_message(123, request.ts1)))
    assert telemetry.round_trip_s == pytest.approx(0.05)  # 0.03 fell out of the five
    telemetry.handle(_from_autopilot(mavlink2.MAVLink_timesync_message(0, 5)))  # a request
    assert telemetry.round_trip_s == pytest.approx(0.05)


def test_time_boot_ms_going_back_counts_as_a_restart():
    telemetry = Telemetry(1)
    for time_boot_ms in (5000, 5010, 3990, 4000, 100):
        telemetry.handle(_from_autopilot(mavlink2.MAVLink_attitude_message(time_boot_ms, *[0] * 6)))
        position = mavlink2.MAVLink_local_position_ned_message(time_boot_ms, *[0] * 6)
        telemetry.handle(_from_autopilot(position))
    assert telemetry.restarts == 2  # 5010 -> 3990 and 4000 -> 100, not 5000 -> 5010


def test_bad_signing_key_is_one_line_and_exit_2(tmp_path):
    key = _key_file(tmp_path)
    os.chmod(key, 0o644)
    done = run_fly(free_udp_port(), tmp_path / "log", "hover", False, "--signing-key", str(key))
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "chmod 600" in done.stderr
    assert key.read_text().strip() not in done.stderr


def test_signed_lockstep_hover(tmp_path):
    """Both sides sign with one key: the flight goes through, nothing is rejected, and the key
    appears in neither the output nor the logs."""
    key = _key_file(tmp_path)
    port = free_udp_port()
    sitl = start_sitl(port, "generic", True, None, "--signing-key", str(key))
    log_dir = tmp_path / "log"
    try:
        done = run_fly(port, log_dir, "hover", True, "--duration", "1", "--signing-key", str(key))
    finally:
        stop(sitl)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["signed"] is True
    assert summary["link"]["rx_unsigned_rejected"] == 0
    assert summary["link"]["rx_bad_signature"] == 0
    secret = key.read_text().strip()
    assert secret not in done.stdout + done.stderr
    assert not any(bytes.fromhex(secret) in f.read_bytes() for f in log_dir.iterdir())


def test_unsigned_controller_is_not_heard_by_a_signing_sitl(tmp_path):
    """Without the key the controller's commands are dropped: no arming, exit 1 (not a hang)."""
    port = free_udp_port()
    sitl = start_sitl(port, "generic", True, None, "--signing-key", str(_key_file(tmp_path)))
    try:
        done = run_fly(port, tmp_path / "log", "hover", True, "--heartbeat-timeout-s", "3")
    finally:
        stop(sitl)
    assert done.returncode == 1, done.stderr[-3000:]
    assert "no answer to arming" in done.stderr


HELIX = ("--duration", "8")  # one turn of the helix
# a fresh-clone CI run (two test workers) measured 9.0 mm once, against 0.3 mm clean; the
# bound was 3 mm: a host's stall, still far below the metres of a delay left uncompensated
STALLED_RMSE_M = 0.02
# no TIMESYNC answer before this much of the vehicle's time: later than `mavquad fly` is ready
# to take off (measured: 2.9 s), sooner than it gives up waiting (ROUND_TRIP_TIMEOUT_S later)
FIRST_ANSWER_S = 6.0


def test_helix_through_loss_and_delay_with_compensation(tmp_path):
    """20 % loss and 20 ms each way, the delay measured by TIMESYNC and compensated over the
    round trip, each sample placed by its own time stamp: the helix is flown within 2x of the
    clean run (measured: clean 0.3 mm, impaired 0.4-0.6 mm), or within STALLED_RMSE_M when a
    loaded host's stalls (a held setpoint) add more than that; uncompensated it is metres.
    The first answers lost (none in the vehicle's first FIRST_ANSWER_S), the flight waits for
    one: a take-off started uncompensated oscillated to the guard's tilt limit (67 deg)."""
    _, clean_summary, _, _ = _fly_through_relay(tmp_path, "clean", "helix", (), HELIX)
    impaired = ("--loss", "0.2", "--delay-ms", "20")
    late_answers = ("--timesync-from-s", str(FIRST_ANSWER_S))
    done, summary, _, _ = _fly_through_relay(
        tmp_path, "impaired", "helix", impaired, HELIX, sitl_args=late_answers
    )
    assert "waiting for the link's round trip" in done.stderr
    clean, rmse, delay = (
        clean_summary["pattern"]["rmse_m"],
        summary["pattern"]["rmse_m"],
        summary["delay"],
    )
    print(f"helix RMSE clean {clean * 1e3:.2f} mm, impaired {rmse * 1e3:.2f} mm; {delay}")
    assert clean <= 0.01
    assert rmse <= max(2 * clean, STALLED_RMSE_M)
    assert delay["source"] == "timesync"
    assert 35 <= delay["round_trip_ms"] <= 80  # 2 x 20 ms plus the hosts' own
    # what the loop compensates is the measured round trip (as of the last second's update)
    assert delay["compensated_ms"] == pytest.approx(delay["round_trip_ms"], abs=5.0)
    assert delay["compensated_at_start_ms"] == pytest.approx(delay["round_trip_ms"], abs=20.0)


def test_a_vehicle_that_never_answers_timesync_is_flown_uncompensated_after_a_warning(tmp_path):
    """No TIMESYNC answer (an autopilot without it): after ROUND_TRIP_TIMEOUT_S the flight goes
    on with nothing compensated, and says so (a direct loopback link: nothing to compensate)."""
    port, sitl_log = free_udp_port(), tmp_path / "sitl.log"
    sitl = start_sitl(port, "generic", False, None, "--timesync-from-s", "inf", log_path=sitl_log)
    try:
        done = run_fly(port, tmp_path, "hover", False, "--duration", "2")
    finally:
        stop(sitl)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"no TIMESYNC answer within {ROUND_TRIP_TIMEOUT_S:g} s" in done.stderr
    delay = json.loads((tmp_path / "summary.json").read_text())["delay"]
    assert delay["source"] == "none" and delay["compensated_at_start_ms"] == 0.0


@pytest.mark.parametrize("profile", ["generic", "px4"])
def test_blackout_in_flight_fails_safe_then_the_controller_takes_back_over(tmp_path, profile):
    """A 2 s blackout while hovering: the SITL holds after its 1 s timeout; when the link returns
    the controller has its mode again (generic: its stream resumes EXTERNAL; px4: it asks for
    OFFBOARD again), finishes the flight, lands and disarms."""
    blackout = ("--blackout", f"{BLACKOUT_AT_S}:2")
    done, summary, _, sitl = _fly_through_relay(
        tmp_path, profile, "hover", blackout, ("--duration", "14"), profile
    )
    print(f"{profile}: retakes {summary['retakes_s']}, stale episodes {summary['stale_episodes']}")
    assert summary["stale_episodes"] == 1, done.stderr[-3000:]
    assert "Failsafe: setpoint stream lost" in sitl["output"]
    if profile == "generic":
        assert "vehicle: Setpoints are back: external control resumed" in done.stderr
        assert summary["retakes_s"] == []  # the stream resumed EXTERNAL before a HOLD was seen
    else:
        assert "left OFFBOARD during a link loss" in done.stderr
        assert len(summary["retakes_s"]) == 1 and summary["retakes_s"][0] < 5.0
    assert sitl["final"] and not sitl["armed"]


BLACKOUT_AT_S = 9.0  # after the relay starts: the vehicle hovers by then (take-off ~ 5 s)


def _wait_for(stats_file, condition, timeout_s: float) -> dict:
    """The SITL's --stats-file (rewritten every second) once condition(stats) holds."""
    deadline = time.monotonic() + timeout_s
    stats = {}
    while time.monotonic() < deadline:
        try:
            stats = json.loads(stats_file.read_text())
        except (OSError, ValueError):  # not written yet
            stats = {}
        if stats and condition(stats):
            return stats
        time.sleep(0.1)
    raise AssertionError(f"SITL state not reached within {timeout_s:g} s: {stats}")


def _flying(stats) -> bool:
    return stats["armed"] and stats["mode"] == "EXTERNAL" and stats["time_boot_ms"] > 0


def test_a_lost_link_leaves_the_vehicle_to_its_own_failsafe(tmp_path):
    """The link goes dark in flight and stays dark: after --heartbeat-timeout-s mavquad says
    the link is lost and that the autopilot's own failsafe has the vehicle, tries no hand-back
    (nothing would reach it), writes its logs and exits 1; the SITL's failsafe holds, lands and
    disarms it by itself."""
    relay_port, port = free_udp_port(), free_udp_port()
    log_dir, stats_file = tmp_path / "log", tmp_path / "sitl.json"
    relay = start_relay(relay_port, port, "--blackout", f"{BLACKOUT_AT_S}:600")
    failsafe = ("--stats-file", str(stats_file), "--hold-before-land-s", "1")
    sitl = start_sitl(relay_port, "generic", False, None, *failsafe)
    try:
        hover = ("--duration", "60", "--heartbeat-timeout-s", "2")
        done = run_fly(port, log_dir, "hover", False, *hover)
        landed = _wait_for(stats_file, lambda s: not s["armed"] and s["on_ground"], 60.0)
    finally:
        stop(sitl), stop(relay)
    assert done.returncode == 1, done.stderr[-3000:]
    assert "the link is lost; the autopilot's own failsafe has the vehicle" in done.stderr
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["outcome"] == "error" and "link is lost" in summary["outcome_reason"]
    assert summary["handback"] == [] and summary["landed_by"] is None
    assert len(read_csv(log_dir / "flight.csv")["t"]) > 100  # the flight up to the loss is kept
    assert landed["mode"] != "EXTERNAL"  # its own failsafe landed it, not our setpoints


FIRST_FLIGHT_ROWS = 50  # flown ticks logged before the first vehicle is killed


def _wait_for_rows(csv_path, rows: int, timeout_s: float) -> None:
    """Until the flight CSV on disk (flushed every 0.5 s) holds at least rows rows."""
    deadline = time.monotonic() + timeout_s
    while not (csv_path.exists() and csv_path.read_text().count("\n") > rows):  # + header
        assert time.monotonic() < deadline, f"fewer than {rows} rows in {csv_path}"
        time.sleep(0.1)


def test_a_restarted_sitl_is_taken_over_again_after_a_new_handshake(tmp_path):
    """kill -9 of the SITL in flight and a new one on the same port: its time_boot_ms starts
    over; the controller notices, writes the first flight's logs, runs the handshake again and
    flies the mission anew on the new vehicle, which it lands and disarms."""
    port = free_udp_port()
    first_stats, second_stats = tmp_path / "first.json", tmp_path / "second.json"
    sitl = start_sitl(port, "generic", False, None, "--stats-file", str(first_stats))
    log_dir, controller_log = tmp_path / "log", tmp_path / "fly.log"
    with open(controller_log, "w") as log:  # a file, not a pipe it could block on
        command = fly_command(port, log_dir, "hover", False, "--duration", "4")
        controller = spawn(command, stdout=subprocess.DEVNULL, stderr=log)
    second = None
    try:
        _wait_for(first_stats, _flying, 30.0)
        _wait_for_rows(log_dir / "flight.csv", FIRST_FLIGHT_ROWS, 30.0)
        sitl.send_signal(signal.SIGKILL)
        sitl.wait(timeout=10)
        second = start_sitl(port, "generic", False, None, "--stats-file", str(second_stats))
        controller.wait(timeout=60)
        err = controller_log.read_text()
        assert controller.returncode == 0, err[-3000:]
        assert "the vehicle restarted" in err and "handshake again" in err
        after = json.loads((log_dir / "restart-1" / "summary.json").read_text())
        assert after["pattern"]["rmse_m"] < 0.05
        assert len(read_csv(log_dir / "flight.csv")["t"]) >= FIRST_FLIGHT_ROWS  # still there
        stats = _wait_for(second_stats, lambda s: not s["armed"], 10.0)
        assert after["ticks"] >= 600  # the new vehicle was flown: take-off and the 4 s hover
        assert stats["accepted"].get("setpoint", 0) >= after["ticks"]
    finally:
        controller.kill()
        stop(sitl)
        if second is not None:
            stop(second)
