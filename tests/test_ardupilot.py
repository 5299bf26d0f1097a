"""`mavquad fly` against ArduCopter 4.6.2 SITL (../shared/ardupilot), started facing east.

One SITL boot serves the module (tests/autopilots.py boots it when the tests are collected):
a refusal while GUID_OPTIONS bit 3 is clear, a demo flight (take-off, step, helix, its own
LAND) that sets the bit with consent, flown with the default vehicle file (every user's first:
ArduPilot's "+" needs 26 % less thrust to hover than it says) and identified from, a flight
whose controller is killed in the air, and a take-over of the vehicle hovering on its own.
"""

from __future__ import annotations

import json
import math

import autopilots
import numpy as np
import pytest
from autopilots import ARDUPILOT
from pymavlink.dialects.v20 import common as mavlink2

pytestmark = [
    pytest.mark.autopilot,
    pytest.mark.slow,
    pytest.mark.skipif(ARDUPILOT.folder() is None, reason=ARDUPILOT.skip_reason()),
]
FLIGHT_TIMEOUT_S = 240.0  # a first flight waits ~42 s for the estimate after the boot
GUIDED_NOGPS = 20
START_HEADING_DEG = 90.0  # autopilots.ARDUPILOT_HOME


@pytest.fixture(scope="module")
def sitl():
    sitl = autopilots.take("ardupilot")
    yield sitl
    sitl.stop()


def set_guid_options(sitl, value: int) -> None:
    """Set GUID_OPTIONS on the vehicle (no flight running) and wait for its echo."""
    client = autopilots.observe(sitl)
    try:
        client.wait("HEARTBEAT", timeout=5.0)
        client.mav.param_set_send(1, 1, b"GUID_OPTIONS", value, mavlink2.MAV_PARAM_TYPE_INT8)
        client.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS", timeout=5.0)
        client.mav.param_request_read_send(1, 1, b"GUID_OPTIONS", -1)
        told = client.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS", timeout=5.0)
        assert told.param_value == value
    finally:
        client.close()


def test_clear_guid_options_refused_in_one_line(sitl, tmp_path):
    set_guid_options(sitl, 0)
    code, _, err = autopilots.finish(autopilots.fly(sitl, tmp_path), FLIGHT_TIMEOUT_S)
    assert code == 2, err
    assert (
        "mavquad: error: GUID_OPTIONS is 0: GUIDED_NOGPS needs bits 8 set (GUID_OPTIONS 8); "
        "set it, or pass --set-guid-options to let mavquad do it"
    ) in err.splitlines()
    assert "Arming motors" not in err


@pytest.fixture(scope="module")
def default_demo(sitl, tmp_path_factory):
    """The demo flown with the default vehicle file: its log folder, exit status, out, err."""
    set_guid_options(sitl, 0)
    log_dir = tmp_path_factory.mktemp("default-demo")
    proc = autopilots.fly(
        sitl, log_dir, "--trajectory", "demo", "--set-guid-options", vehicle="default"
    )
    return log_dir, *autopilots.finish(proc, FLIGHT_TIMEOUT_S)


def test_demo_flight_with_the_default_file_at_heading_90_lands_itself(sitl, default_demo):
    log_dir, code, out, err = default_demo
    assert code == 0, err
    assert "mavquad: set GUID_OPTIONS 0 -> 8" in err.splitlines()
    assert "mavquad: landing: LAND: MAV_RESULT_ACCEPTED" in err.splitlines()
    assert "mavquad: the autopilot landed and disarmed the vehicle" in err.splitlines()
    assert "refused" not in err
    summary = json.loads((log_dir / "summary.json").read_text())
    # learned in the take-off: MOT_THST_HOVER 0.369 against the file's 0.5 (measured 0.738)
    assert summary["hover_thrust_scale"] == pytest.approx(0.369 / 0.5, rel=0.05)
    flight = autopilots.metrics(log_dir)["flight"]
    # measured 0.015 m (take-off, step, helix; rates); the matched file 0.039 in earlier runs
    assert flight["rmse_m"] < 0.05, out
    log = np.genfromtxt(log_dir / "flight.csv", delimiter=",", names=True)
    # planned from the start heading, not north (measured 92.5 deg: the EKF is 2-4 deg off the
    # truth), and flown at its plan's (the step turns it by 7 deg); measured within 3.5 deg
    assert math.degrees(log["yaw_ref"][0]) == pytest.approx(START_HEADING_DEG, abs=5.0)
    assert np.degrees(np.abs(log["yaw"] - log["yaw_ref"])).max() < 8.0
    assert log["z"].min() < -1.5  # the helix climbs from the 1 m take-off
    client = autopilots.observe(sitl)
    try:
        heartbeat = client.wait("HEARTBEAT", timeout=5.0)
        assert not heartbeat.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        client.close()


def test_the_default_files_demo_identifies_the_vehicle_on_ardupilots_clock(default_demo):
    """Measured: hover share 0.3692 (MOT_THST_HOVER 0.369; the default file says 0.5), roll
    and pitch fits 0.87 with lags of 88-98 ms; ArduPilot's boot time is tens of seconds ahead
    of mavquad's clock."""
    log_dir, code, _, err = default_demo
    assert code == 0, err
    autopilots.check_identified(log_dir, ARDUPILOT, share_rel=0.03)


def test_killed_controller_leaves_it_level_holding_altitude(sitl, tmp_path):
    """GUID_TIMEOUT (3 s): ArduPilot levels and holds altitude in GUIDED_NOGPS, armed, until
    someone lands it; it is not lost."""
    autopilots.kill_once_hovering(sitl, tmp_path, FLIGHT_TIMEOUT_S)
    client = autopilots.observe(sitl)
    try:
        client.wait("HEARTBEAT", timeout=5.0)
        messages = client.collect(6.0)  # past GUID_TIMEOUT and the ~0.5 s it takes to level
        heartbeats = [m for m in messages if m.get_type() == "HEARTBEAT"]
        assert heartbeats and all(
            m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED and m.custom_mode == GUIDED_NOGPS
            for m in heartbeats
        )
        positions = [m for m in messages if m.get_type() == "LOCAL_POSITION_NED"]
        assert positions, "no LOCAL_POSITION_NED after the kill"
        altitudes = np.array([-m.z for m in positions])
        assert altitudes.min() > 0.6 and altitudes.max() < 1.4  # held near the 1 m hover
        level = [m for m in messages if m.get_type() == "ATTITUDE"][-20:]
        assert max(math.degrees(max(abs(m.roll), abs(m.pitch))) for m in level) < 2.0
        ack = client.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 9)  # LAND
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        client.wait(
            "HEARTBEAT",
            lambda m: not m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED,
            timeout=20.0,  # measured: 0.5 m/s from 1 m, disarmed 2.4 s after touchdown
        )
    finally:
        client.close()


LOITER, LAND = autopilots.ARDUPILOT_LOITER, autopilots.ARDUPILOT_LAND


def test_hovering_after_its_own_take_off_refused_then_taken_over(sitl, tmp_path):
    """GUIDED + NAV_TAKEOFF to 3 m, hovering: --takeover refuse leaves it so (exit 1); then
    mavquad takes it over (no take-off), flies the helix from there and hands it back to
    LOITER, still flying (exit 0); the altitude never drops more than MAX_DROP_M."""
    set_guid_options(sitl, 8)
    autopilots.take_off_own(sitl)
    drop_m, summary, err = autopilots.refused_then_taken_over(sitl, tmp_path)
    print(f"ArduPilot take-over: drop {drop_m * 1e3:.0f} mm, helix {summary['pattern']}")
    assert drop_m <= autopilots.MAX_DROP_M
    assert summary["pattern"]["rmse_m"] < 0.15
    assert "handed back: LOITER, still flying" in err
    client = autopilots.observe(sitl)
    try:
        beat = client.wait("HEARTBEAT", timeout=5.0)
        assert beat.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED and beat.custom_mode == LOITER
        assert client.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, LAND).result == 0
        client.wait(
            "HEARTBEAT",
            lambda m: not m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED,
            timeout=60.0,
        )
    finally:
        client.close()
