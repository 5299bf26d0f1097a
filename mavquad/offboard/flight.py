"""`mavquad fly`: fly a MAVLink vehicle offboard with the MPC or LQR controller.

The flow: wait for an autopilot HEARTBEAT (component 1) -> pick the output its autopilot type
takes (`mavquad.offboard.outputs`: which message, which offboard mode, which samples) -> ask
for its samples (ATTITUDE and LOCAL_POSITION_NED, or ODOMETRY) at the loop rate, and its status
-> wait, with progress on stderr, for its position estimate and pre-arm readiness, then check
the sample rate it streams -> check the parameters the offboard mode needs (ArduPilot
GUID_OPTIONS bit 3; `--set-guid-options` sets it) -> start the control loop holding where the
vehicle is (`mavquad.offboard.loop`) -> after 1 s of setpoints switch to the offboard mode
(retrying with backoff) and arm once it is ready (SYS_STATUS), in the order the autopilot
wants -> wait its spool-up (ArduPilot: arming delay) -> take home (the plan's origin)
from the latest sample at take-off, after any estimator reset or jump on the ground, and
restart the estimator there -> fly the mission (take-off, the named pattern, landing, all
relative to home) -> the generic autopilot: detect touchdown, disarm; PX4 and ArduPilot: once
the pattern is flown, their own LAND, which disarms by itself (a disarm is asked for on the
ground only). Estimator resets the vehicle reports (ODOMETRY reset_counter) are logged; in
flight the guard trips on a jump > 1 m.
Our own HEARTBEAT (onboard controller, component 191) goes out at 1 Hz all along, and so does
a TIMESYNC request: the lowest of the last five round trips is the delay the control loop
compensates (its estimate runs at the sample's time and is predicted over the whole round
trip, the sample's way here plus the setpoint's way back; `--telemetry-delay-ms` overrides it,
0 while the vehicle never answers; lockstep compensates nothing).  `--signing-key FILE` signs
all we send and drops unsigned or badly signed packets (the link counts them); the key is
never printed or logged.

Faults in flight: a vehicle that fails safe (still armed, out of our mode) after a telemetry
loss is taken back once telemetry returns: generic resumes EXTERNAL on our setpoints by itself,
PX4 / ArduPilot get the mode request again (summary.json "retakes_s").  Out of our mode without
a preceding loss means someone else took control: exit 1.  A vehicle whose time_boot_ms goes
back by more than a second restarted: that flight is over (its logs are written), the link is
opened again and the whole handshake runs again, and the mission is flown from the start,
logged in --log DIR/restart-N (at most --max-restarts times; then exit 1).  The vehicle's
state is judged on fresh telemetry only.

SIGINT / SIGTERM: land from where the vehicle is, let it disarm, write the logs, exit 4
(interrupted; summary.json measures the pattern up to the signal).  A second signal hurries the
landing: the vehicle goes to the autopilot's own LAND.  Only SIGQUIT (Ctrl-\\), the documented
emergency stop, disarms in flight (forced: the vehicle falls).  Before arming a signal just ends
the program.

The guard (`mavquad.guard`, limits in `ControllerConfig.guard`) checks every tick in flight.  A
trip, and every error while the vehicle is armed, ends our commands and hands the vehicle to the
autopilot: its hold mode (HOLD, AUTO.LOITER, LOITER), then its LAND, and waits for it to land and
disarm itself (a disarm is asked for only on the ground).  A trip exits 3.

Logs in --log DIR: flight.tlog (both directions), flight.csv (`FLIGHT_COLUMNS`, flushed every
0.5 s), metrics.json (`mavquad report`) and summary.json (loop, latency and step statistics).
Exit status: 0 flown, 1 the vehicle refused or was lost (or an error in flight: handed back),
2 bad input or no vehicle, 3 the guard tripped (handed back), 4 interrupted by a signal (landed).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.control.config import ControllerConfig
from mavquad.core.frames import tilt_rad
from mavquad.heap import freeze_heap
from mavquad.mavlink.commands import command_long, result_name
from mavquad.mavlink.link import MavLink
from mavquad.mavlink.telemetry import (
    AT_REST_SPEED_MPS,
    AUTOPILOT_COMPONENT,
    ONBOARD_COMPONENT,
    Telemetry,
)
from mavquad.offboard.loop import FLIGHT_COLUMNS, ControlLoop, warn
from mavquad.offboard.outputs import Autopilot, autopilot_for, make_output
from mavquad.offboard.recorder import CsvRecorder
from mavquad.offboard.status import Progress, StatusLine, StatusSnapshot
from mavquad.planning.heading import turned_pattern
from mavquad.planning.trajectories import (
    LANDING_BELOW_M,
    Sequence,
    landing_segment,
    mission,
)

EXIT_REFUSED, EXIT_USAGE, EXIT_GUARD, EXIT_INTERRUPTED = 1, 2, 3, 4
PRESTREAM_S = 1.0  # setpoints stream this long before mode switch and arming (PX4: > 2 Hz, ~1 s)
MODE_TIMEOUT_S = 5.0
ARM_TIMEOUT_S = 3.5  # 8 tries (0.25 s, then every 0.5 s): on a link losing 20 % each way
# one try in three goes unanswered, and all eight about once in 3000
STREAM_ACK_TIMEOUT_S = 1.0  # SET_MESSAGE_INTERVAL is only a request: no ACK is not an error
PARAM_TIMEOUT_S = 1.0  # for the parameters asked for; those untold take their defaults
# before arming the estimate must have been at rest (AT_REST_SPEED_MPS) this long, and its
# latest reset this long ago: after its GPS reset (tens to hundreds of metres) PX4 SIH's EKF2
# pulls its position in for seconds more (0.6 m still to go after 5 s, 0.2 m after 7 s); a CI
# take-off 1-2 s after one tipped to the guard's 65 deg (with the pre-start setpoints since
# made idle, `ControlLoop`)
AT_REST_HOLD_S = 1.0
RESET_SETTLE_S = 6.0
READY_TIMEOUT_S = 120.0  # for position and pre-arm readiness (ArduPilot SITL: ~42 s, PX4 ~35 s)
RATE_SHARE_MIN = 0.8  # samples/s (counted while setpoints stream before arming) below this
# share of the loop rate are warned about
AUTOPILOT_LAND_TIMEOUT_S = 40.0  # for its LAND to disarm (PX4 SIH from 1 m: ~10 s)
LANDED_TIMEOUT_S = 5.0  # after the landing reference ends, disarm even without touchdown
LIFTOFF_M = 0.05  # above home: airborne (when the vehicle does not say so)
EXTENDED_SYS_STATE_HZ = 5.0
SUPERVISOR_PERIOD_S = 0.05
TIMESYNC_PERIOD_S = 1.0

HOLD_S = 1.0  # hand-back: time in the autopilot's hold mode to brake, before its LAND
HANDBACK_LAND_TIMEOUT_S = 60.0  # for the autopilot to land and disarm (PX4 SIH: ~20 s)
HOVER_CHECK_S = 3.0  # flight time before the hover thrust is judged (the take-off is over)
HOVER_MISMATCH_SHARE = 0.15  # of the weight held by the force estimate: the file is wrong
FORCE_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in the air


class FlightError(Exception):
    """A flight that cannot go on; `code` is the exit status."""

    def __init__(self, message: str, code: int = EXIT_REFUSED, hand_back: bool = True):
        super().__init__(message)
        self.code = code
        self.hand_back = hand_back  # False: the vehicle is not ours to land (another pilot)


class GuardTripped(FlightError):
    """The guard found the flight outside its envelope."""

    def __init__(self, reason: str):
        super().__init__(f"guard tripped: {reason}", EXIT_GUARD)


class Interrupted(Exception):
    """A signal arrived before take-off."""


class Flight:
    """One `mavquad fly`: the supervisor around the control loop."""

    def __init__(
        self,
        args,
        vehicle,
        config: ControllerConfig,
        pattern,
        log_dir: Path,
        signing_key: bytes | None = None,
        after_restart: bool = False,
    ):
        self.args, self.vehicle, self.config, self.pattern = args, vehicle, config, pattern
        self.log_dir, self._signing_key = log_dir, signing_key
        self.after_restart = after_restart  # the vehicle restarted: it must have booted anew
        self.telemetry = Telemetry(args.target_system)
        self.link: MavLink | None = None
        self.loop: ControlLoop | None = None
        self.recorder: CsvRecorder | None = None
        self.autopilot: Autopilot | None = None
        self.output_name = args.output
        self.home = np.zeros(3)
        self.mission: Sequence | None = None
        self.signals = 0
        self.retakes_s: list[float] = []  # from a failsafe noticed to our mode again
        self.liftoff_s: float | None = None  # flight time the vehicle left the ground
        self._resets_told = 0  # estimator resets logged so far
        self.vehicle_restarted = False  # its time_boot_ms went back in flight
        self.outcome = "flown"  # or "interrupted", "guard", "error"
        self.outcome_reason: str | None = None
        self.ended_at_s: float | None = None  # flight time of the interruption, trip or error
        self.emergency_stop = False
        self._hover_checked = False
        quiet = getattr(args, "quiet", False)
        self.status = StatusLine(quiet=quiet)  # the live line on stderr while flying
        self.progress = Progress(quiet=quiet)  # a line now and then while waiting
        self._signalled = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._loop_task: asyncio.Task | None = None

    async def run(self) -> int:
        """Fly; returns the exit status after printing why on stderr if not 0."""
        tlog = self.log_dir / "flight.tlog"
        tlog.unlink(missing_ok=True)
        self.link = await MavLink.open(
            self.args.connect,
            self.args.target_system,
            ONBOARD_COMPONENT,
            tlog_path=tlog,
            signing_key=self._signing_key,
        )
        self.link.on_message(self.telemetry.handle)
        self.telemetry.on_text = lambda text: warn(f"vehicle: {text}")
        running = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            running.add_signal_handler(sig, self._on_signal)
        running.add_signal_handler(signal.SIGQUIT, self._on_emergency_stop)
        try:
            self._tasks.append(asyncio.create_task(self._heartbeats()))
            self._tasks.append(asyncio.create_task(self._timesync()))
            await self._prepare()
            await self._take_off()
            return await self._fly()
        except Interrupted:
            warn("interrupted before take-off")
            return 0
        except FlightError as exc:
            warn(f"error: {exc}")
            self._ended("guard" if isinstance(exc, GuardTripped) else "error", str(exc))
            if exc.hand_back:
                await self._hand_back_if_armed()
            return exc.code
        except Exception as exc:  # no exception escapes while the vehicle is armed
            warn(f"error: {type(exc).__name__}: {exc}")
            self._ended("error", f"{type(exc).__name__}: {exc}")
            await self._hand_back_if_armed()
            return EXIT_REFUSED
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGQUIT):
                running.remove_signal_handler(sig)
            await self._close()

    def _on_signal(self) -> None:
        self.signals += 1
        self._signalled.set()
        if self.loop is not None and self.loop.flying:
            if self.signals == 1:
                warn("signal: landing (again: the autopilot lands it; SIGQUIT: emergency stop)")
            elif self.signals == 2:
                warn("second signal: handing the landing to the autopilot")

    def _on_emergency_stop(self) -> None:
        """SIGQUIT: the documented emergency stop, a forced disarm wherever the vehicle is."""
        self.emergency_stop = True
        self._signalled.set()
        warn("SIGQUIT: emergency stop, disarming now")

    def _ended(self, outcome: str, reason: str | None) -> None:
        """Note how and when (flight time) the flight ended, once: the first cause counts."""
        if self.outcome != "flown":
            return
        self.outcome, self.outcome_reason = outcome, reason
        if self.loop is not None and self.loop.flying:
            self.ended_at_s = self.loop.flight_time_s

    async def _heartbeats(self) -> None:
        msg = self.link.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink2.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink2.MAV_STATE_ACTIVE,
        )
        while True:
            self.link.send(msg)
            await asyncio.sleep(1.0)

    async def _timesync(self) -> None:
        """Time the link's round trip once a second; hand the delay to compensate to the loop."""
        override_ms = self.args.telemetry_delay_ms
        while True:
            self.link.send(self.telemetry.timesync_request(self.link.mav))
            if self.loop is not None:
                measured = self.telemetry.round_trip_s or 0.0
                self.loop.delay_s = measured if override_ms is None else override_ms / 1e3
            await asyncio.sleep(TIMESYNC_PERIOD_S)

    async def _before_take_off(self, awaitable):
        """Await awaitable unless a signal arrives first (then Interrupted)."""
        task = asyncio.ensure_future(awaitable)
        signalled = asyncio.ensure_future(self._signalled.wait())
        await asyncio.wait({task, signalled}, return_when=asyncio.FIRST_COMPLETED)
        signalled.cancel()
        if not task.done():
            task.cancel()
            raise Interrupted
        return task.result()

    async def _prepare(self) -> None:
        """Find the vehicle, start its telemetry and the control loop, holding where it is."""
        args = self.args
        heartbeat = await self._before_take_off(
            self.telemetry.wait_heartbeat(args.heartbeat_timeout_s)
        )
        if heartbeat is None:
            raise FlightError(
                f"no heartbeat from a vehicle on {args.connect} within "
                f"{args.heartbeat_timeout_s:g} s",
                EXIT_USAGE,
            )
        if self.after_restart and self.telemetry.armed:
            raise FlightError(
                "the vehicle is armed: a restarted one boots disarmed, so this is not a restart;"
                " not taking it over"
            )
        try:
            self.autopilot = autopilot_for(heartbeat.autopilot)
        except ValueError as exc:
            raise FlightError(str(exc), EXIT_USAGE) from None
        ap = self.autopilot
        if self.output_name == "auto":
            self.output_name = ap.output
        self._check_output(ap)
        # in lockstep the vehicle sends ATTITUDE and LOCAL_POSITION_NED every tick (our loop runs
        # one tick per sample), whatever else it streams: mavquad-sitl's px4 profile sends
        # ODOMETRY at PX4's 30 Hz beside them
        self.telemetry.odometry = ap.odometry and not args.lockstep
        self.telemetry.params_bytewise = ap.params_bytewise
        status_us = 1e6 / EXTENDED_SYS_STATE_HZ
        streams = [(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, status_us)]
        if ap.prearm_check:
            streams.append((mavlink2.MAVLINK_MSG_ID_SYS_STATUS, status_us))
        if not args.lockstep:  # in lockstep the vehicle sends its samples every tick by itself
            interval_us = 1e6 / self.config.rate_hz
            samples = [mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
            streams += [(message_id, interval_us) for message_id in samples]
        for message_id, interval in streams:
            result = await self._before_take_off(
                self._command(
                    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                    (message_id, interval),
                    STREAM_ACK_TIMEOUT_S,
                )
            )
            if result != mavlink2.MAV_RESULT_ACCEPTED:
                name = mavlink2.mavlink_map[message_id].msgname
                warn(f"the vehicle did not accept streaming {name}: {result_name(result)}")
        if ap.odometry and not args.lockstep:  # PX4 streams it anyway (mavquad-sitl has none:
            # unanswered here, its refusal would answer the next request instead)
            self.link.send(
                self.link.mav.command_long_encode(
                    args.target_system,
                    AUTOPILOT_COMPONENT,
                    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                    0,
                    mavlink2.MAVLINK_MSG_ID_ODOMETRY,
                    1e6 / self.config.rate_hz,
                    *[0.0] * 5,
                )
            )
        # ready before the loop starts (a loop run long on the ground, through the estimator's
        # jumps at boot, starts its flight badly), unless it cannot be in the mode it is in
        # (`_wait_ready`): then once in our mode, before arming
        mode = self.telemetry.heartbeat.custom_mode
        await self._before_take_off(
            self._wait_ready(prearm=mode not in (ap.custom_mode, ap.land_custom_mode))
        )
        if ap.required_bits is not None:
            await self._before_take_off(self._require_bits(*ap.required_bits))
        self._tell_resets()  # those on the ground so far: the plan's origin is taken after them
        first = self.telemetry.sample
        self.home = first.state[:3].copy()
        # the MPC's floor sits as deep as the landing goes, so it never holds the vehicle off
        # the ground it lands on
        self.config = config = replace(
            self.config,
            floor_altitude_m=-(self.home[2] + LANDING_BELOW_M),
            # its estimator's own (ODOMETRY: PX4's EKF2), not mavquad-sitl's px4 profile
            **(
                {"noise": ap.noise, "measured": ap.measured}
                if self.telemetry.odometry_seen and ap.noise is not None
                else {}
            ),
        )
        self.mission = self._mission(first.state[5])
        attitude_p = args.attitude_p
        if self.output_name == "attitude" and attitude_p is None:
            attitude_p = await self._before_take_off(self._read_attitude_p())
        output = make_output(
            self.output_name, self.link, self.vehicle, args.target_system, attitude_p
        )
        self.recorder = CsvRecorder(self.log_dir / "flight.csv", FLIGHT_COLUMNS)
        self.loop = ControlLoop(
            self.telemetry,
            output,
            self.vehicle,
            config,
            config.build_controller(self.vehicle),
            self.mission,
            args.lockstep,
            self.recorder,
        )
        freeze_heap()
        self._loop_task = asyncio.create_task(self.loop.run())
        self._tasks.append(self._loop_task)

    def _mission(self, heading_rad: float) -> Sequence:
        """Take-off, the pattern (turned to the heading with --pattern-frame heading), landing,
        from home."""
        pattern = self.pattern
        if self.args.pattern_frame == "heading":
            pattern = turned_pattern(pattern, heading_rad)
        return mission(pattern, self.home, heading_rad, self.args.takeoff_altitude_m)

    def _check_output(self, ap: Autopilot) -> None:
        """An output the autopilot ignores is refused now, not after the mode switch fails."""
        if self.output_name == "actuator" and ap.name != "generic":
            raise FlightError(
                f"--output actuator: {ap.name} does not fly SET_ACTUATOR_CONTROL_TARGET: use "
                "--output rates or --output attitude (or leave --output auto)",
                EXIT_USAGE,
            )
        if self.output_name != "actuator" and ap.name == "generic":
            raise FlightError(
                f"--output {self.output_name}: a generic autopilot (mavquad-sitl --profile "
                "generic) flies SET_ACTUATOR_CONTROL_TARGET only: use --output actuator (or "
                "auto), or start mavquad-sitl --profile px4",
                EXIT_USAGE,
            )

    async def _wait_ready(self, prearm: bool, settled: bool = False) -> None:
        """Wait for a position estimate (fresh samples), with prearm the autopilot's pre-arm
        readiness if it reports one, and, disarmed, an estimate at rest (AT_REST_SPEED_MPS);
        settled: at rest for AT_REST_HOLD_S and RESET_SETTLE_S after the estimator's latest
        reset.  Say on stderr what is awaited now and then (Progress).
        PX4 judges readiness in its current mode: disarmed in AUTO.LAND or in OFFBOARD (where
        its last flight may have left it) it is never ready, or only while setpoints stream."""
        telemetry, ap = self.telemetry, self.autopilot
        started = time.monotonic()
        samples = ("ODOMETRY or " if ap.odometry else "") + "ATTITUDE and LOCAL_POSITION_NED"
        while True:
            now = time.monotonic()
            if telemetry.stale(now):
                awaited = key = f"position estimate ({samples})"
            elif prearm and ap.prearm_check and not telemetry.ready_to_arm:
                awaited = key = "pre-arm checks (SYS_STATUS)"
            elif not telemetry.armed and not self._at_rest(now, AT_REST_HOLD_S if settled else 0):
                key = "estimate at rest"
                awaited = (
                    f"estimate to rest on the ground (it says {self._speed_mps():.2f} m/s; "
                    f"< {AT_REST_SPEED_MPS:g} m/s"
                    + (f" for {AT_REST_HOLD_S:g} s" if settled else "")
                    + " to take off)"
                )
            elif not telemetry.armed and settled and self._settling():
                key = "estimate settled"
                awaited = (
                    f"estimate to settle after its reset ({telemetry.since_reset_s():.1f} s ago; "
                    f"take-off {RESET_SETTLE_S:g} s after one)"
                )
            else:
                return
            waited_s = now - started
            if waited_s > READY_TIMEOUT_S:
                raise FlightError(
                    f"the vehicle's {awaited} did not come within {READY_TIMEOUT_S:g} s"
                )
            self.progress(f"the vehicle's {awaited}", waited_s, READY_TIMEOUT_S, key)
            await asyncio.sleep(SUPERVISOR_PERIOD_S)

    def _at_rest(self, now_s: float, rest_s: float) -> bool:
        """The estimate has been at rest for rest_s up to now_s (0: the latest sample is)."""
        rest_for_s = self.telemetry.at_rest_for_s(now_s)
        return rest_for_s is not None and rest_for_s >= rest_s

    def _settling(self) -> bool:
        """The vehicle's estimator reset less than RESET_SETTLE_S ago."""
        since_reset_s = self.telemetry.since_reset_s()
        return since_reset_s is not None and since_reset_s < RESET_SETTLE_S

    def _speed_mps(self) -> float:
        """The speed of the latest sample's velocity estimate (a fresh sample exists)."""
        return float(np.linalg.norm(self.telemetry.sample.state[6:9]))

    def _check_rate(self, since: tuple[float, int]) -> None:
        """Samples per second since (time.monotonic(), seq): warn if far below the loop rate
        asked for."""
        since_s, first = since
        rate_hz = (self.telemetry.sample.seq - first) / (time.monotonic() - since_s)
        if rate_hz < RATE_SHARE_MIN * self.config.rate_hz:
            warn(
                f"the vehicle sends {rate_hz:.0f} samples/s, not the {self.config.rate_hz:g} asked"
                " for: the estimator predicts between them"
            )

    async def _require_bits(self, name: str, bits: int) -> None:
        """The offboard mode needs parameter name's bits set: check; set them with consent."""
        value = await self._read_parameter(name)
        if value is None:
            warn(f"the vehicle did not tell {name}: flying on, assuming bits {bits} are set")
            return
        if int(value) & bits == bits:
            return
        wanted = int(value) | bits
        if not self.args.set_guid_options:
            raise FlightError(
                f"{name} is {int(value)}: {self.autopilot.mode_name} needs bits {bits} set "
                f"({name} {wanted}); set it, or pass --set-guid-options to let mavquad do it",
                EXIT_USAGE,
            )
        self.telemetry.parameters.pop(name, None)
        self.link.send(
            self.link.mav.param_set_encode(
                self.args.target_system,
                AUTOPILOT_COMPONENT,
                name.encode(),
                float(wanted),
                mavlink2.MAV_PARAM_TYPE_REAL32,
            )
        )
        told = await self.telemetry.wait_parameters((name,), PARAM_TIMEOUT_S)
        if int(told.get(name, value)) != wanted:
            raise FlightError(f"setting {name} to {wanted} was not confirmed")
        warn(f"set {name} {int(value)} -> {wanted}")

    async def _read_parameter(self, name: str) -> float | None:
        """One parameter's value as the vehicle tells it, None if it does not."""
        self.telemetry.parameters.pop(name, None)
        self.link.send(
            self.link.mav.param_request_read_encode(
                self.args.target_system, AUTOPILOT_COMPONENT, name.encode(), -1
            )
        )
        return (await self.telemetry.wait_parameters((name,), PARAM_TIMEOUT_S)).get(name)

    def _tell_resets(self) -> None:
        """Log the vehicle's estimator resets not logged yet (in flight: at what time)."""
        resets = self.telemetry.resets
        for reset in resets[self._resets_told :]:
            when = (
                f"in flight at {self.loop.flight_time_s:.2f} s"
                if self.loop is not None and self.loop.flying
                else "on the ground"
            )
            warn(
                f"the vehicle's estimator reset {when} (reset_counter {reset.counter}): "
                f"position moved {reset.step_m:.2f} m"
            )
        self._resets_told = len(resets)

    async def _read_attitude_p(self) -> tuple[float, float, float]:
        """The autopilot's attitude P gains from its parameters, defaults for those untold."""
        defaults = self.autopilot.attitude_p
        for name in defaults:
            self.link.send(
                self.link.mav.param_request_read_encode(
                    self.args.target_system, AUTOPILOT_COMPONENT, name.encode(), -1
                )
            )
        told = await self.telemetry.wait_parameters(tuple(defaults), PARAM_TIMEOUT_S)
        gains = {name: told.get(name, default) for name, default in defaults.items()}
        untold = [name for name in defaults if name not in told]
        text = ", ".join(f"{name} {value:g}" for name, value in gains.items())
        warn(f"attitude P gains {text}" + (f" ({', '.join(untold)}: default)" if untold else ""))
        return tuple(gains.values())

    async def _take_off(self) -> None:
        """Stream setpoints for PRESTREAM_S, switch to the offboard mode and arm (in the order
        the autopilot wants), wait its spool-up, then start the plan from where the vehicle is
        (its estimate may have reset or jumped since the handshake).  The estimator restarts
        there, so the time on the ground winds nothing up.  A signal meanwhile lands once
        airborne."""
        ticks = math.ceil(PRESTREAM_S * self.config.rate_hz)
        since = time.monotonic(), self.telemetry.sample.seq
        await self._before_take_off(self._until(lambda: self.loop.sent >= ticks))
        if not self.args.lockstep:  # in lockstep the loop's rate is the vehicle's
            self._check_rate(since)
        elif self.loop.vehicle_skipped_ticks > self.loop.sent / 2:
            raise FlightError(
                "--lockstep: the vehicle's clock runs without waiting for our setpoints (it is "
                "not in lockstep): drop --lockstep, or start mavquad-sitl --lockstep",
                EXIT_USAGE,
            )
        if not self.autopilot.arm_first:
            await self._set_mode()
        await self._before_take_off(self._wait_ready(prearm=True, settled=True))
        await self._arm()
        if self.autopilot.arm_first:
            try:
                await self._set_mode()
            except FlightError:
                with contextlib.suppress(FlightError):
                    await self._disarm(force=False)  # still on the ground
                raise
        armed_s = time.monotonic()
        await self._until(lambda: time.monotonic() - armed_s >= self.autopilot.spool_s)
        self._tell_resets()
        sample = self.telemetry.sample
        self.home = sample.state[:3].copy()
        self.mission = self._mission(sample.state[5])
        # the plan first, then its clock: building it (~0.1-0.3 s) holds the event loop, and a
        # clock started before would put the take-off that far into its ramp, skipped ticks
        self.loop.replan(self.mission)
        self.loop.start()

    async def _arm(self) -> None:
        result = await self._command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1,), ARM_TIMEOUT_S)
        if result is None and self.telemetry.armed:
            warn("no answer to arming, but the HEARTBEAT shows the vehicle armed")
            return
        if result is None:
            raise FlightError(f"no answer to arming within {ARM_TIMEOUT_S:g} s")
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            raise FlightError(f"arming denied: {result_name(result)}")

    async def _set_mode(self) -> None:
        """Switch to the autopilot's offboard mode, retrying with backoff until it is accepted."""
        ap = self.autopilot
        deadline = time.monotonic() + MODE_TIMEOUT_S
        pause_s = 0.25
        result = None
        while (left := deadline - time.monotonic()) > 0:
            result = await self._command(
                mavlink2.MAV_CMD_DO_SET_MODE,
                (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *ap.mode_params),
                left,
            )
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                return
            await asyncio.sleep(min(pause_s, max(0.0, deadline - time.monotonic())))
            pause_s *= 2
        if result is None:
            raise FlightError(
                f"no answer to the switch to {ap.mode_name} within {MODE_TIMEOUT_S:g} s"
            )
        raise FlightError(f"switch to {ap.mode_name} refused: {result_name(result)}")

    async def _fly(self) -> int:
        """Fly the plan until touchdown (or a signal's landing), then disarm."""
        loop, telemetry = self.loop, self.telemetry
        lost_s = self.args.heartbeat_timeout_s
        landing_now = False
        seen_in_mode = False  # a HEARTBEAT showed the vehicle armed in our mode
        confirmed_s = -math.inf  # when the latest such HEARTBEAT arrived
        while True:
            await self._supervise()
            if self.emergency_stop:
                self._ended("interrupted", "SIGQUIT: emergency stop")
                loop.stop()
                await self._disarm(force=True)
                return EXIT_INTERRUPTED
            if self.signals >= 2 or (self.signals and self.autopilot.lands_itself):
                self._ended("interrupted", "signal")
                await self._hand_back(hold=False)
                return EXIT_INTERRUPTED
            if self.signals == 1 and not landing_now:
                self._ended("interrupted", "signal")
                here, heading = loop.position, telemetry.sample.state[5]
                landing = landing_segment(here, self.home[2])
                loop.replan(Sequence(here, [landing], heading))
                landing_now = True
            if time.monotonic() - telemetry.sample.arrival_s > lost_s:
                raise FlightError(f"no telemetry for {lost_s:g} s: the vehicle is lost")
            if telemetry.stale(time.monotonic()):
                continue  # judge the vehicle's state on fresh telemetry, not on a gap
            if telemetry.restarts:
                self.vehicle_restarted = True
                raise FlightError(
                    "the vehicle restarted (its time_boot_ms went back)", hand_back=False
                )
            in_mode = self._in_mode()
            if seen_in_mode and not in_mode:
                if not telemetry.armed and self._landing_at_ground():
                    warn("the vehicle disarmed itself at touchdown")
                    return EXIT_INTERRUPTED if self.signals else 0
                # armed and not seen in our mode since telemetry came back: a failsafe of ours
                recovered_s = loop.recovered_s
                if not (telemetry.armed and recovered_s is not None and confirmed_s < recovered_s):
                    raise FlightError(
                        f"the vehicle left {self.autopilot.mode_name} or disarmed: it has control",
                        hand_back=False,
                    )
                await self._retake()
                continue
            if in_mode:
                seen_in_mode, confirmed_s = True, telemetry.heartbeat_s
            self._tell_resets()
            self._note_liftoff()
            self._check_hover_thrust()
            if self.autopilot.lands_itself and self._landing_started():
                return await self._land_by_autopilot()
            if self._landing_at_ground() and self._touched_down():
                break
        await self._disarm(force=False, patience_s=LANDED_TIMEOUT_S)
        return EXIT_INTERRUPTED if self.signals else 0

    def _check_hover_thrust(self) -> None:
        """Once, in flight: an external-force estimate that holds much of the weight says the
        vehicle file's mass or thrust is wrong (so are the controller's gains): say so."""
        loop = self.loop
        if self._hover_checked or loop.flight_time_s < HOVER_CHECK_S:
            return
        self._hover_checked = True
        share = float(loop.force_ned[2]) / self.vehicle.weight_n  # + down: heavier than filed
        if abs(share) > HOVER_MISMATCH_SHARE:
            more = "more" if share > 0 else "less"
            warn(
                f"the vehicle needs {abs(share) * 100:.0f} % {more} thrust to hover than "
                f"--vehicle {self.vehicle.name} says: fly it with the file "
                f"`mavquad identify {self.log_dir} --out FILE.toml` writes"
            )

    def _in_mode(self) -> bool:
        """The latest HEARTBEAT shows the vehicle armed in our offboard mode."""
        telemetry = self.telemetry
        return telemetry.armed and telemetry.heartbeat.custom_mode == self.autopilot.custom_mode

    async def _retake(self) -> None:
        """After a link loss the vehicle failed safe (still armed): once telemetry is back, switch
        to the offboard mode again (generic resumes EXTERNAL on our setpoints by itself; PX4 and
        ArduPilot need the request) and note how long that took."""
        noticed = time.monotonic()
        warn(f"the vehicle left {self.autopilot.mode_name} during a link loss: taking it back")
        await self._until(lambda: not self.telemetry.stale(time.monotonic()))
        await self._set_mode()
        try:
            async with asyncio.timeout(MODE_TIMEOUT_S):
                await self._until(self._in_mode)
        except TimeoutError:
            raise FlightError(
                f"{self.autopilot.mode_name} accepted but not shown within {MODE_TIMEOUT_S:g} s"
            ) from None
        self.retakes_s.append(time.monotonic() - noticed)
        warn(f"back in {self.autopilot.mode_name} after {self.retakes_s[-1]:.2f} s")

    def _note_liftoff(self) -> None:
        """Log when the vehicle leaves the ground (it says so, or it is LIFTOFF_M up)."""
        if self.liftoff_s is not None:
            return
        in_air = self.telemetry.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
        if in_air or self.telemetry.sample.state[2] < self.home[2] - LIFTOFF_M:
            self.liftoff_s = self.loop.flight_time_s
            warn(f"airborne {self.liftoff_s:.2f} s after the take-off started")

    def _landing_started(self) -> bool:
        start_s, _ = self.loop.plan.trajectory.span_s("landing")
        return self.loop.plan_time_s >= start_s

    async def _land_by_autopilot(self) -> int:
        """The pattern is flown: stop commanding, the autopilot's LAND, wait for its disarm."""
        self.loop.stop()
        if await self._autopilot_lands("landing"):
            return 0
        raise FlightError(
            f"the autopilot's {self.autopilot.land_name} did not land and disarm the vehicle "
            f"(waited up to {AUTOPILOT_LAND_TIMEOUT_S:g} s)",
            hand_back=False,
        )

    def _landing_at_ground(self) -> bool:
        """The plan is landing and its reference has reached the ground."""
        loop = self.loop
        start_s, _ = loop.plan.trajectory.span_s("landing")
        return loop.plan_time_s >= start_s and loop.ref_state[2] >= self.home[2]

    def _touched_down(self) -> bool:
        """Landed (as the vehicle or its telemetry says), or out of time for it."""
        if self.telemetry.on_ground(self.home[2]):
            return True
        _, end_s = self.loop.plan.trajectory.span_s("landing")
        if self.loop.plan_time_s > end_s + LANDED_TIMEOUT_S:
            warn(f"no touchdown {LANDED_TIMEOUT_S:g} s after the landing: disarming anyway")
            return True
        return False

    async def _disarm(self, force: bool, patience_s: float = 0.0) -> None:
        """Disarm; a refusal is asked again for patience_s (its land detector may lag ours)."""
        params = (0, FORCE_DISARM) if force else (0,)
        deadline = time.monotonic() + patience_s
        while True:
            result = await self._command(
                mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, params, ARM_TIMEOUT_S
            )
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                return
            if result is None and not self.telemetry.armed:
                warn("no answer to disarming, but the HEARTBEAT shows the vehicle disarmed")
                return
            if time.monotonic() >= deadline:
                raise FlightError(f"disarm refused: {result_name(result)}: the vehicle is armed")
            await self._supervise()

    async def _command(self, command: int, params, timeout_s: float) -> int | None:
        return await command_long(self.link, self.telemetry, command, params, timeout_s)

    async def _hand_back_if_armed(self) -> None:
        """After an error: if the vehicle may still be armed, hand it to the autopilot."""
        if self.autopilot is None or self.link is None:
            return
        if self.telemetry.heartbeat is not None and not self.telemetry.armed:
            return
        try:
            await self._hand_back(hold=True)
        except Exception as exc:  # the last resort must not raise past the landing either
            warn(f"error while handing back: {type(exc).__name__}: {exc}")

    async def _hand_back(self, hold: bool) -> None:
        """Stop commanding; the autopilot's hold mode (if hold) to brake, then its LAND; wait
        for it to land and disarm itself (a disarm is asked for on the ground only)."""
        if self.loop is not None:
            self.loop.stop()
        ap = self.autopilot
        if hold:
            result = await self._set_mode_once(ap.hold_params)
            warn(f"handing back: {ap.hold_name}: {result_name(result)}")
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                await asyncio.sleep(HOLD_S)
        if not await self._autopilot_lands("handing back", HANDBACK_LAND_TIMEOUT_S):
            warn(f"the vehicle is still armed {HANDBACK_LAND_TIMEOUT_S:g} s after the hand-back")

    async def _autopilot_lands(self, why: str, timeout_s: float = AUTOPILOT_LAND_TIMEOUT_S):
        """Switch to the autopilot's LAND and wait for it to disarm the vehicle by itself; on
        the ground but still armed after timeout_s, disarm.  True once disarmed, False at once
        if LAND is refused."""
        ap, telemetry = self.autopilot, self.telemetry
        result = await self._set_mode_once(ap.land_params)
        warn(f"{why}: {ap.land_name}: {result_name(result)}")
        if result != mavlink2.MAV_RESULT_ACCEPTED and telemetry.armed:
            return False
        deadline = time.monotonic() + timeout_s
        while telemetry.armed and time.monotonic() < deadline:
            await asyncio.sleep(SUPERVISOR_PERIOD_S)
        if not telemetry.armed:
            warn("the autopilot landed and disarmed the vehicle")
            return True
        if self.home is not None and telemetry.on_ground(self.home[2]):
            await self._disarm(force=False, patience_s=LANDED_TIMEOUT_S)
            return True
        return False

    async def _set_mode_once(self, params) -> int | None:
        """DO_SET_MODE to a custom mode (param2, param3); its result (None: unanswered)."""
        return await self._command(
            mavlink2.MAV_CMD_DO_SET_MODE,
            (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *params),
            MODE_TIMEOUT_S,
        )

    def _snapshot(self) -> StatusSnapshot:
        """What the status line shows of the flight now."""
        loop, telemetry = self.loop, self.telemetry
        state = telemetry.sample.state
        stats = loop.stats
        return StatusSnapshot(
            phase=self._phase(),
            mode=self.autopilot.name_mode(telemetry.heartbeat),
            armed=telemetry.armed,
            position_error_m=float(np.linalg.norm(state[:3] - loop.ref_state[:3])),
            tilt_deg=math.degrees(tilt_rad(state[3], state[4])),
            on_time_share=stats.on_time_share,
            link_share=1.0 - stats.safe_ticks / stats.ticks if stats.ticks else None,
        )

    def _phase(self) -> str:
        """The mission segment the plan's clock is in (the landing after a replan)."""
        plan, t_s = self.loop.plan.trajectory, self.loop.plan_time_s
        phase = "before take-off"
        for segment, start_s in zip(plan.segments, plan.start_s, strict=True):
            if t_s >= start_s:
                phase = segment.name or "pattern"
        return phase

    async def _supervise(self) -> None:
        """Wait one supervisor period; raise what the control loop died of, if it did."""
        await asyncio.sleep(SUPERVISOR_PERIOD_S)
        if self.loop.flying:
            self.status.update(self._snapshot())
        if self.loop.trip is not None:
            raise GuardTripped(self.loop.trip)
        if self._loop_task.done():
            self._loop_task.result()
            raise FlightError("the control loop stopped")

    async def _until(self, condition) -> None:
        while not condition():
            await self._supervise()

    async def _close(self) -> None:
        self.status.end()
        if self.loop is not None:
            self.loop.stop()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self.recorder is not None:
            self.recorder.close()
        await self.link.close()
