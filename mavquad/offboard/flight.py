"""`mavquad fly`: fly a MAVLink vehicle offboard with the MPC or LQR controller.

The flow: wait for an autopilot HEARTBEAT (component 1; within HEARTBEAT_TELL_S it says where
it listens, and hints at the usual mistakes: udpin/udpout, port, system id; the log folder
and flight.tlog are made once it answers) -> pick the output its autopilot type
takes (`mavquad.offboard.outputs`: which message, which offboard mode, which samples) -> ask
for its samples (ATTITUDE and LOCAL_POSITION_NED, or ODOMETRY) at the loop rate, and its status
-> find its state before sending anything that moves it (`preflight.find_start_state`: armed, its
EXTENDED_SYS_STATE landed state, altitude over home, mode): airborne, it is taken over where it
is (`--takeover hold`, the default) or left as it is (`--takeover refuse`, exit 1); see "In the
air" below -> on the ground:
wait, with progress on stderr, for its position estimate and pre-arm readiness, then check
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
With --end hold the mission has no landing: once the pattern is flown the vehicle is handed to
the autopilot's position hold (HOLD, AUTO.LOITER, LOITER), still flying, exit 0.

In the air (issue 14: zero thrust at a hovering vehicle dropped it): the loop streams hover
thrust, level, at its heading (never less thrust than hovering needs) for PRESTREAM_S; then
the offboard mode (retried); then at once the plan from where the vehicle is (a TAKEOVER_S
hold, the pattern, the landing unless --end hold) with a fresh estimate: no arming, no
take-off.  The named states it passes through (`mavquad.offboard.states`) are said on stderr
and kept in summary.json.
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
emergency stop, disarms in flight (forced: the vehicle falls), in every state: every wait of
the flight and of the hand-back looks for it.  Before take-off (or before a take-over's mode
switch) a signal ends the program with exit 4, the vehicle left as it was.

The guard (`mavquad.guard`, limits in `ControllerConfig.guard`) checks every tick in flight; a
tripped tick's command is never sent.  A trip, and every error while the vehicle is armed (an
exception in the telemetry handler included: the link records it, `_supervise` raises it),
ends our commands and hands the vehicle back by a ladder (`mavquad.offboard.handback`): the
autopilot's hold mode, then its LAND, else our controller lands it, else LAND again until it
disarms.  No exit while armed, but for SIGQUIT or a lost link (no HEARTBEAT for
--heartbeat-timeout-s: the autopilot's own failsafe has it, exit 1).  The status line says
who is landing it; summary.json has the ladder's steps ("handback") and "landed_by".
A trip exits 3.  `--inject-fault KIND@SECONDS` (tests) raises once in the telemetry handler,
or turns the controller's command NaN, at that flight time.

Logs in --log DIR: flight.tlog (both directions), flight.csv (`FLIGHT_COLUMNS`, flushed every
0.5 s), metrics.json (`mavquad report`) and summary.json (loop, latency and step statistics).
Exit status: 0 flown (landed and disarmed, by us or the autopilot, or with --end hold handed
back still flying), 1 the vehicle refused or was lost, an airborne vehicle refused
(--takeover refuse), or an error in flight (handed back, landed), 2 bad input or no vehicle,
3 the guard tripped (handed back, landed), 4 interrupted by a signal (landed; SIGQUIT:
disarmed where it was; before take-off: left as it was).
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
from mavquad.core.vehicle import FLOWN_VEHICLE, vehicle_toml
from mavquad.heap import freeze_heap
from mavquad.mavlink.client import VehicleClient
from mavquad.mavlink.commands import result_name
from mavquad.mavlink.link import MavLink
from mavquad.mavlink.telemetry import ONBOARD_COMPONENT, Telemetry
from mavquad.offboard.errors import (
    EXIT_INTERRUPTED,
    EXIT_REFUSED,
    EXIT_USAGE,
    EmergencyStopped,
    FlightError,
    GuardTripped,
    Interrupted,
    LinkLost,
)
from mavquad.offboard.handback import (
    ARM_TIMEOUT_S,
    LAND_ANSWER_S,
    LANDED_TIMEOUT_S,
    HandBack,
    OwnLanding,
    never,
)
from mavquad.offboard.hover_refit import refit_to_hover
from mavquad.offboard.landing import landing_at_ground, landing_started, lifted_off, touched_down
from mavquad.offboard.loop import FLIGHT_COLUMNS, ControlLoop, warn
from mavquad.offboard.options import FlightOptions
from mavquad.offboard.outputs import Autopilot, autopilot_for, make_output
from mavquad.offboard.preflight import (
    ROUND_TRIP_TIMEOUT_S,
    SUPERVISOR_PERIOD_S,
    autopilot_hover_thrust,
    check_output,
    check_telemetry_rate,
    find_start_state,
    heartbeat_awaited,
    read_attitude_p,
    require_bits,
    wait_heartbeat,
    wait_ready,
    wait_round_trip,
)
from mavquad.offboard.rate_check import TickCost
from mavquad.offboard.recorder import CsvRecorder
from mavquad.offboard.states import State, StateLog
from mavquad.offboard.status import Progress, StatusLine, StatusSnapshot
from mavquad.planning.heading import turned_pattern
from mavquad.planning.trajectories import (
    LANDING_BELOW_M,
    Segment,
    Sequence,
    SmoothMove,
    landing_segment,
    mission,
)

PRESTREAM_S = 1.0  # setpoints stream this long before mode switch and arming (PX4: > 2 Hz, ~1 s)
MODE_TIMEOUT_S = 5.0
STREAM_ACK_TIMEOUT_S = 1.0  # SET_MESSAGE_INTERVAL is only a request: no ACK is not an error
AUTOPILOT_LAND_TIMEOUT_S = 40.0  # for its LAND to disarm (PX4 SIH from 1 m: ~10 s)
EXTENDED_SYS_STATE_HZ = 5.0
# the hover thrust is learned in the settle after the take-off, or in the hold after a
# take-over, from this long into it (the climb's end, the mode switch, are over by then)
LEARN_AFTER_S = 0.75
TAKEOVER_S = 3.0  # the plan holds where the vehicle was taken over this long: the mode
# switch (after PRESTREAM_S of setpoints) falls inside it, then the pattern starts
FAULTS = ("telemetry", "nan-command")  # --inject-fault KIND@SECONDS (flight time)


def estimator_settings(config: ControllerConfig, ap: Autopilot, odometry_seen: bool) -> dict:
    """The noise our estimator assumes and what it fuses, over config's: the autopilot's own,
    where its samples came as its entry expects (PX4's EKF2 over ODOMETRY, ArduPilot's over
    ATTITUDE and LOCAL_POSITION_NED), unless config has its own [noise]."""
    defaults = ControllerConfig()
    untold = config.noise == defaults.noise and config.measured == defaults.measured
    if untold and odometry_seen == ap.odometry and ap.noise is not None:
        return {"noise": ap.noise, "measured": ap.measured or defaults.measured}
    return {}


class Flight:
    """One `mavquad fly`: the supervisor around the control loop."""

    def __init__(
        self,
        options: FlightOptions,
        vehicle,
        config: ControllerConfig,
        pattern,
        log_dir: Path,
        signing_key: bytes | None = None,
        after_restart: bool = False,
    ):
        self.options, self.vehicle, self.config, self.pattern = options, vehicle, config, pattern
        self.log_dir, self._signing_key = log_dir, signing_key
        self.after_restart = after_restart  # the vehicle restarted: it must have booted anew
        self.telemetry = Telemetry(options.target_system)
        self.link: MavLink | None = None
        self.client: VehicleClient | None = None  # the vehicle's commands, over link
        self.loop: ControlLoop | None = None
        self.recorder: CsvRecorder | None = None
        self.tick_cost: TickCost | None = None  # the tick timed before take-off (run_from_args)
        self.autopilot: Autopilot | None = None
        self.output_name = options.output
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
        self._refusal: str | None = None  # why the plan cannot go on with what was learned
        self.states = StateLog(warn)
        self.airborne = False  # taken over in the air (no take-off)
        self.handback: list[str] = []  # the hand-back ladder's steps, as said on stderr
        self.landed_by: str | None = None  # "autopilot" or "mavquad", once it landed
        self._fault = options.inject_fault  # (kind, flight time s) or None
        self._fault_armed = False  # the telemetry handler raises at the next message
        self.ladder: HandBack | None = None  # the hand-back, once it began
        quiet = options.quiet
        self.status = StatusLine(quiet=quiet)  # the live line on stderr while flying
        self.progress = Progress(quiet=quiet)  # a line now and then while waiting
        self._signalled = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._loop_task: asyncio.Task | None = None

    async def run(self) -> int:
        """Fly; returns the exit status after printing why on stderr if not 0."""
        self.link = await MavLink.open(
            self.options.connect,
            self.options.target_system,
            ONBOARD_COMPONENT,
            signing_key=self._signing_key,
            refused_fails=True,  # tcp: to a closed port fails now, not after a heartbeat wait
        )
        self.client = VehicleClient(self.link, self.telemetry)
        self.link.on_message(self._on_message)
        self.telemetry.on_text = lambda text: warn(f"vehicle: {text}")
        running = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            running.add_signal_handler(sig, self._on_signal)
        running.add_signal_handler(signal.SIGQUIT, self._on_emergency_stop)
        try:
            self._tasks.append(asyncio.create_task(self.client.heartbeats()))
            self._tasks.append(asyncio.create_task(self.client.timesync(self._compensate)))
            await self._prepare()
            if self.airborne:
                await self._take_over()
            else:
                await self._take_off()
            return await self._fly()
        except Interrupted:
            return await self._interrupted_before_take_off()
        except EmergencyStopped:
            return EXIT_INTERRUPTED
        except LinkLost as exc:
            warn(f"error: {exc}")
            self._ended("error", str(exc))
            return exc.code
        except FlightError as exc:
            warn(f"error: {exc}")
            self._ended("guard" if isinstance(exc, GuardTripped) else "error", str(exc))
            stopped = await self._hand_back_if_armed() if exc.hand_back else None
            return stopped or exc.code
        except Exception as exc:  # no exception escapes while the vehicle is armed
            warn(f"error: {type(exc).__name__}: {exc}")
            self._ended("error", f"{type(exc).__name__}: {exc}")
            return await self._hand_back_if_armed() or EXIT_REFUSED
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGQUIT):
                running.remove_signal_handler(sig)
            await self._close()

    def _on_message(self, msg) -> None:
        """The link's callback: telemetry's handler (`--inject-fault telemetry`: raising once,
        as a bug in it would; the link records it, the supervisor hands back)."""
        if self._fault_armed:
            self._fault_armed = False
            raise RuntimeError("injected fault in the telemetry handler")
        self.telemetry.handle(msg)

    async def _interrupted_before_take_off(self) -> int:
        """A signal before take-off (or before the take-over): nothing of ours flies the
        vehicle yet; exit 4 (SIGQUIT: disarmed first, forced, wherever it is)."""
        self._ended("interrupted", "signal before take-off")
        if self.emergency_stop and self.telemetry.armed:
            await self._emergency_disarm()
            return EXIT_INTERRUPTED
        if self.airborne and self.autopilot is not None and self._in_mode():
            # mavquad-sitl's generic profile: our stream took its hold over by itself
            await self._set_mode_once(self.autopilot.hold_params)
        warn("interrupted before take-off: the vehicle is left as it was")
        return EXIT_INTERRUPTED

    def _on_signal(self) -> None:
        self.signals += 1
        self._signalled.set()
        if self.loop is not None and self.loop.flying:
            if self.signals == 1:
                warn("signal: landing (again: the autopilot lands it; SIGQUIT: emergency stop)")
            elif self.signals == 2:
                warn("second signal: handing the landing to the autopilot")

    def _on_emergency_stop(self) -> None:
        """SIGQUIT: the documented emergency stop, a forced disarm wherever the vehicle is;
        every wait of the flight and the hand-back looks for it (`_check_stop`)."""
        self.emergency_stop = True
        self._signalled.set()
        warn("SIGQUIT: emergency stop, disarming now")

    async def _check_stop(self) -> None:
        """SIGQUIT came: disarm (forced) and end (EmergencyStopped); the link lost: LinkLost."""
        if self.emergency_stop:
            await self._emergency_disarm()
            raise EmergencyStopped
        lost_s = self.options.heartbeat_timeout_s
        if self.link is not None and time.monotonic() - self.telemetry.heartbeat_s > lost_s:
            raise LinkLost(lost_s)

    async def _emergency_disarm(self) -> None:
        """SIGQUIT's forced disarm: our commands stop, the disarm is sent until it is shown."""
        self._ended("interrupted", "SIGQUIT: emergency stop")
        if self.loop is not None:
            self.loop.stop()
        self.emergency_stop = False  # acted on: the disarm's own waits must not recurse
        with contextlib.suppress(FlightError):
            await self.disarm(force=True)
        self.states.enter(State.DONE, "emergency stop")

    def _ended(self, outcome: str, reason: str | None) -> None:
        """Note how and when (flight time) the flight ended, once: the first cause counts."""
        if self.outcome != "flown":
            return
        self.outcome, self.outcome_reason = outcome, reason
        if self.loop is not None and self.loop.flying:
            self.ended_at_s = self.loop.flight_time_s

    def _compensate(self, round_trip_s: float | None) -> None:
        """The client's TIMESYNC (once a second): hand the delay to compensate to the loop."""
        override_ms = self.options.telemetry_delay_ms
        if self.loop is not None:
            measured = round_trip_s or 0.0
            self.loop.delay_s = measured if override_ms is None else override_ms / 1e3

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
        options = self.options
        heartbeat = await self._before_take_off(
            wait_heartbeat(options, self.telemetry, self.link, self.progress)
        )
        if heartbeat is None:
            raise FlightError(
                f"no heartbeat from a vehicle within {options.heartbeat_timeout_s:g} s: "
                + heartbeat_awaited(options, self.telemetry, self.link),
                EXIT_USAGE,
            )
        self._open_logs()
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
        check_output(self.output_name, ap)
        # in lockstep the vehicle sends ATTITUDE and LOCAL_POSITION_NED every tick (our loop runs
        # one tick per sample), whatever else it streams: mavquad-sitl's px4 profile sends
        # ODOMETRY at PX4's 30 Hz beside them
        self.telemetry.odometry = ap.odometry and not options.lockstep
        self.telemetry.params_bytewise = ap.params_bytewise
        streams = [(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, EXTENDED_SYS_STATE_HZ)]
        if ap.prearm_check:
            streams.append((mavlink2.MAVLINK_MSG_ID_SYS_STATUS, EXTENDED_SYS_STATE_HZ))
        if not options.lockstep:  # in lockstep the vehicle sends its samples every tick by itself
            samples = [mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
            streams += [(message_id, self.config.rate_hz) for message_id in samples]
        for message_id, rate_hz in streams:
            result = await self._before_take_off(
                self.client.request_stream(message_id, rate_hz, STREAM_ACK_TIMEOUT_S)
            )
            if result != mavlink2.MAV_RESULT_ACCEPTED:
                name = mavlink2.mavlink_map[message_id].msgname
                warn(f"the vehicle did not accept streaming {name}: {result_name(result)}")
        if ap.odometry and not options.lockstep:  # PX4 streams it anyway (mavquad-sitl has none:
            # unanswered here, its refusal would answer the next request instead)
            self.client.request_stream_unanswered(
                mavlink2.MAVLINK_MSG_ID_ODOMETRY, self.config.rate_hz
            )
        # before anything that could move it: is it flying, and may we take it?
        self.airborne = await self._before_take_off(
            find_start_state(self.telemetry, ap, self.states, self.progress, options.takeover)
        )
        # ready before the loop starts (a loop run long on the ground, through the estimator's
        # jumps at boot, starts its flight badly), unless it cannot be in the mode it is in
        # (`preflight.wait_ready`): then once in our mode, before arming; in the air: flying
        # is ready
        mode = self.telemetry.heartbeat.custom_mode
        if not self.airborne:
            prearm = mode not in (ap.custom_mode, ap.land_custom_mode)
            await self._before_take_off(wait_ready(self.telemetry, ap, self.progress, prearm))
        if ap.required_bits is not None:
            await self._before_take_off(
                require_bits(self.client, ap, *ap.required_bits, options.set_guid_options)
            )
        if not options.lockstep and options.telemetry_delay_ms is None:
            await self._measure_round_trip()
        self._tell_resets()  # those on the ground so far: the plan's origin is taken after them
        first = self.telemetry.sample
        self.home = first.state[:3].copy()
        if self.airborne:  # the ground under it: the local origin's height (where it booted)
            self.home[2] = max(0.0, float(first.state[2]))
        # the MPC's floor sits as deep as the landing goes, so it never holds the vehicle off
        # the ground it lands on
        self.config = config = replace(
            self.config,
            floor_altitude_m=-(self.home[2] + LANDING_BELOW_M),
            **estimator_settings(self.config, ap, self.telemetry.odometry_seen),
        )
        self.mission = self._mission(first.state[5])
        attitude_p = options.attitude_p
        if self.output_name == "attitude" and attitude_p is None:
            attitude_p = await self._before_take_off(read_attitude_p(self.client, ap))
        output = make_output(
            self.output_name,
            self.link,
            self.vehicle,
            options.target_system,
            1.0 / config.rate_hz,
            attitude_p,
        )
        await self._before_take_off(self._start_at_autopilot_hover(output))
        self.recorder = CsvRecorder(self.log_dir / "flight.csv", FLIGHT_COLUMNS)
        self.loop = ControlLoop(
            self.telemetry,
            output,
            self.vehicle,
            config,
            self.mission,
            options.lockstep,
            self.recorder,
        )
        self.loop.airborne = self.airborne
        self._compensate(self.telemetry.round_trip_s)  # from the first tick, not a second on
        freeze_heap()
        self._start_loop()

    async def _measure_round_trip(self) -> None:
        """Before anything flies: the link's round trip, which the loop compensates from its
        first tick (`preflight.wait_round_trip`); without one, say that it goes uncompensated."""
        if self.telemetry.round_trip_s is None:
            warn("waiting for the link's round trip (a TIMESYNC answer) before flying")
        if not await self._before_take_off(wait_round_trip(self.telemetry, self.progress)):
            warn(
                f"no TIMESYNC answer within {ROUND_TRIP_TIMEOUT_S:g} s: the link's delay is "
                "not compensated (--telemetry-delay-ms sets one)"
            )

    def _start_loop(self) -> None:
        """Run the control loop as a task (again after `ControlLoop.resume`)."""
        self._loop_task = asyncio.create_task(self.loop.run())
        self._tasks.append(self._loop_task)

    def _open_logs(self) -> None:
        """A vehicle answered: make the log folder, write the vehicle file flown (vehicle.toml,
        `mavquad identify`'s base) and start flight.tlog (not before, so a wrong --connect
        leaves nothing behind)."""
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            (self.log_dir / FLOWN_VEHICLE).write_text(
                vehicle_toml(self.vehicle, ["the vehicle file this flight was flown with"])
            )
        except OSError as exc:
            raise FlightError(f"cannot create --log {self.log_dir}: {exc}", EXIT_USAGE) from None
        tlog = self.log_dir / "flight.tlog"
        tlog.unlink(missing_ok=True)
        self.link.start_tlog(tlog)

    def _mission(self, heading_rad: float, here=None) -> Sequence:
        """The plan, from home on the ground: take-off, the pattern (turned to the heading with
        --pattern-frame heading), landing (--end land); taken over in the air, from where the
        vehicle is (or here): a hold of TAKEOVER_S (the mode switch), the pattern, landing
        (--end land)."""
        if here is None:
            here = self.telemetry.sample.state[:3].copy()
        self._mission_from = (heading_rad, here)  # to plan the same mission again
        pattern = self.pattern
        if self.options.pattern_frame == "heading":
            pattern = turned_pattern(pattern, heading_rad)
        if not self.airborne:
            planned = mission(pattern, self.home, heading_rad, self.options.takeoff_altitude_m)
            if self.options.end == "land":
                return planned
            return Sequence(self.home, list(planned.segments[:-1]), heading_rad)
        hold = Segment(SmoothMove(here, here, TAKEOVER_S), TAKEOVER_S, name="takeover")
        segments = [hold, *pattern]
        if self.options.end == "land":
            flown = Sequence(here, segments)
            segments.append(landing_segment(flown.end_ned, self.home[2]))
        return Sequence(here, segments, heading_rad)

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

    async def _start_at_autopilot_hover(self, output) -> None:
        """Send thrust scaled to the autopilot's own hover thrust (its parameter) until ours is
        learned: a vehicle file far off would otherwise climb or sink at the take-over (ArduPilot
        with the default file: 0.50 sent where 0.37 hovers, the guard tripped 0.5 s in)."""
        told = await autopilot_hover_thrust(self.client, self.autopilot)
        if told is None:
            return
        filed = output.filed_hover_thrust
        output.thrust_scale = told / filed
        warn(
            f"until the hover thrust is learned: the autopilot's, "
            f"{self.autopilot.hover_thrust_param} {told:.3f} (--vehicle "
            f"{self.vehicle.name}: {filed:.3f})"
        )

    async def _take_off(self) -> None:
        """Stream setpoints for PRESTREAM_S, switch to the offboard mode and arm (in the order
        the autopilot wants), wait its spool-up, then start the plan from where the vehicle is
        (its estimate may have reset or jumped since the handshake).  The estimator restarts
        there, so the time on the ground winds nothing up.  A signal meanwhile lands once
        airborne."""
        since = time.monotonic(), self.telemetry.sample.seq
        ticks = self._prestream_ticks
        await self._before_take_off(self._until(lambda: self.loop.sent >= ticks))
        if not self.options.lockstep:  # in lockstep the loop's rate is the vehicle's
            check_telemetry_rate(self.telemetry, since, self.config.rate_hz)
        elif self.loop.vehicle_skipped_ticks > self.loop.sent / 2:
            raise FlightError(
                "--lockstep: the vehicle's clock runs without waiting for our setpoints (it is "
                "not in lockstep): drop --lockstep, or start mavquad-sitl --lockstep",
                EXIT_USAGE,
            )
        if not self.autopilot.arm_first:
            await self._set_mode()
        ready = wait_ready(self.telemetry, self.autopilot, self.progress, prearm=True, settled=True)
        await self._before_take_off(ready)
        await self._arm()
        self.states.enter(State.ARMED_ON_GROUND)
        if self.autopilot.arm_first:
            try:
                await self._set_mode()
            except FlightError:
                with contextlib.suppress(FlightError):
                    await self.disarm(force=False)  # still on the ground
                raise
        armed_s = time.monotonic()
        await self._until(lambda: time.monotonic() - armed_s >= self.autopilot.spool_s)
        self._tell_resets()
        sample = self.telemetry.sample
        self.home = sample.state[:3].copy()
        self.mission = self._mission(sample.state[5])
        # the plan first, then its clock: building it (20-40 ms, more under load) holds the event
        # loop, and a clock started before would skip that far into the take-off's ramp
        self.loop.replan(self.mission)
        self.loop.start()
        self._learn_hover_in("settle")
        self.states.enter(State.AIRBORNE_UNDER_US, "take-off")

    async def _take_over(self) -> None:
        """Airborne: PRESTREAM_S of setpoints that hold it (hover thrust, level: the loop's
        safe command, `ControlLoop.airborne`), then the switch to the offboard mode (retried
        with backoff; a signal before it leaves the vehicle as it is), and at once the plan
        from where the vehicle is then (a hold, the pattern) with a fresh estimate.  No
        arming, no spool-up, no take-off.  The controller does not run before the switch: an
        estimator that predicts our commands act, while the autopilot flies, drifts off."""
        loop = self.loop
        self.mission = self._mission(self.telemetry.sample.state[5])
        loop.replan(self.mission)  # built now: building it holds the event loop
        self.liftoff_s = 0.0
        ticks = self._prestream_ticks
        first = loop.sent
        await self._before_take_off(self._until(lambda: loop.sent - first >= ticks))
        await self._set_mode()
        loop.start()
        self._learn_hover_in("takeover")
        self.states.enter(State.AIRBORNE_UNDER_US, f"{self.autopilot.mode_name} in the air")

    async def _arm(self) -> None:
        result = await self.client.arm(ARM_TIMEOUT_S)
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
            result = await self.client.set_mode(ap.mode_params, left)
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
        lost_s = self.options.heartbeat_timeout_s
        landing_now = False
        seen_in_mode = False  # a HEARTBEAT showed the vehicle armed in our mode
        confirmed_s = -math.inf  # when the latest such HEARTBEAT arrived
        while True:
            await self._supervise()
            await self._check_stop()
            self._inject_fault_if_due()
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
                self.states.enter(State.LANDING, "signal")
            if self.options.end == "hold" and not landing_now and self._pattern_done():
                return await self._end_in_hold()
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
                if not telemetry.armed and landing_at_ground(loop, self.home[2]):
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
            if landing_started(loop):
                self.states.enter(State.LANDING, "the plan's landing")
            if self.autopilot.lands_itself and landing_started(loop):
                return await self._land_by_autopilot()
            ground_z = self.home[2]
            if landing_at_ground(loop, ground_z) and touched_down(loop, telemetry, ground_z):
                break
        await self.disarm(force=False, patience_s=LANDED_TIMEOUT_S)
        self.landed_by = "mavquad"
        self.states.enter(State.DONE, "landed and disarmed")
        return EXIT_INTERRUPTED if self.signals else 0

    def _inject_fault_if_due(self) -> None:
        """--inject-fault KIND@SECONDS, once its flight time came: the telemetry handler
        raises at its next message, or the controller's command turns NaN (its reference)."""
        if self._fault is None or self.loop.flight_time_s < self._fault[1]:
            return
        kind, self._fault = self._fault[0], None
        warn(f"injecting the fault {kind} at {self.loop.flight_time_s:.2f} s")
        if kind == "telemetry":
            self._fault_armed = True
        else:
            self.loop.poison_reference()

    def _pattern_done(self) -> bool:
        """The mission's plan (not a landing replanned since) has been flown to its end."""
        loop = self.loop
        return loop.plan.trajectory is self.mission and loop.plan_time_s >= self.mission.duration_s

    async def _end_in_hold(self) -> int:
        """--end hold: stop commanding, the autopilot's position hold (retried with backoff),
        shown in its HEARTBEAT; the vehicle flies on under the autopilot: exit 0."""
        ap = self.autopilot
        self.loop.stop()
        self.states.enter(State.HANDED_BACK, f"--end hold: {ap.hold_name}")
        result = await self._set_mode_retried(ap.hold_params, MODE_TIMEOUT_S)
        self.step(f"--end hold: {ap.hold_name}: {result_name(result)}")
        shown = result == mavlink2.MAV_RESULT_ACCEPTED and await self.watch_for(
            MODE_TIMEOUT_S, lambda: self.telemetry.heartbeat.custom_mode == ap.hold_custom_mode
        )
        if not shown:
            raise FlightError(f"--end hold: {ap.hold_name} not taken: {result_name(result)}")
        altitude_m = self.home[2] - float(self.telemetry.sample.state[2])
        warn(f"handed back: {ap.hold_name}, still flying {altitude_m:.2f} m over home")
        self.states.enter(State.DONE, f"{ap.hold_name} flies it")
        return 0

    def _learn_hover_in(self, name: str) -> None:
        """Learn the hover thrust in the mission's hover called name, after LEARN_AFTER_S."""
        start_s, end_s = self.mission.span_s(name)
        self.loop.on_hover_learned = self._hover_learned
        self.loop.learn_hover_thrust((start_s + LEARN_AFTER_S, end_s))

    def _hover_learned(self, scale: float) -> None:
        """Called by the loop in the tick the hover thrust is learned (it sends with it from
        then on), before the pattern: the pattern fitted to the thrust learned
        (`refit_to_hover`), or, where it does not fit, the loop stopped and the flight ended,
        handed back (`_supervise`)."""
        config = self.config
        refit = refit_to_hover(
            scale,
            self.vehicle,
            self.pattern,
            self.options,
            config.plan_limits,
            config.yaw_return_s,
            self.log_dir,
        )
        if refit.refusal is not None:
            self._refusal = refit.refusal
            self.loop.stop()
        elif refit.pattern is not None:
            self.pattern = refit.pattern
            self.mission = self._mission(*self._mission_from)
            self.loop.reshape(self.mission)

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
        """Log when the vehicle leaves the ground."""
        if self.liftoff_s is None and lifted_off(self.telemetry, self.home[2]):
            self.liftoff_s = self.loop.flight_time_s
            warn(f"airborne {self.liftoff_s:.2f} s after the take-off started")

    async def _land_by_autopilot(self) -> int:
        """The pattern is flown: stop commanding, the landing ladder (`HandBack.land`): the
        autopilot's LAND, else ours; returns once disarmed."""
        self.loop.stop()
        self.landed_by = await self._ladder().land("landing", AUTOPILOT_LAND_TIMEOUT_S)
        return EXIT_INTERRUPTED if self.signals else 0

    async def disarm(self, force: bool, patience_s: float = 0.0) -> None:
        """Disarm; a refusal is asked again for patience_s (its land detector may lag ours)."""
        deadline = time.monotonic() + patience_s
        while True:
            result = await self.client.disarm(ARM_TIMEOUT_S, force)
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                return
            if result is None and not self.telemetry.armed:
                warn("no answer to disarming, but the HEARTBEAT shows the vehicle disarmed")
                return
            if time.monotonic() >= deadline:
                raise FlightError(f"disarm refused: {result_name(result)}: the vehicle is armed")
            await self._pause()

    async def _hand_back_if_armed(self) -> int | None:
        """After an error: if the vehicle may still be armed, hand it to the autopilot (the
        ladder, `HandBack.hand_back`); EXIT_INTERRUPTED if SIGQUIT ended it, else None."""
        if self.autopilot is None or self.link is None:
            return None
        if self.telemetry.heartbeat is not None and not self.telemetry.armed:
            return None
        try:
            await self._hand_back(hold=True)
        except EmergencyStopped:
            return EXIT_INTERRUPTED
        except LinkLost as exc:
            warn(f"while handing back: {exc}")
        except Exception as exc:  # the last resort must not raise past the landing either
            warn(f"error while handing back: {type(exc).__name__}: {exc}")
        return None

    async def _hand_back(self, hold: bool) -> None:
        """Stop commanding and climb the hand-back ladder (`HandBack.hand_back`); returns once
        disarmed (SIGQUIT: EmergencyStopped; the link lost: LinkLost)."""
        if self.loop is not None:
            self.loop.stop()
        self.landed_by = await self._ladder().hand_back(hold)

    @property
    def _prestream_ticks(self) -> int:
        """The setpoints streamed for PRESTREAM_S before a switch to the offboard mode."""
        return math.ceil(PRESTREAM_S * self.config.rate_hz)

    def _ladder(self) -> HandBack:
        """The hand-back ladder for the vehicle as it is now (its status line phase shown)."""
        own = None
        if self.loop is not None:
            own = OwnLanding(self.loop, self._start_loop, self._set_mode, self._prestream_ticks)
        self.ladder = HandBack(
            self, self.client, self.telemetry, self.autopilot, self.states, self.home[2], own
        )
        return self.ladder

    def step(self, text: str) -> None:
        """One step of the hand-back, said on stderr and kept for summary.json."""
        self.handback.append(text)
        warn(text)

    async def _pause(self) -> None:
        """One supervisor period in the hand-back: SIGQUIT and a lost link end it
        (`_check_stop`), the status line goes on; a telemetry-handler error is only told (the
        hand-back is what it would cause)."""
        await asyncio.sleep(SUPERVISOR_PERIOD_S)
        await self._check_stop()
        if self.link is not None and (error := self.link.take_callback_error()):
            warn(f"the telemetry handler raised {type(error).__name__}: {error}")
        if self.loop is not None and self.loop.flying:
            self.status.update(self._snapshot())

    async def watch_for(self, timeout_s: float, condition) -> bool:
        """Pause until condition() or timeout_s; whether it came."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() >= deadline:
                return False
            await self._pause()
        return True

    async def _set_mode_retried(self, params, timeout_s: float) -> int | None:
        """DO_SET_MODE until accepted or timeout_s, with backoff; its last result."""
        deadline = time.monotonic() + timeout_s
        pause_s, result = 0.25, None
        while (left := deadline - time.monotonic()) > 0:
            result = await self._set_mode_once(params, min(left, LAND_ANSWER_S))
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                return result
            await self.watch_for(min(pause_s, max(0.0, deadline - time.monotonic())), never)
            pause_s *= 2
        return result

    async def _set_mode_once(self, params, timeout_s: float = MODE_TIMEOUT_S) -> int | None:
        """DO_SET_MODE to a custom mode (param2, param3); its result (None: unanswered)."""
        return await self.client.set_mode(params, timeout_s)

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
        """The mission segment the plan's clock is in (the landing after a replan); in the
        hand-back, who is landing it."""
        if self.ladder is not None and self.ladder.phase is not None:
            return self.ladder.phase
        plan, t_s = self.loop.plan.trajectory, self.loop.plan_time_s
        phase = "before take-off"
        for segment, start_s in zip(plan.segments, plan.start_s, strict=True):
            if t_s >= start_s:
                phase = segment.name or "pattern"
        return phase

    async def _supervise(self) -> None:
        """Wait one supervisor period; raise what the control loop died of, if it did, or
        what the telemetry handler raised (it is the receive path: flying on would be flying
        on stale state)."""
        await asyncio.sleep(SUPERVISOR_PERIOD_S)
        if error := self.link.take_callback_error():
            raise FlightError(f"the telemetry handler raised {type(error).__name__}: {error}")
        if self.loop.flying:
            self.status.update(self._snapshot())
        if self.loop.trip is not None:
            raise GuardTripped(self.loop.trip)
        if self._refusal is not None:
            raise FlightError(self._refusal)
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
