"""A vehicle client: one autopilot over one MavLink, usable alone (as MAVSDK's `System`).

It does what any offboard program asks of an autopilot and knows nothing of flying: our own
HEARTBEAT and TIMESYNC requests, commands with their acks (`command_long`), flight modes, arming,
message streams and parameters.  What the vehicle tells lives in its `Telemetry` (the link's
callback).  A result is the MAV_RESULT of the final COMMAND_ACK, or None when none came: what
a refusal means is the caller's to decide.  `ParameterError` is this client's own error.
"""

from __future__ import annotations

import asyncio

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.commands import command_long
from mavquad.mavlink.link import MavLink
from mavquad.mavlink.telemetry import AUTOPILOT_COMPONENT, Telemetry

FORCE_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in the air
HEARTBEAT_PERIOD_S = 1.0
TIMESYNC_PERIOD_S = 1.0
TIMESYNC_FIRST_PERIOD_S = 0.2  # until one is answered: the delay is known before flying


class ParameterError(Exception):
    """A parameter the vehicle did not tell, or did not take."""


class VehicleClient:
    """Commands, modes, streams and parameters of the autopilot of system telemetry.system_id."""

    def __init__(self, link: MavLink, telemetry: Telemetry):
        self.link, self.telemetry = link, telemetry

    @property
    def system_id(self) -> int:
        return self.telemetry.system_id

    async def command(self, command: int, params=(), timeout_s: float = 3.0) -> int | None:
        """COMMAND_LONG, resent until acked or timeout_s; the result (None: unanswered)."""
        return await command_long(self.link, self.telemetry, command, params, timeout_s)

    async def set_mode(self, params: tuple[float, float], timeout_s: float) -> int | None:
        """DO_SET_MODE to a custom mode (param2, param3, as `mavquad.mavlink.autopilots`)."""
        return await self.command(
            mavlink2.MAV_CMD_DO_SET_MODE,
            (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *params),
            timeout_s,
        )

    async def arm(self, timeout_s: float) -> int | None:
        return await self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1,), timeout_s)

    async def disarm(self, timeout_s: float, force: bool = False) -> int | None:
        """Disarm; force: even in the air (the vehicle falls)."""
        params = (0, FORCE_DISARM) if force else (0,)
        return await self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, params, timeout_s)

    async def request_stream(self, message_id: int, rate_hz: float, timeout_s: float):
        """SET_MESSAGE_INTERVAL for message_id at rate_hz; its result (only a request)."""
        interval_us = 1e6 / rate_hz
        params = (message_id, interval_us)
        return await self.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, params, timeout_s)

    def request_stream_unanswered(self, message_id: int, rate_hz: float) -> None:
        """SET_MESSAGE_INTERVAL sent once, its answer not awaited (a vehicle that cannot
        stream it would answer the next request's wait with its refusal)."""
        self.link.send(
            self.link.mav.command_long_encode(
                self.system_id,
                AUTOPILOT_COMPONENT,
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                message_id,
                1e6 / rate_hz,
                *[0.0] * 5,
            )
        )

    async def read_parameters(self, names, timeout_s: float) -> dict[str, float]:
        """The values of those of names the vehicle tells within timeout_s (asked afresh)."""
        for name in names:
            self.telemetry.parameters.pop(name, None)
            self.link.send(
                self.link.mav.param_request_read_encode(
                    self.system_id, AUTOPILOT_COMPONENT, name.encode(), -1
                )
            )
        return await self.telemetry.wait_parameters(tuple(names), timeout_s)

    async def read_parameter(self, name: str, timeout_s: float) -> float | None:
        """One parameter's value as the vehicle tells it, None if it does not."""
        return (await self.read_parameters((name,), timeout_s)).get(name)

    async def set_parameter(self, name: str, value: float, timeout_s: float) -> None:
        """PARAM_SET as a 32-bit float; ParameterError unless the vehicle echoes value."""
        self.telemetry.parameters.pop(name, None)
        self.link.send(
            self.link.mav.param_set_encode(
                self.system_id,
                AUTOPILOT_COMPONENT,
                name.encode(),
                float(value),
                mavlink2.MAV_PARAM_TYPE_REAL32,
            )
        )
        told = await self.telemetry.wait_parameters((name,), timeout_s)
        if told.get(name) != value:
            raise ParameterError(f"setting {name} to {value:g} was not confirmed")

    async def heartbeats(self) -> None:
        """Our HEARTBEAT (an onboard controller) once a second, until cancelled."""
        msg = self.link.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink2.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink2.MAV_STATE_ACTIVE,
        )
        while True:
            self.link.send(msg)
            await asyncio.sleep(HEARTBEAT_PERIOD_S)

    async def timesync(self, on_round_trip) -> None:
        """A TIMESYNC request once a second (every TIMESYNC_FIRST_PERIOD_S until one is
        answered), until cancelled; on_round_trip(seconds or None) after each with the link's
        measured round trip (`Telemetry.round_trip_s`)."""
        while True:
            self.link.send(self.telemetry.timesync_request(self.link.mav))
            round_trip_s = self.telemetry.round_trip_s
            on_round_trip(round_trip_s)
            measured = round_trip_s is not None
            await asyncio.sleep(TIMESYNC_PERIOD_S if measured else TIMESYNC_FIRST_PERIOD_S)
