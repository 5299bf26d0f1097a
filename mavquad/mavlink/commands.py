"""COMMAND_LONG to the autopilot, resent with backoff until its COMMAND_ACK arrives."""

from __future__ import annotations

import asyncio
import time

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.link import MavLink
from mavquad.mavlink.telemetry import AUTOPILOT_COMPONENT, Telemetry

FIRST_RETRY_S = 0.25  # the first resend comes this soon
MAX_RETRY_S = 0.5  # then one every half second, so a lossy link keeps trying (MAVSDK: 0.5 s)


def result_name(result: int | None) -> str:
    """MAV_RESULT_ACCEPTED and friends, for messages ("no answer" for None)."""
    if result is None:
        return "no answer"
    entry = mavlink2.enums["MAV_RESULT"].get(result)
    return entry.name if entry else f"MAV_RESULT {result}"


async def command_long(
    link: MavLink, telemetry: Telemetry, command: int, params=(), timeout_s: float = 3.0
) -> int | None:
    """Send command (up to 7 params) and return the result of its final ACK, or None if none
    arrived within timeout_s.  Resends after FIRST_RETRY_S, then every MAX_RETRY_S, counting
    confirmation; an IN_PROGRESS ack only keeps it waiting."""
    padded = [float(p) for p in params] + [0.0] * (7 - len(params))
    deadline = time.monotonic() + timeout_s
    wait_s = FIRST_RETRY_S
    for confirmation in range(256):
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        waiter = telemetry.expect_ack(command)
        link.send(
            link.mav.command_long_encode(
                telemetry.system_id, AUTOPILOT_COMPONENT, command, confirmation, *padded
            )
        )
        try:
            async with asyncio.timeout(min(wait_s, left)):
                while (ack := await waiter).result == mavlink2.MAV_RESULT_IN_PROGRESS:
                    waiter = telemetry.expect_ack(command)
            return ack.result
        except TimeoutError:
            wait_s = MAX_RETRY_S
    return None
