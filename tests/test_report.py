"""`mavquad report`: a table and fly's lines from a log folder, or a flight rebuilt from a .tlog."""

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.analysis.report import flight_lines, metrics_table, report, report_text
from mavquad.analysis.tlog import read_tlog

MAVQUAD = str(Path(sys.executable).parent / "mavquad")
OFFSET_M = 0.01  # north of the position setpoint, all along


def write_tlog(
    path: Path, samples: int = 50, back_at: int | None = None, other: bool = False
) -> Path:
    """An autopilot's tlog, real MAVLink 2 frames with tlog timestamps: 50 Hz positions 10 mm
    north of a POSITION_TARGET_LOCAL_NED (position and yaw) from the 6th sample on; roll 0.1 rad.
    other: another vehicle's (system 7, booted 1 s later) ATTITUDE and LOCAL_POSITION_NED,
    5 m away, after each sample."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    neighbour = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    frames = []
    for i in range(samples):
        boot_ms = 1000 + 20 * i if back_at is None or i < back_at else 20 * i
        frames.append(mav.attitude_encode(boot_ms, 0.1, 0.0, 0.2, 0.0, 0.0, 0.0))
        if i >= 5:
            frames.append(
                mavlink2.MAVLink_position_target_local_ned_message(
                    boot_ms, 1, 0b100111111000, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0
                )
            )
        frames.append(mav.local_position_ned_encode(boot_ms, 1.0 + OFFSET_M, 2.0, -3.0, 0, 0, 0))
        if other:
            frames.append((neighbour.attitude_encode(20 * i, 0.5, 0, 0, 0, 0, 0), neighbour))
            frames.append(
                (neighbour.local_position_ned_encode(20 * i, 6.0, 2, -3, 0, 0, 0), neighbour)
            )
    with path.open("wb") as f:
        for i, frame in enumerate(frames):
            frame, packer = frame if isinstance(frame, tuple) else (frame, mav)
            f.write(struct.pack(">Q", 1_700_000_000_000_000 + 1000 * i) + frame.pack(packer))
    return path


def test_tlog_rebuilt_from_positions_attitude_and_setpoints(tmp_path):
    log = read_tlog(write_tlog(tmp_path / "px4.tlog"))
    assert len(log["t"]) == 45  # from the first setpoint on
    assert log["t"][0] == 0.0 and np.allclose(np.diff(log["t"]), 0.02)
    assert np.allclose(log["x"] - log["x_ref"], OFFSET_M)
    assert np.allclose(log["roll"], 0.1) and np.allclose(log["yaw_ref"], 0.0)
    assert "roll_ref" not in log  # no attitude setpoints in it


def test_another_vehicles_messages_on_the_link_are_not_the_flight(tmp_path):
    """Its clock goes back against the vehicle's (read together: a restart at the 1st sample)."""
    log = read_tlog(write_tlog(tmp_path / "two.tlog", other=True))
    clean = read_tlog(write_tlog(tmp_path / "px4.tlog"))
    assert log.keys() == clean.keys()
    assert all(np.array_equal(log[k], clean[k]) for k in log)


def test_a_setpoint_to_all_systems_names_no_vehicle(tmp_path):
    """A GCS's SET_POSITION_TARGET_LOCAL_NED to system 0 first: the vehicle is the positions'."""
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    to_all = gcs.set_position_target_local_ned_encode(0, 0, 0, 1, 0xFFF, *[0.0] * 11)  # all ignored
    body = write_tlog(tmp_path / "two.tlog", other=True).read_bytes()
    path = tmp_path / "broadcast.tlog"
    path.write_bytes(struct.pack(">Q", 1_699_999_999_000_000) + to_all.pack(gcs) + body)
    log = read_tlog(path)
    assert np.allclose(log["x"] - log["x_ref"], OFFSET_M)


def test_tlog_ends_where_the_vehicle_restarted(tmp_path):
    log = read_tlog(write_tlog(tmp_path / "restart.tlog", back_at=30))
    assert len(log["t"]) == 25


def test_report_of_tlog_only_folder(tmp_path):
    write_tlog(tmp_path / "flight.tlog")
    done = subprocess.run([MAVQUAD, "report", str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "no summary.json" in done.stdout
    rmse_line = next(line for line in done.stdout.splitlines() if "tracking RMSE" in line)
    assert rmse_line.split()[-2:] == ["10.0", "mm"]
    machine = subprocess.run([MAVQUAD, "report", "--json", str(tmp_path)], capture_output=True)
    assert (
        json.loads(machine.stdout)["flight"]["rmse_m"]
        == json.loads((tmp_path / "metrics.json").read_text())["flight"]["rmse_m"]
    )


def test_table_rounds_and_says_what_is_missing():
    table = metrics_table(
        {"mpc": {"rmse_m": 0.012345678901234567, "solve_ms": {"p50": 0.3333333}}, "lqr": {}}
    )
    lines = table.splitlines()
    assert lines[0].split() == ["mpc", "lqr"]
    assert next(x for x in lines if x.startswith("tracking RMSE")).split()[2:] == [
        "12.3",
        "mm",
        "n/a",
    ]
    assert "0.33 ms" in table and "0.3333333" not in table


def test_fly_lines_from_summary_and_partial_summaries(tmp_path):
    summary = {
        "trajectory": "step",
        "controller": "mpc",
        "flown_s": 12.34,
        "wall_s": 12.5,
        "rate_hz": 100.0,
        "ticks": 1234,
        "missed_deadlines": 2,
        "deadline_share": 0.9984,
        "tick_late_ms": {"p99": 0.5},
        "pattern": {"rmse_m": 0.0123, "max_error_m": 0.05},
        "step": {"x": {"rise_s": 0.6, "settle_s": 1.1, "overshoot_pct": 0.9}},
    }
    lines = flight_lines(summary)
    assert lines[0].startswith("flew 12.3 s in 12.5 s at 100 Hz: 1234 ticks, 2 missed")
    assert "99.8 % on time" in lines[0]
    assert lines[1] == "step alone (take-off and landing left out): RMSE 12.3 mm, max error 50.0 mm"
    assert lines[2] == "step x: rise 0.60 s, settle 1.10 s, overshoot 0.90 %"
    assert flight_lines({"trajectory": "hover"}) == []
    (tmp_path / "summary.json").write_text(json.dumps({"trajectory": "hover"}))
    text = report_text(tmp_path, {"flight": {}}).splitlines()
    assert text[:2] == [f"{tmp_path}: hover", "no position reference in flight: no tracking error"]


def test_report_writes_metrics_json(tmp_path):
    write_tlog(tmp_path / "flight.tlog")
    metrics = report(tmp_path)
    assert metrics == json.loads((tmp_path / "metrics.json").read_text())
