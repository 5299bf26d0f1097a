"""The hand-back ladder: land and disarm the vehicle, whatever its autopilot does.

When a flight ends (its pattern flown on an autopilot that lands itself, a guard trip, an
error, a second signal) the supervisor (`mavquad.offboard.flight.Flight`) stops commanding and
climbs this ladder: the autopilot's hold mode to brake (a hand-back), then its LAND (LAND_TRIES,
each answered within LAND_ANSWER_S, backoff doubling from LAND_BACKOFF_S), waiting for it to
land and disarm the vehicle (on the ground and still armed LANDED_TIMEOUT_S later: disarmed);
LAND refused, unanswered or not landing: our own controller lands it from where it is and
disarms on the ground (forced, if the autopilot refuses while our landing rests it there);
that failing too, LAND again every LAND_RETRY_S.  It returns only once
the vehicle is disarmed: SIGQUIT and a lost link end it sooner, raised by the supervisor's
waits (`Waits.watch_for`).
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.client import VehicleClient
from mavquad.mavlink.commands import result_name
from mavquad.mavlink.telemetry import Telemetry
from mavquad.offboard.errors import FlightError
from mavquad.offboard.loop import ControlLoop
from mavquad.offboard.outputs import Autopilot
from mavquad.offboard.states import State, StateLog
from mavquad.planning.trajectories import Sequence, landing_segment

HOLD_S = 1.0  # time in the autopilot's hold mode to brake, before its LAND
LAND_TRIES = 3
LAND_ANSWER_S = 2.0
LAND_BACKOFF_S = 0.5
LAND_RETRY_S = 5.0
HANDBACK_LAND_TIMEOUT_S = 60.0  # for the autopilot to land and disarm (PX4 SIH: ~20 s)
LANDED_TIMEOUT_S = 5.0  # on the ground and still armed this long: disarm
OWN_LANDING_TIMEOUT_S = 30.0  # for our landing to touch down once the offboard mode is ours
ARM_TIMEOUT_S = 3.5  # to arm or disarm: 8 tries (0.25 s, then every 0.5 s); on a link losing
# 20 % each way one try in three goes unanswered, and all eight about once in 3000


class Waits(Protocol):
    """What the ladder needs of its supervisor: watchful waits (SIGQUIT and a lost link raise
    from them), the disarm (FlightError if refused), and a place to say each step."""

    async def watch_for(self, timeout_s: float, condition: Callable[[], bool]) -> bool: ...

    async def disarm(self, force: bool, patience_s: float = 0.0) -> None: ...

    def step(self, text: str) -> None: ...


@dataclass(frozen=True)
class OwnLanding:
    """What our own landing needs: the control loop, how to run it again, how to take the
    offboard mode (raising on refusal), and how many ticks to stream before that."""

    loop: ControlLoop
    start_loop: Callable[[], None]
    take_mode: Callable[[], Awaitable[None]]  # FlightError if refused
    prestream_ticks: int


def never() -> bool:
    """A condition that never comes: `Waits.watch_for` then just waits, watchfully."""
    return False


class HandBack:
    """One climb of the ladder; `phase` is what the status line shows meanwhile."""

    def __init__(
        self,
        waits: Waits,
        client: VehicleClient,
        telemetry: Telemetry,
        autopilot: Autopilot,
        states: StateLog,
        ground_z_ned: float,
        own: OwnLanding | None,
    ):
        self.waits, self.client, self.telemetry = waits, client, telemetry
        self.autopilot, self.states = autopilot, states
        self.ground_z_ned, self.own = ground_z_ned, own
        self.phase: str | None = None

    async def hand_back(self, hold: bool) -> str:
        """The autopilot's hold mode (if hold) to brake, then `land`; who landed it."""
        ap = self.autopilot
        self.states.enter(State.HANDED_BACK, ap.hold_name if hold else ap.land_name)
        if hold:
            result = await self.client.set_mode(ap.hold_params, LAND_ANSWER_S)
            self.waits.step(f"handing back: {ap.hold_name}: {result_name(result)}")
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                await self.waits.watch_for(HOLD_S, never)
        return await self.land("handing back", HANDBACK_LAND_TIMEOUT_S)

    async def land(self, why: str, timeout_s: float) -> str:
        """The autopilot's LAND, else our own landing, else its LAND again every LAND_RETRY_S;
        returns once disarmed: "autopilot" or "mavquad", whichever landed it."""
        self.states.enter(State.LANDING, why)
        if await self._autopilot_lands(why, timeout_s):
            return self._done("autopilot")
        if await self._land_ourselves():
            return self._done("mavquad")
        self.waits.step(
            f"still armed: {self.autopilot.land_name} again every {LAND_RETRY_S:g} s until it "
            "disarms (SIGQUIT: emergency stop)"
        )
        while not await self._autopilot_lands(why, timeout_s):
            await self.waits.watch_for(LAND_RETRY_S, lambda: not self.telemetry.armed)
        return self._done("autopilot")

    def _done(self, landed_by: str) -> str:
        self.states.enter(State.DONE, "landed and disarmed")
        return landed_by

    async def _autopilot_lands(self, why: str, timeout_s: float) -> bool:
        """Switch to the autopilot's LAND (LAND_TRIES, with backoff) and wait for it to disarm
        the vehicle; on the ground but still armed LANDED_TIMEOUT_S later, disarm.  True once
        disarmed; False if LAND is refused or unanswered, or no landing within timeout_s."""
        ap, telemetry, waits = self.autopilot, self.telemetry, self.waits
        result = None
        for attempt in range(LAND_TRIES):
            result = await self.client.set_mode(ap.land_params, LAND_ANSWER_S)
            waits.step(f"{why}: {ap.land_name}: {result_name(result)}")
            if result == mavlink2.MAV_RESULT_ACCEPTED or not telemetry.armed:
                break
            await waits.watch_for(LAND_BACKOFF_S * 2**attempt, lambda: not telemetry.armed)
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            return not telemetry.armed
        self.phase = f"landing ({ap.land_name})"
        ground_since = [None]

        def landed_long_enough() -> bool:
            if not telemetry.on_ground(self.ground_z_ned):
                ground_since[0] = None
                return False
            ground_since[0] = ground_since[0] or time.monotonic()
            return time.monotonic() - ground_since[0] >= LANDED_TIMEOUT_S

        done = await waits.watch_for(timeout_s, lambda: not telemetry.armed or landed_long_enough())
        if done and telemetry.armed:
            waits.step(f"on the ground {LANDED_TIMEOUT_S:g} s and still armed: disarming")
            try:
                await waits.disarm(force=False, patience_s=LANDED_TIMEOUT_S)
            except FlightError as exc:
                waits.step(str(exc))
                return False
            await waits.watch_for(ARM_TIMEOUT_S, lambda: not telemetry.armed)  # its HEARTBEAT
        if telemetry.armed:
            waits.step(f"{ap.land_name} did not land the vehicle within {timeout_s:g} s")
            return False
        waits.step("the autopilot landed and disarmed the vehicle")
        return True

    async def _land_ourselves(self) -> bool:
        """The autopilot will not land it: our controller lands it from where it is (the
        stream first, then the offboard mode), then disarms on the ground.  True once
        disarmed; False without a loop, without fresh telemetry (in lockstep the stream
        brings it back) or if the offboard mode is refused."""
        own, telemetry, waits = self.own, self.telemetry, self.waits
        if own is None:
            return False
        loop = own.loop
        waits.step("the autopilot did not land it: mavquad lands it")
        loop.resume()
        own.start_loop()
        self.phase = "landing (mavquad)"
        first = loop.sent
        fresh = await waits.watch_for(
            OWN_LANDING_TIMEOUT_S,
            lambda: (
                loop.sent - first >= own.prestream_ticks and not telemetry.stale(time.monotonic())
            ),
        )
        try:
            if not fresh:
                raise FlightError("no fresh telemetry to land on")
            await own.take_mode()
        except FlightError as exc:
            waits.step(f"our landing: {exc}")
            loop.stop()
            return False
        here, heading = telemetry.sample.state[:3].copy(), float(telemetry.sample.state[5])
        loop.release(Sequence(here, [landing_segment(here, self.ground_z_ned)], heading))
        landed = await waits.watch_for(
            OWN_LANDING_TIMEOUT_S,
            lambda: not telemetry.armed or telemetry.on_ground(self.ground_z_ned),
        )
        if not landed:
            waits.step(f"our landing did not touch down within {OWN_LANDING_TIMEOUT_S:g} s")
        try:
            if telemetry.armed:
                await self._disarm_on_the_ground(landed)
                await waits.watch_for(ARM_TIMEOUT_S, lambda: not telemetry.armed)
        except FlightError as exc:
            waits.step(f"our landing: {exc}")
            return False
        finally:
            loop.stop()
        waits.step("mavquad landed and disarmed the vehicle")
        return True

    async def _disarm_on_the_ground(self, touched_down: bool) -> None:
        """Disarm after our landing; refused while our landing rests it on the ground (an
        autopilot whose land detector has not fired, as ArduPilot's after a hard landing),
        forced: our controller has pushed it into the ground, so it cannot be flying."""
        waits = self.waits
        try:
            await waits.disarm(force=False, patience_s=LANDED_TIMEOUT_S)
        except FlightError as exc:
            if not (touched_down and self.telemetry.on_ground(self.ground_z_ned)):
                raise
            waits.step(f"our landing: {exc}; resting on the ground: forcing the disarm")
            await waits.disarm(force=True)
