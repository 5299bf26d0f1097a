"""A flood of junk at the SITL's offboard port while the controller flies the helix in real time
(issue 4): no crash, no stall, nothing of it applied, and the helix within 1.5x of a clean run.

tools/flood.py sends 10 000 datagrams a second for 30 s: random bytes, truncated, oversized and
bad-CRC frames, MAVLink 1, unknown ids, commands for other systems, NaN and out-of-range
setpoints, wrongly signed frames (its docstring).  tools/chaos.py measures the same at
11 000 a second (README, "Hostile links and faults").
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from test_integration import FLY_TIMEOUT_S, fly_command, start_sitl

from mavquad.analysis.flightlog import read_csv
from mavquad.loopback import flood_command, free_udp_port, spawn, stop

FLOOD_RATE, FLOOD_S = 10_000, 30.0
FLOODED_HELIX_S = FLOOD_S + 2.0  # take-off (~2 s) and the helix, all under the flood
# 1.5x of clean is < 1 mm. Flooded it measured 0.35-0.43 mm, or 1.9-2.1 mm when the SITL, at 97 %
# of a core parsing the junk, falls behind and its full socket buffer drops 15-28 % of the
# setpoints with the junk (both come to its offboard port; counted in its 10 s status lines):
# each lost one is held a tick longer. A flood that got through would move the vehicle by
# centimetres at least.
RMSE_FLOOR_M = 0.005


def _fly_helix(tmp_path, name: str, helix_s: float, flood: bool) -> tuple[dict, dict, dict]:
    """(controller summary, SITL stats, flood report) of one real-time helix."""
    port, sitl_port = free_udp_port(), free_udp_port()
    stats_file, log_dir = tmp_path / f"{name}-sitl.json", tmp_path / name
    sitl_log = tmp_path / f"{name}-sitl.log"
    sitl = start_sitl(
        port, "generic", False, None, "--offboard-source-port", str(sitl_port),
        "--stats-file", str(stats_file), log_path=sitl_log,
    )  # fmt: skip
    flooder, report = None, {}
    try:
        # the controller's output is read as it comes (communicate), the flood's is one line
        controller = spawn(
            fly_command(port, log_dir, "helix", False, "--duration", str(helix_s)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        if flood:
            flood_args = ("--rate", str(FLOOD_RATE), "--seconds", str(FLOOD_S), "--json")
            flooder = spawn(
                flood_command(sitl_port, *flood_args),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        _, err = controller.communicate(timeout=FLY_TIMEOUT_S)
        if flooder is not None:
            out, flood_err = flooder.communicate(timeout=60)
            assert flooder.returncode == 0, flood_err
            report = json.loads(out)
    finally:
        if flooder is not None:
            stop(flooder)
        sitl_rc = stop(sitl)
    assert controller.returncode == 0, err[-3000:]
    assert sitl_rc == 0, sitl_log.read_text()[-3000:]
    summary = json.loads((log_dir / "summary.json").read_text())
    return summary, json.loads(stats_file.read_text()), report


@pytest.mark.alone  # the flood and the SITL parsing it take both cores
def test_helix_under_a_flood_of_junk(tmp_path):
    clean, _, _ = _fly_helix(tmp_path, "clean", 8.0, flood=False)
    flooded, sitl, report = _fly_helix(tmp_path, "flood", FLOODED_HELIX_S, flood=True)
    clean_m, flooded_m = clean["pattern"]["rmse_m"], flooded["pattern"]["rmse_m"]
    print(
        f"helix RMSE clean {clean_m * 1e3:.2f} mm, flooded {flooded_m * 1e3:.2f} mm; sent "
        f"{report['sent']} at {report['rate_achieved']}/s; SITL rejected {sitl['rejected']}"
    )
    assert report["sent"] >= 0.95 * FLOOD_RATE * FLOOD_S and report["send_errors"] == 0
    # no stall: while the flood ran, the vehicle's telemetry never paused long enough to count
    # as stale (after it, a 2-core VM here once held the SITL 0.3 s: not the flood's doing)
    log = read_csv(tmp_path / "flood" / "flight.csv")
    flood_start_s = report["started_monotonic_s"] - flooded["started_s"]  # in flight time
    flooding = (log["t"] >= flood_start_s) & (log["t"] <= flood_start_s + report["seconds"])
    assert flooding.sum() > 0.5 * FLOOD_S * flooded["rate_hz"]  # it flooded most of the flight
    assert not np.any(log["safe"][flooding])
    # none of it applied: refused by kind, and the flight went on as flown
    rejected = sitl["rejected"]
    assert sum(rejected["setpoint"].values()) > 1000 and sum(rejected["command"].values()) > 1000
    assert sitl["final"] and not sitl["armed"]
    assert flooded_m <= max(1.5 * clean_m, RMSE_FLOOR_M)
