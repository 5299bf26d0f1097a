"""What the offboard controller knows of its vehicle: the latest of each message that matters.

A `Telemetry` is the link's on_message callback.  It keeps only the newest ATTITUDE and
LOCAL_POSITION_NED (so a burst never queues up behind the control loop) and pairs them into a
12-state measurement of `mavquad.core.dynamics`, read straight from MAVLink's frames (PROTOCOL.md).
A sample is complete when both messages carry the same time_boot_ms (mavquad-sitl stamps
them together) or when each has been renewed since the last sample, closer in time than half
the faster stream's period (at least PAIR_TOLERANCE_MS; PX4 stamps them apart); of two renewed
further apart the older waits for a newer partner, so a lost message never pairs its partner
with a state a period later.  With `odometry` set (PX4: ATTITUDE only streams once EKF2 uses
GPS) each ODOMETRY, from the first on, is a sample by itself: local NED pose, velocity (NED
or body FRD, rotated to NED) and body rates; its reset_counter changes are kept in `resets`
with the step they made.
It also keeps the autopilot's HEARTBEAT, pre-arm health (SYS_STATUS) and landed state, passes
its STATUSTEXTs on, decodes PARAM_VALUE (PX4 sends integers bit-cast: `params_bytewise`), hands
COMMAND_ACKs to waiters, and times TIMESYNC round trips (answers to `timesync_request`, ts1
echoed: the lowest of the last ROUND_TRIPS_KEPT is the link's round-trip delay, since a busy
host only ever adds to one). An answer counts only if its ts1 is one of our own latest
requests, once: the autopilot answers every peer's request on a shared link alike.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.core.frames import euler_from_quaternion, rotation_body_to_ned

AUTOPILOT_COMPONENT = mavlink2.MAV_COMP_ID_AUTOPILOT1
ONBOARD_COMPONENT = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # ours: ACKs to others are not
_NOT_VEHICLES = (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)
_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
STALE_S = 0.25  # a sample older than this is stale: the controller must not act on it
LANDED_Z_TOLERANCE_M = 0.03  # within this of the ground (NED z) ...
LANDED_SPEED_MPS = 0.05  # ... and slower than this vertically ...
LANDED_HOLD_S = 0.5  # ... for this long counts as landed, when the vehicle does not say
LANDED_STATE_FRESH_S = 1.0  # an EXTENDED_SYS_STATE older than this is not believed
# a sample whose velocity is slower than this is at rest: standing, PX4 SIH's EKF2 wanders up
# to 0.55 m/s once it fuses GPS, and dead-reckons up to 30 m/s before it does
AT_REST_SPEED_MPS = 1.0
RESTART_BACKSTEP_MS = 1000  # time_boot_ms going back by more than this: the vehicle restarted
ROUND_TRIPS_KEPT = 5  # TIMESYNC round trips the delay estimate is the lowest of
TIMESYNC_REQUESTS_KEPT = 8  # our latest TIMESYNC requests (ts1, ns) an answer may match
PAIR_TOLERANCE_MS = 5  # ATTITUDE and LOCAL_POSITION_NED this close describe one state, or
# closer than half the faster stream's period if that is longer
TRANSITS_KEPT = 100  # samples the vehicle-to-our-clock offset is the lowest of (1 s at 100 Hz)
INTERVALS_KEPT = 10  # time_boot_ms steps per message kind its period is the lowest of
PREARM_HEALTHY = mavlink2.MAV_SYS_STATUS_PREARM_CHECK  # SYS_STATUS health: ready to arm
_INTEGER_PARAMS = range(mavlink2.MAV_PARAM_TYPE_UINT8, mavlink2.MAV_PARAM_TYPE_INT32 + 1)
_INTEGER_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}  # by MAV_PARAM_TYPE


@dataclass(frozen=True)
class Sample:
    """One measurement: the 12-state, the vehicle's time of it, and when it completed here."""

    state: np.ndarray
    time_boot_ms: int
    arrival_s: float  # time.monotonic()
    seq: int  # counts completed samples from 1
    reset: bool = False  # the first after the vehicle's estimator reset (a step, not motion)


@dataclass(frozen=True)
class EstimatorReset:
    """The vehicle's estimator reset its state (ODOMETRY reset_counter changed)."""

    time_boot_ms: int
    counter: int
    step_m: float  # how far the position moved from the sample before


class Telemetry:
    """The latest state and status of the autopilot (system_id, component 1)."""

    def __init__(
        self, system_id: int, clock=time.monotonic, own_component: int = ONBOARD_COMPONENT
    ) -> None:
        self.system_id, self.own_component = system_id, own_component
        self.clock = clock
        self.heartbeat: mavlink2.MAVLink_heartbeat_message | None = None
        self.heartbeat_s = -float("inf")  # when it arrived
        self.landed_state = mavlink2.MAV_LANDED_STATE_UNDEFINED
        self._landed_state_s = -float("inf")  # when landed_state arrived
        self.sample: Sample | None = None
        self._at_rest_since_s: float | None = None  # every sample since was at rest
        self._attitude = self._position = None
        self._fresh_attitude = self._fresh_position = False
        self._new_heartbeat = asyncio.Event()
        self._new_sample = asyncio.Event()
        self._acks: dict[int, asyncio.Future] = {}
        self._still_since: float | None = None
        self._round_trips: deque[float] = deque(maxlen=ROUND_TRIPS_KEPT)
        self._timesync_requests_ns: deque[int] = deque(maxlen=TIMESYNC_REQUESTS_KEPT)
        self._transits_s: deque[float] = deque(maxlen=TRANSITS_KEPT)  # arrival - time_boot
        self._intervals_ms = {
            kind: deque(maxlen=INTERVALS_KEPT) for kind in ("ATTITUDE", "LOCAL_POSITION_NED")
        }
        self.received = 0  # messages handed to `handle`, from any sender (`drain` counts them)
        self.on_text = None  # called with the text of each STATUSTEXT from the autopilot
        self.parameters: dict[str, float] = {}  # PARAM_VALUE answers, by name
        self._new_parameter = asyncio.Event()
        self.restarts = 0  # times time_boot_ms went back by more than RESTART_BACKSTEP_MS
        self.other_systems: set[int] = set()  # systems whose autopilot HEARTBEAT came, not ours
        self.odometry = False  # samples from ODOMETRY, once one came, not ATTITUDE + LOCAL_...
        self.odometry_seen = False  # an ODOMETRY came (with odometry set)
        self.params_bytewise = False  # integer PARAM_VALUEs are bit-cast into the float (PX4)
        self._prearm_healthy = self._prearm_present = False  # SYS_STATUS pre-arm bit
        self.reset_counter: int | None = None  # ODOMETRY's, latest
        self.resets: list[EstimatorReset] = []

    @property
    def round_trip_s(self) -> float | None:
        """The lowest of the last TIMESYNC round trips, None before any was answered."""
        return min(self._round_trips) if self._round_trips else None

    def timesync_request(self, mav) -> object:
        """A TIMESYNC request stamped with our clock (ns), which the answer echoes in ts1."""
        stamp_ns = round(self.clock() * 1e9)
        self._timesync_requests_ns.append(stamp_ns)
        return mav.timesync_encode(0, stamp_ns)

    def fastest_arrival_s(self, sample: Sample) -> float:
        """When sample would have arrived (our clock) on the fastest way any sample came lately:
        its time_boot_ms plus the lowest arrival - time_boot_ms, so that one held up (a host
        stall, a queue) is still placed at the time it was taken."""
        return sample.time_boot_ms / 1e3 + min(self._transits_s)

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and bool(self.heartbeat.base_mode & _ARMED)

    def handle(self, msg) -> None:
        """on_message callback: keep what matters from the autopilot, drop everything else
        (but note other systems' autopilots: a wrong --target-system is a usual mistake)."""
        self.received += 1
        if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != AUTOPILOT_COMPONENT:
            if msg.get_srcComponent() == AUTOPILOT_COMPONENT and msg.get_type() == "HEARTBEAT":
                self.other_systems.add(msg.get_srcSystem())
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type not in _NOT_VEHICLES and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
                self.heartbeat, self.heartbeat_s = msg, self.clock()
                self._new_heartbeat.set()
        elif kind == "ODOMETRY":
            if self.odometry:
                self.odometry_seen = True
                self._odometry(msg)
        elif kind == "SYS_STATUS":
            self._prearm_healthy = bool(msg.onboard_control_sensors_health & PREARM_HEALTHY)
            self._prearm_present = bool(msg.onboard_control_sensors_present & PREARM_HEALTHY)
        elif kind == "ATTITUDE" and not self.odometry_seen:
            self._note_interval(kind, self._attitude, msg)
            self._attitude, self._fresh_attitude = msg, True
            self._pair()
        elif kind == "LOCAL_POSITION_NED" and not self.odometry_seen:
            self._note_interval(kind, self._position, msg)
            self._position, self._fresh_position = msg, True
            self._pair()
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state, self._landed_state_s = msg.landed_state, self.clock()
        elif kind == "PARAM_VALUE":
            self.parameters[msg.param_id] = self._param_value(msg)
            self._new_parameter.set()
        elif kind == "STATUSTEXT":
            if self.on_text is not None:
                self.on_text(msg.text)
        elif kind == "TIMESYNC":
            if msg.tc1 != 0 and msg.ts1 in self._timesync_requests_ns:  # an answer to us
                self._timesync_requests_ns.remove(msg.ts1)
                self._round_trips.append(self.clock() - msg.ts1 / 1e9)
        elif kind == "COMMAND_ACK":
            waiter = self._acks.get(msg.command)
            # we send as the vehicle's own system (a companion computer); 0: before MAVLink 2
            system, component = msg.target_system, msg.target_component
            ours = system in (0, self.system_id) and component in (0, self.own_component)
            if ours and waiter is not None and not waiter.done():
                waiter.set_result(msg)

    @property
    def landed_state_known(self) -> bool:
        """An EXTENDED_SYS_STATE has arrived (`landed_state` is the vehicle's, not a default)."""
        return self._landed_state_s > -float("inf")

    @property
    def ready_to_arm(self) -> bool:
        """SYS_STATUS's pre-arm health bit, where the vehicle marks it present (ArduPilot);
        else that bit or a HEARTBEAT in STANDBY (PX4 sets both together, mavquad-sitl only
        the state)."""
        if self._prearm_present or self._prearm_healthy:
            return self._prearm_healthy
        return (
            self.heartbeat is not None
            and self.heartbeat.system_status == mavlink2.MAV_STATE_STANDBY
        )

    def _param_value(self, msg) -> float:
        """The value of a PARAM_VALUE: its float, or the integer bit-cast into it (PX4)."""
        if self.params_bytewise and msg.param_type in _INTEGER_PARAMS:
            raw = struct.pack("<f", msg.param_value)
            size = struct.calcsize(_INTEGER_FORMATS[msg.param_type])
            return float(struct.unpack(_INTEGER_FORMATS[msg.param_type], raw[:size])[0])
        return float(msg.param_value)

    def _odometry(self, msg) -> None:
        """One ODOMETRY in local NED: a sample by itself (velocity turned to NED if body)."""
        if msg.frame_id != mavlink2.MAV_FRAME_LOCAL_NED:
            return
        roll, pitch, yaw = euler_from_quaternion(tuple(msg.q))
        velocity = np.array([msg.vx, msg.vy, msg.vz])
        if msg.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD:
            velocity = rotation_body_to_ned(roll, pitch, yaw) @ velocity
        elif msg.child_frame_id != mavlink2.MAV_FRAME_LOCAL_NED:
            return
        position = np.array([msg.x, msg.y, msg.z])
        stamp = msg.time_usec // 1000
        reset = self.reset_counter is not None and msg.reset_counter != self.reset_counter
        if reset:
            step = np.linalg.norm(position - self.sample.state[:3]) if self.sample else 0.0
            self.resets.append(EstimatorReset(stamp, msg.reset_counter, float(step)))
        self.reset_counter = msg.reset_counter
        rates = [msg.rollspeed, msg.pitchspeed, msg.yawspeed]
        self._complete(np.array([*position, roll, pitch, yaw, *velocity, *rates]), stamp, reset)

    def _note_interval(self, kind: str, last, msg) -> None:
        if last is not None and msg.time_boot_ms > last.time_boot_ms:
            self._intervals_ms[kind].append(msg.time_boot_ms - last.time_boot_ms)

    def _pair_tolerance_ms(self) -> float:
        periods = [min(steps) for steps in self._intervals_ms.values() if steps]
        return max(PAIR_TOLERANCE_MS, 0.5 * min(periods)) if periods else PAIR_TOLERANCE_MS

    def _pair(self) -> None:
        att, pos = self._attitude, self._position
        if att is None or pos is None:
            return
        apart_ms = att.time_boot_ms - pos.time_boot_ms
        if apart_ms != 0:
            if not (self._fresh_attitude and self._fresh_position):
                return
            if abs(apart_ms) > self._pair_tolerance_ms():  # the older one's partner was lost
                if apart_ms > 0:
                    self._fresh_position = False
                else:
                    self._fresh_attitude = False
                return
        self._fresh_attitude = self._fresh_position = False
        state = np.array(
            [pos.x, pos.y, pos.z, att.roll, att.pitch, att.yaw, pos.vx, pos.vy, pos.vz]
            + [att.rollspeed, att.pitchspeed, att.yawspeed]
        )
        self._complete(state, max(att.time_boot_ms, pos.time_boot_ms))

    def _complete(self, state: np.ndarray, stamp: int, reset: bool = False) -> None:
        """The next sample: state, taken at the vehicle's time stamp (ms); reset: the first
        after an estimator reset."""
        seq = self.sample.seq + 1 if self.sample else 1
        now = self.clock()
        if self.sample is not None:
            restarted = stamp < self.sample.time_boot_ms - RESTART_BACKSTEP_MS
            self.restarts += restarted
            if restarted or self.stale(now):
                self._transits_s.clear()  # after a pause the vehicle's clock may have moved
        self.sample = Sample(state, stamp, now, seq, reset)
        if not np.linalg.norm(state[6:9]) < AT_REST_SPEED_MPS:
            self._at_rest_since_s = None
        elif self._at_rest_since_s is None:
            self._at_rest_since_s = now
        self._transits_s.append(now - stamp / 1e3)
        self._new_sample.set()

    async def drain(self, budget_s: float) -> None:
        """Let the event loop handle what already waits on the link: return once one of its
        iterations read nothing more, or after budget_s of this thread's CPU time (a flood
        arriving faster than it is read must not hold the caller for ever; being preempted by
        the host does not use the budget, so a backlog is read whole however loaded it is).

        asyncio reads one datagram per socket per iteration, and a task woken by a sample
        resumes before the next datagram is read, so without this a backlog (the event loop
        held up: a plan built, a slow tick) is handled one sample per control tick, each older
        than the tick: at 250 Hz, where a tick on an old sample costs its prediction through
        the age, more than a period, the backlog never cleared (`mavquad.offboard.loop`)."""
        deadline = time.thread_time() + budget_s
        seen = self.received
        await asyncio.sleep(0)  # this iteration's reads run after us: look one later
        while time.thread_time() < deadline:
            await asyncio.sleep(0)
            if self.received == seen:
                return
            seen = self.received

    async def wait_parameters(self, names, timeout_s: float) -> dict[str, float]:
        """Those of names the vehicle has told (by timeout_s at the latest)."""
        deadline = self.clock() + timeout_s
        while not all(n in self.parameters for n in names) and self.clock() < deadline:
            self._new_parameter.clear()
            await self._wait(self._new_parameter, deadline - self.clock())
        return {n: self.parameters[n] for n in names if n in self.parameters}

    async def wait_heartbeat(self, timeout_s: float):
        """The first autopilot HEARTBEAT, or None after timeout_s."""
        return self.heartbeat if await self._wait(self._new_heartbeat, timeout_s) else None

    async def wait_sample(self, timeout_s: float) -> Sample | None:
        """The next completed sample (the latest, if several completed meanwhile), or None."""
        self._new_sample.clear()
        return self.sample if await self._wait(self._new_sample, timeout_s) else None

    @staticmethod
    async def _wait(event: asyncio.Event, timeout_s: float) -> bool:
        try:
            async with asyncio.timeout(timeout_s):
                await event.wait()
        except TimeoutError:
            return False
        return True

    def expect_ack(self, command: int) -> asyncio.Future:
        """A future for the next COMMAND_ACK of command (one waiter per command at a time)."""
        waiter = asyncio.get_running_loop().create_future()
        self._acks[command] = waiter
        return waiter

    def at_rest_for_s(self, now_s: float) -> float | None:
        """How long every sample up to now_s has been at rest (slower than AT_REST_SPEED_MPS);
        None if the latest is not."""
        return None if self._at_rest_since_s is None else now_s - self._at_rest_since_s

    def since_reset_s(self) -> float | None:
        """The vehicle's seconds from its latest estimator reset to the latest sample; None if
        none was seen."""
        if not self.resets:
            return None
        return (self.sample.time_boot_ms - self.resets[-1].time_boot_ms) / 1e3

    def stale(self, now_s: float) -> bool:
        """No sample yet, or the latest is older than STALE_S."""
        return self.sample is None or now_s - self.sample.arrival_s > STALE_S

    def on_ground(self, ground_z_ned: float) -> bool:
        """Landed: the vehicle says so (a fresh EXTENDED_SYS_STATE), or fresh telemetry shows it
        resting at ground level for LANDED_HOLD_S; call it regularly, it times the rest."""
        now = self.clock()
        if (
            self.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
            and now - self._landed_state_s < LANDED_STATE_FRESH_S
        ):
            return True
        if self.stale(now):
            self._still_since = None
            return False
        z, vz = self.sample.state[2], self.sample.state[8]
        if z < ground_z_ned - LANDED_Z_TOLERANCE_M or abs(vz) > LANDED_SPEED_MPS:
            self._still_since = None
            return False
        if self._still_since is None:
            self._still_since = now
        return now - self._still_since >= LANDED_HOLD_S
