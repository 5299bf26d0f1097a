"""`mavquad fly` against PX4 1.15 SITL with SIH physics (../shared/px4), EKF2 height from SIH's
range finder (tests/autopilots.py PX4_OVERRIDES).

One SITL boot serves the module: a demo flight (take-off, step, helix, AUTO.LAND, which
disarms by itself) and a flight whose controller is killed in the air (COM_OF_LOSS_T: PX4
fails safe and lands by itself).
"""

from __future__ import annotations

import signal
import time

import autopilots
import numpy as np
import pytest
from autopilots import PX4
from pymavlink.dialects.v20 import common as mavlink2

pytestmark = [
    pytest.mark.autopilot,
    pytest.mark.slow,
    pytest.mark.skipif(PX4.folder() is None, reason=PX4.skip_reason()),
]
FLIGHT_TIMEOUT_S = 240.0  # readiness: ~25 s after the boot, 5-15 s again after a landing
OFFBOARD = 6 << 16  # HEARTBEAT custom_mode, main mode 6
_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.fixture(scope="module")
def sitl():
    sitl = autopilots.take("px4")
    yield sitl
    sitl.stop()


def heartbeat(client, condition=lambda m: True, timeout: float = 5.0):
    """The next HEARTBEAT of the autopilot (PX4 also relays others') meeting condition."""
    return client.wait(
        "HEARTBEAT",
        lambda m: m.get_srcSystem() == PX4.system_id and m.get_srcComponent() == 1 and condition(m),
        timeout=timeout,
    )


def test_demo_flight_lands_itself(sitl, tmp_path):
    proc = autopilots.fly(sitl, tmp_path, "--trajectory", "demo")
    code, out, err = autopilots.finish(proc, FLIGHT_TIMEOUT_S)
    assert code == 0, err
    assert "mavquad: landing: AUTO.LAND: MAV_RESULT_ACCEPTED" in err.splitlines()
    assert "mavquad: the autopilot landed and disarmed the vehicle" in err.splitlines()
    assert "refused" not in err
    flight = autopilots.metrics(tmp_path)["flight"]
    assert flight["rmse_m"] < 0.22, out  # measured 0.074 m (take-off, step, helix; rates)
    log = np.genfromtxt(tmp_path / "flight.csv", delimiter=",", names=True)
    assert log["z"].min() < -1.5  # the helix climbs from the 1 m take-off
    client = autopilots.observe(sitl)
    try:
        assert not heartbeat(client).base_mode & _ARMED
    finally:
        client.close()


def test_killed_controller_fails_safe_and_lands(sitl, tmp_path):
    """No setpoint for COM_OF_LOSS_T (1 s): PX4 leaves OFFBOARD, descends, lands and disarms."""
    proc = autopilots.fly(sitl, tmp_path, "--trajectory", "hover", "--duration", "60")
    deadline = time.monotonic() + FLIGHT_TIMEOUT_S
    while not autopilots.hovering(tmp_path / "flight.csv"):
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, "never hovered"
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    proc.communicate()
    client = autopilots.observe(sitl)
    try:
        # measured: out of OFFBOARD (POSCTL, CRITICAL) 1.5 s after the last setpoint
        failsafe = heartbeat(client, lambda m: m.custom_mode != OFFBOARD, timeout=5.0)
        assert failsafe.base_mode & _ARMED
        assert time.monotonic() - killed < 5.0
        # measured: touchdown 4.5 s, disarmed 8.6 s after the stop
        heartbeat(client, lambda m: not m.base_mode & _ARMED, timeout=25.0)
        position = client.wait("LOCAL_POSITION_NED", timeout=2.0)
        assert abs(position.z) < 0.3  # down on the ground, not lost
    finally:
        client.close()
