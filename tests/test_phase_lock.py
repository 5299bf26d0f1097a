"""The real-time loop ticks at the vehicle's sample period whatever befalls the samples: lost
ones, a host's stalls, pairs that come half a period apart.  Its period is measured from the
samples' arrivals and time stamps.  Learned from the wrapped phase error instead (a
second-order lock), it slipped toward its 5 % limit in 5 of 55 runs by hand of
tests/test_fly_faults.py's helix through 20 % loss (13 mm off against 0.5): mavquad-sitl sends
its position half a period after its attitude, so that a lost partner makes a sample arrive
half a period off, where the wrapped error flips sign.

A vehicle thread streams samples through a real loopback socket on the wall clock; the loop
idles (it is never started), locking to them as in flight.
"""

from __future__ import annotations

import asyncio
import random
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.control.config import ControllerConfig
from mavquad.core.vehicle import load_vehicle
from mavquad.mavlink.link import MavLink
from mavquad.mavlink.telemetry import Telemetry
from mavquad.offboard.loop import ControlLoop
from mavquad.planning.trajectories import SmoothMove

# timing: beside the two-worker suite the vehicle thread's late sends moved the measure by 1 %
pytestmark = pytest.mark.alone
AUTOPILOT = mavlink2.MAVLink(None, 1, 1)
PLAN = SmoothMove([0, 0, 0], [0, 0, -1], 2.0)  # never started: the loop only idles
RUN_S = 6.0
WATCH_S = 3.0  # the last of it: the measure's span (200 samples, 2 s) full and settled by then


class IdleOutput:
    """Counts the idle commands sent; every stall_every-th holds the event loop stall_s (a
    host's stall, or a slow tick)."""

    thrust_scale = 1.0

    def __init__(self, stall_every: int, stall_s: float):
        self.sent = 0
        self.stall_every, self.stall_s = stall_every, stall_s

    def send_idle(self, yaw_rad: float, time_us: int) -> None:
        self.sent += 1
        if self.sent % self.stall_every == 0:
            time.sleep(self.stall_s)


def stream(port: int, period_s: float, loss: float, seed: int, stop: threading.Event) -> None:
    """ATTITUDE and LOCAL_POSITION_NED every period_s of wall time, stamped 10 ms apart on the
    vehicle's clock (as asked for), the position half a period after the attitude as
    mavquad-sitl sends them, each message lost with probability loss, until stop.  A sample
    pairs the two as they come, stamped by the later: with a partner lost, the pair is one the
    other way round, its arrival half a period off the others' and its gap from the one before
    halfway between two counts of periods."""
    sock, rng = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), random.Random(seed)
    start, index = time.monotonic(), 0
    while not stop.is_set():
        index += 1
        ms = index * 10
        for half, msg in enumerate(
            (
                AUTOPILOT.attitude_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                AUTOPILOT.local_position_ned_encode(ms + 5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            )
        ):
            time.sleep(max(0.0, start + (index + half / 2) * period_s - time.monotonic()))
            if rng.random() >= loss:
                sock.sendto(msg.pack(AUTOPILOT), ("127.0.0.1", port))
    sock.close()


def locked_period_s(period_s: float, loss: float, seed: int) -> list[float]:
    """The loop's period every 10 ms in the last WATCH_S of RUN_S of a vehicle streaming
    every period_s (wall) with loss, the event loop stalled 60 ms every 50 ticks."""

    async def scenario():
        link = await MavLink.open("udpin:127.0.0.1:0", 1, mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER)
        telemetry = Telemetry(1)
        link.on_message(telemetry.handle)
        stop = threading.Event()
        args = (link.local_address[1], period_s, loss, seed, stop)
        vehicle = threading.Thread(target=stream, args=args, daemon=True)
        vehicle.start()
        try:
            await telemetry.wait_sample(2.0)
            config = ControllerConfig(rate_hz=100.0)
            loop = ControlLoop(
                telemetry, IdleOutput(50, 0.06), load_vehicle("default"), config, PLAN
            )
            task = asyncio.create_task(loop.run())
            await asyncio.sleep(RUN_S - WATCH_S)
            periods_s = []
            for _ in range(round(WATCH_S / 0.01)):
                periods_s.append(loop.tick_period_s)
                await asyncio.sleep(0.01)
            loop.stop()
            await task
            return periods_s
        finally:
            stop.set()
            vehicle.join(2.0)
            await link.close()

    return asyncio.run(scenario())


@pytest.mark.parametrize(("period_s", "seed"), [(0.0097, 1), (0.0100, 2), (0.0103, 3)])
def test_the_loop_ticks_at_the_samples_period_through_loss_and_stalls(period_s, seed):
    """20 % of each message lost, a 60 ms stall every 50 ticks: the loop's period within 0.21 %
    of the vehicle's at every tick of the last 3 s, nine runs by hand (seeds 1-23).  Measured
    from the span's very ends instead of its least late samples, a stalled sample at the
    span's start moved it by 2.0 % in one of those nine (0.14-0.46 % in the others; 1.0 %
    twice in CI, at the run's end); off by 1.8-2.3 % with the second-order lock, 3 % locked to
    the phase alone, 1.6-5.3 % with each gap's periods rounded half to even."""
    periods_s = locked_period_s(period_s, 0.2, seed)
    worst = max(periods_s, key=lambda p: abs(p - period_s))
    assert worst == pytest.approx(period_s, rel=0.006)
