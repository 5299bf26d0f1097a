"""A backlog of telemetry on the link is handled before a tick, so the tick answers the newest
sample (the 250 Hz real-time flights lost to "the vehicle's estimate jumped").

asyncio reads one datagram per socket per event-loop iteration, and a task woken by a sample
resumes before the next datagram is read.  After the event loop was held up (building a plan
at `start` holds it 0.1-0.3 s) the loop used to answer the backlog's oldest sample, one sample
per tick; at 250 Hz a tick on a sample 40+ ticks old costs more than a period to predict, so
the backlog only grew (measured: samples 200-800 ms old within a second of take-off).

The samples come through a real loopback socket and `MavLink`, as in flight; nothing here
waits on the wall clock to decide the outcome: the backlog sits in the socket's buffer.
"""

from __future__ import annotations

import asyncio
import socket
import time

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.control.config import ControllerConfig
from mavquad.core.vehicle import load_vehicle
from mavquad.mavlink.link import MavLink
from mavquad.mavlink.telemetry import Telemetry
from mavquad.offboard.loop import ControlLoop
from mavquad.planning.trajectories import SmoothMove

VEHICLE = load_vehicle("default")
AUTOPILOT = mavlink2.MAVLink(None, 1, 1)
PERIOD_MS = 4  # 250 Hz
PLAN = SmoothMove([0, 0, 0], [0, 0, -1], 2.0)  # never started: the loop only idles


def yaw_of(index: int) -> float:
    """Sample index's yaw: what the idle command it is answered with carries."""
    return 0.001 * index


def index_of(yaw_rad: float) -> int:
    return round(yaw_rad / 0.001)  # ATTITUDE carries float32


class Vehicle:
    """Sends samples (ATTITUDE + LOCAL_POSITION_NED of one time) to a link's port."""

    def __init__(self, port: int):
        self.port = port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, index: int) -> None:
        ms = index * PERIOD_MS
        for msg in (
            AUTOPILOT.attitude_encode(ms, 0.0, 0.0, yaw_of(index), 0.0, 0.0, 0.0),
            AUTOPILOT.local_position_ned_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        ):
            self.sock.sendto(msg.pack(AUTOPILOT), ("127.0.0.1", self.port))


class IdleOutput:
    """Records the sample index of each idle command the loop sends (it runs no controller);
    hold(tick) is called after each, with the count of those sent."""

    thrust_scale = 1.0

    def __init__(self, hold):
        self.answered: list[int] = []
        self.hold = hold

    def send_idle(self, yaw_rad: float, time_us: int) -> None:
        self.answered.append(index_of(yaw_rad))
        self.hold(len(self.answered))


async def _listening() -> tuple[MavLink, Telemetry, Vehicle]:
    link = await MavLink.open("udpin:127.0.0.1:0", 1, mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER)
    telemetry = Telemetry(1)
    link.on_message(telemetry.handle)
    return link, telemetry, Vehicle(link.local_address[1])


def test_drain_handles_every_sample_already_waiting():
    async def scenario():
        link, telemetry, vehicle = await _listening()
        try:
            # 200 datagrams queued before the event loop reads any (a default 212 kB receive
            # buffer holds ~256 of these)
            for index in range(1, 101):
                vehicle.send(index)
            first = await telemetry.wait_sample(1.0)
            await telemetry.drain(1.0)
            return first.time_boot_ms, telemetry.sample.time_boot_ms
        finally:
            await link.close()

    first_ms, latest_ms = asyncio.run(scenario())
    assert first_ms < 100 * PERIOD_MS  # the wait alone stops at the backlog's oldest
    assert latest_ms == 100 * PERIOD_MS


def test_drain_returns_at_once_on_an_empty_link():
    async def scenario():
        link, telemetry, _ = await _listening()
        try:
            started = time.monotonic()
            await telemetry.drain(5.0)
            return time.monotonic() - started
        finally:
            await link.close()

    assert asyncio.run(scenario()) < 1.0  # against its 5 s budget: it did not spend it


def test_the_tick_after_a_slow_one_answers_the_newest_sample():
    """A tick holds the event loop up (as building a plan at `start` does, or a tick on an old
    sample) while the vehicle streams on: the next tick answers the newest sample, not the
    oldest of the backlog."""
    backlog, slow_tick = 10, 5  # 20 datagrams: read in well under a period

    async def scenario():
        link, telemetry, vehicle = await _listening()

        def hold(sent: int) -> None:
            if sent == slow_tick:
                for index in range(1, backlog + 1):
                    vehicle.send(index)
                time.sleep(0.05)  # under STALE_S: sample 0 is still fresh

        try:
            vehicle.send(0)
            await telemetry.wait_sample(1.0)
            output = IdleOutput(hold)
            loop = ControlLoop(telemetry, output, VEHICLE, ControllerConfig(rate_hz=250.0), PLAN)
            task = asyncio.create_task(loop.run())
            async with asyncio.timeout(5.0):  # a loop that stops ticking fails, never hangs
                while len(output.answered) <= slow_tick:
                    await asyncio.sleep(0.01)
            loop.stop()
            await task
            return output.answered
        finally:
            await link.close()

    answered = asyncio.run(scenario())
    assert set(answered[:slow_tick]) == {0}, answered
    assert answered[slow_tick] == backlog, answered  # without draining: 1, the backlog's oldest
