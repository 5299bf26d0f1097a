"""The loop rate checked before take-off (`mavquad.offboard.rate_check`): a rate whose period
the tick cannot fit is refused in one line, before any link is opened."""

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mavquad.offboard.rate_check import FALLBACK_SHARE_MAX, TICK_SHARE_MAX, TickCost

MAVQUAD = str(Path(sys.executable).parent / "mavquad")


def _closed_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("controller", ["mpc", "lqr"])
def test_a_rate_the_tick_cannot_fit_is_refused_before_any_link(tmp_path, controller):
    """5 kHz leaves a tick 0.2 ms, 0.1 ms of it the tick's: no Python tick fits (the LQR's
    takes ~0.5 ms, the MPC's ~1 ms here).  Without the check the flight would wait for a
    heartbeat that never comes, and say so instead."""
    log_dir = tmp_path / "log"
    argv = ["fly", "--connect", f"udpin:127.0.0.1:{_closed_udp_port()}", "--log", str(log_dir)]
    argv += ["--rate-hz", "5000", "--controller", controller, "--heartbeat-timeout-s", "0.5"]
    done = subprocess.run([MAVQUAD, *argv], capture_output=True, text=True, timeout=120)
    lines = done.stderr.splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith(
        f"mavquad: error: --rate-hz 5000 cannot be held here with the {controller}: "
    )
    assert "--lockstep (no deadlines), or --no-rate-check" in lines[0]
    assert not log_dir.exists()


def test_the_verdict_is_the_tick_p99_against_its_share_of_the_period_and_the_fallbacks():
    budget_ms = TICK_SHARE_MAX * 10.0  # at 100 Hz
    assert TickCost(100.0, 1.0, 0.99 * budget_ms, 0, 300).fits
    assert not TickCost(100.0, 1.0, 1.01 * budget_ms, 0, 300).fits
    allowed = int(FALLBACK_SHARE_MAX * 300)
    assert TickCost(100.0, 1.0, 1.0, allowed, 300).fits
    assert not TickCost(100.0, 1.0, 1.0, allowed + 1, 300).fits
    assert TickCost(100.0, 1.0, 1.5, 0, 300).fitting_rate_hz == pytest.approx(
        TICK_SHARE_MAX / 1.5e-3
    )
