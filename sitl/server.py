"""The SITL daemon: one simulated vehicle served on MAVLink links, in real time or in lockstep.

Real time: physics runs in whole steps up to "now" of a monotonic clock (scaled by the speed
factor) whenever the loop wakes for the next telemetry sample, and before any setpoint or
command is applied, so a setpoint acts from the instant it arrived. Lockstep: see
docs/PROTOCOL.md; time advances one control period per setpoint that echoes the last tick.
Status streams (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE), the counters' STATUSTEXT, the
stats file and housekeeping run on wall time. What arrives is handled by sitl.inbox.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import os
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.core.vehicle import Vehicle
from mavquad.heap import freeze_heap
from mavquad.mavlink.link import LinkError, MavLink
from mavquad.mavlink.signing import SignatureStreams
from mavquad.mavlink.transports import parse_url
from sitl.command_handler import CommandHandler
from sitl.config import SitlConfig
from sitl.counters import Counters
from sitl.inbox import COMPONENT_ID, SYSTEM_ID, Inbox
from sitl.profiles import PROFILES, Mode
from sitl.simulated_vehicle import Simulator
from sitl.streams import (
    SIM,
    TICK_MESSAGES,
    WALL,
    Schedule,
    VehicleMessages,
    default_rates_hz,
    statustext_messages,
)
from sitl.throttle import ChangedLines, link_rejection_line, link_rejections, write_json

logger = logging.getLogger("sitl")

MAX_SLEEP_S = 0.01  # the real-time loop wakes at least this often (the failsafe's latency)
MAX_LAG_S = 0.25  # simulated time this far behind the clock slips instead of catching up
# lockstep: a controller whose HEARTBEAT came this recently is alive (MAVSDK's 3 s): unless
# the autopilot flies the vehicle itself, time waits for it however slow its setpoints
# (issue 15: a loaded host), and its stream counts as lost only once its heartbeats stop too
CONTROLLER_ALIVE_S = 3.0
COUNTERS_TEXT_PERIOD_S = 1.0  # at most one round of counters STATUSTEXT per this
STATS_PERIOD_S = 1.0  # the stats file is rewritten this often
CPU_WINDOW_S = 1.0  # SYS_STATUS load is the CPU share over this window
UNSIGNED_ACCEPTED = (mavlink2.MAVLINK_MSG_ID_RADIO_STATUS,)  # with a key, as PX4 and ArduPilot


class SitlServer:
    """The vehicle, its links and its clocks; `await run(stop)` serves until stop is set.

    signing_key (32 bytes) makes every link sign what it sends and drop what is not signed
    with it, except RADIO_STATUS; it is kept here only, never in the config or a log.
    """

    def __init__(
        self, config: SitlConfig, vehicle: Vehicle, signing_key: bytes | None = None
    ) -> None:
        self.config = config
        self.profile = PROFILES[config.profile]
        self.sim = Simulator(config, vehicle, self.profile)
        self.messages = VehicleMessages(self.sim, config, self.profile)
        self.links: dict[str, MavLink] = {}
        self.schedules: dict[str, Schedule] = {}
        self.counters = Counters()
        self.commands = CommandHandler(
            self.sim, self.messages, self.schedules.__getitem__, config.lockstep
        )
        self.inbox = Inbox(self)
        self.overruns = 0
        self._signing_key = signing_key
        self._signature_streams: SignatureStreams = {}  # one replay state for every link
        self._steps_per_tick = max(1, round(config.physics_rate_hz / config.rate_hz))
        self._steps_per_wall_s = config.physics_rate_hz * config.speed_factor
        self._clock_base = (time.monotonic(), 0)  # (wall s, simulated steps) in real time
        self._tick_ms: int | None = None  # lockstep: time_boot_ms of the last tick sent
        self._tick_wall = 0.0
        self._free_running = False
        self._controller_heard_s = -math.inf  # lockstep: wall time of its latest HEARTBEAT
        self._setpoint_wall: float | None = None  # lockstep: wall time of the last valid setpoint
        self._woken = asyncio.Event()
        self._status: tuple | None = None  # last (base_mode, custom_mode, system_status) sent
        self._statustext_id = 0
        self._counter_texts = ChangedLines(COUNTERS_TEXT_PERIOD_S)
        self._started = time.monotonic()
        self._cpu_mark = (self._started, time.process_time())
        self._summary_mark = self._cpu_mark
        self._stats_failed = False

    @property
    def signing(self) -> bool:
        return self._signing_key is not None

    def change_signing_key(self, key: bytes, initial_timestamp: int) -> None:
        """SETUP_SIGNING: every link signs and verifies with key from now on."""
        self._signing_key = key
        for link in self.links.values():
            link.change_signing_key(key, initial_timestamp)

    # --- life cycle --------------------------------------------------------------------------

    async def open_links(self) -> None:
        """Open the offboard and gcs links (a link given as 'none' is left out)."""
        c = self.config
        specs = (
            ("offboard", c.offboard, c.offboard_source_port),
            ("gcs", c.gcs, c.gcs_source_port),
        )
        opened = []  # logged once all are open: a failing link must be the only output
        try:
            for link_id, (name, url, source_port) in enumerate(specs):
                if url.strip().lower() == "none":
                    continue
                try:
                    udpout = parse_url(url).kind == "udpout"
                    tlog = Path(c.tlog_dir) / f"{name}.tlog" if c.tlog_dir else None
                    link = await MavLink.open(
                        url,
                        SYSTEM_ID,
                        COMPONENT_ID,
                        tlog_path=tlog,
                        signing_key=self._signing_key,
                        accept_unsigned=UNSIGNED_ACCEPTED.__contains__,
                        source_port=source_port if udpout else None,
                        answer_senders=True,
                        signing_link_id=link_id,
                        signature_streams=self._signature_streams,
                    )
                except LinkError as exc:
                    raise LinkError(f"{name} link: {exc}") from None
                link.on_message(functools.partial(self.inbox.dispatch, name))
                self.links[name] = link
                rates = default_rates_hz(c, self.profile, name)
                self.schedules[name] = Schedule(rates, c.physics_rate_hz)
                signed = ", signed" if link.signing else ""
                opened.append(f"{name} link {url} (local {link.local_address}{signed})")
        except BaseException:
            await self.close()
            raise
        if not self.links:
            raise LinkError("no link to serve: both --offboard and --gcs are none")
        for line in opened:
            logger.info(line)

    async def close(self) -> None:
        for link in self.links.values():
            await link.close()
        self.links.clear()

    async def run(self, stop: asyncio.Event) -> None:
        """Open the links and serve until stop is set; a failing loop is re-raised."""
        if self.config.tlog_dir:
            try:
                Path(self.config.tlog_dir).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                folder = self.config.tlog_dir
                raise ValueError(f"cannot create tlog folder {folder}: {_reason(exc)}") from None
        self._write_stats_or_raise()  # before the links, so that a bad path is the only output
        await self.open_links()
        self._write_stats()
        mode = "lockstep" if self.config.lockstep else f"real time x{self.config.speed_factor:g}"
        logger.info(
            "serving %s profile, vehicle %s, %s", self.profile.name, self.sim.vehicle.name, mode
        )
        physics = self._lockstep_loop() if self.config.lockstep else self._realtime_loop()
        freeze_heap()
        tasks = [asyncio.create_task(physics), asyncio.create_task(self._wall_loop())]
        tasks.append(asyncio.create_task(stop.wait()))
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            results = await asyncio.gather(*tasks, return_exceptions=True)
            self._log_summary()
            self._write_stats(final=True)
            await self.close()
        for result in results:
            if isinstance(result, Exception):
                raise result

    # --- clocks ------------------------------------------------------------------------------

    def _steps_now(self) -> float:
        """Physics steps (with the fraction of the next) the real-time clock has reached."""
        wall0, steps0 = self._clock_base
        return steps0 + (time.monotonic() - wall0) * self._steps_per_wall_s

    def vehicle_time_ns(self) -> int:
        """The vehicle's own clock, that of time_boot_ms, in ns (TIMESYNC's tc1)."""
        steps = self.sim.steps if self.config.lockstep else max(self.sim.steps, self._steps_now())
        return round(steps * 1e9 / self.config.physics_rate_hz)

    def catch_up(self) -> None:
        """Real time: integrate up to now, sending each sample stream as it falls due."""
        if self.config.lockstep:
            return
        sim = self.sim
        target = math.floor(self._steps_now())
        if (target - sim.steps) * sim.dt_s > MAX_LAG_S:
            self.overruns += 1
            if self.overruns == 1 or self.overruns % 100 == 0:
                logger.warning("cannot keep up with real time: clock slipped (%d)", self.overruns)
            self._clock_base = (time.monotonic(), sim.steps)
            target = sim.steps
        while True:
            due_at = self._next_sample_step()
            if due_at <= sim.steps:
                self._send_samples()
                continue
            if sim.steps >= target:
                break
            sim.advance_steps(int(min(target, due_at)) - sim.steps)
        self.flush_events()

    def _next_sample_step(self) -> float:
        return min((s.next_due(SIM) for s in self.schedules.values()), default=math.inf)

    async def _realtime_loop(self) -> None:
        self._clock_base = (time.monotonic(), self.sim.steps)
        while True:
            self.catch_up()
            wait_s = (self._next_sample_step() - self._steps_now()) / self._steps_per_wall_s
            await asyncio.sleep(min(MAX_SLEEP_S, max(0.0, wait_s)))

    async def _lockstep_loop(self) -> None:
        """Tick on echoes; without one for lockstep_timeout_s, tick in real time until one comes.

        The setpoint stream's age is also watched on the wall clock, so that the failsafe
        reacts failsafe_timeout_s after the last setpoint even while simulated time stands still.
        """
        period_s = self._steps_per_tick * self.sim.dt_s / self.config.speed_factor
        self._send_tick()
        while True:
            self._expire_stale_stream()
            wait_for = period_s if self._free_running else self.config.lockstep_timeout_s
            deadline = self._tick_wall + wait_for
            wake = min(deadline, self._stream_deadline())
            if (left := wake - time.monotonic()) > 0:
                self._woken.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(left):
                        await self._woken.wait()
                continue
            if time.monotonic() < deadline:
                continue  # the stream deadline passed: expired at the top of the loop
            if not self._free_running and self._waits_for_controller():
                self._tick_wall = time.monotonic()  # wait another lockstep_timeout_s
                continue
            if not self._free_running:
                logger.warning(
                    "lockstep: no setpoint echoed time_boot_ms %d for %.1f s: running in real time",
                    self._tick_ms,
                    wait_for,
                )
                self._free_running = True
            self.sim.advance_steps(self._steps_per_tick)
            self._send_tick()
            if time.monotonic() - deadline < MAX_LAG_S:
                self._tick_wall = deadline  # keep the real-time cadence through short stalls
            # let the links be read between ticks: a plant slower than real time catches up
            # tick after tick, and would otherwise leave commands unanswered for seconds
            await asyncio.sleep(0)

    def controller_heard(self) -> None:
        """An onboard controller's HEARTBEAT came (lockstep waits for a live one)."""
        self._controller_heard_s = time.monotonic()

    def _waits_for_controller(self) -> bool:
        """Lockstep: time waits for a live controller that streams setpoints, unless the
        autopilot itself flies the vehicle (its hold, landing or take-off, or POSCTL in the
        air): that needs time to run.  A controller that streams none yet is waiting for the
        vehicle's estimate itself: time runs for it (it stood still, and both waited)."""
        if self._setpoint_wall is None:
            return False
        if time.monotonic() - self._controller_heard_s >= CONTROLLER_ALIVE_S:
            return False
        commander = self.sim.commander
        in_air_idle = commander.mode == Mode.IDLE and not self.sim.plant.on_ground
        own = commander.mode in (Mode.HOLD, Mode.LAND, Mode.TAKEOFF) or in_air_idle
        return not (commander.armed and own)

    def _stream_deadline(self) -> float:
        """Lockstep: wall time at which the setpoint stream counts as lost (inf: not streaming;
        while time waits for a live controller, once its heartbeats stop)."""
        if self._setpoint_wall is None:
            return math.inf
        if self._waits_for_controller():
            return self._controller_heard_s + CONTROLLER_ALIVE_S
        return self._setpoint_wall + self.config.failsafe_timeout_s

    def _expire_stale_stream(self) -> None:
        if time.monotonic() >= self._stream_deadline():
            self._setpoint_wall = None
            self.sim.expire_setpoints()
            self.flush_events()

    def setpoint_applied(self, echo_ms: int) -> None:
        """A valid setpoint was handed to the simulator; in lockstep it may advance time."""
        if not self.config.lockstep:
            self.flush_events()
            return
        self._setpoint_wall = time.monotonic()
        self._woken.set()  # the loop recomputes when the stream would count as lost
        if echo_ms != self._tick_ms:
            self.flush_events()
            return
        if self._free_running:
            logger.info("lockstep: echoes are back")
        self._free_running = False
        self.sim.advance_steps(self._steps_per_tick)
        self._send_tick()

    # --- sending -----------------------------------------------------------------------------

    def _broadcast(self, msg) -> None:
        for link in self.links.values():
            link.send(msg)

    def _send(self, links, msg_id: int) -> None:
        """Build and send one telemetry message; a failure to pack is counted, not raised."""
        if not self.messages.available(msg_id):
            return
        try:
            msg = self.messages.message(msg_id)
            for link in links:
                link.send(msg)
        except Exception as exc:
            self.counters.add("telemetry_errors")
            logger.debug("message %d not sent: %r", msg_id, exc)

    def _send_samples(self, skip: tuple[int, ...] = ()) -> None:
        due: dict[int, list[MavLink]] = {}
        for name, link in self.links.items():
            for msg_id in self.schedules[name].due(SIM, self.sim.steps, skip):
                due.setdefault(msg_id, []).append(link)
        for msg_id, links in due.items():
            self._send(links, msg_id)

    def _send_tick(self) -> None:
        for msg_id in TICK_MESSAGES:
            self._send(self.links.values(), msg_id)
        self._send_samples(skip=TICK_MESSAGES)
        self._tick_ms = self.sim.time_boot_ms
        self._tick_wall = time.monotonic()
        self.flush_events()

    def statustext(self, severity: int, text: str) -> None:
        """Send text on every link; long texts go out as numbered chunks."""
        self._statustext_id = self._statustext_id % 65535 + 1
        for msg in statustext_messages(severity, text, self._statustext_id):
            self._broadcast(msg)

    def flush_events(self) -> None:
        """Announce the commander's decisions, and send a HEARTBEAT at once when state changed."""
        commander = self.sim.commander
        for severity, text in commander.messages:
            level = logging.WARNING if severity <= mavlink2.MAV_SEVERITY_WARNING else logging.INFO
            logger.log(level, text)
            self.statustext(severity, text)
        commander.messages.clear()
        heartbeat = self.messages.heartbeat()
        status = (heartbeat.base_mode, heartbeat.custom_mode, heartbeat.system_status)
        if status != self._status:
            self._status = status
            self._broadcast(heartbeat)

    async def _wall_loop(self) -> None:
        """Status streams on wall time, CPU share, counters STATUSTEXT, stats file, summary."""
        summary_next = time.monotonic() + self.config.summary_period_s
        stats_next = time.monotonic() + STATS_PERIOD_S
        while True:
            now = time.monotonic()
            for name, link in self.links.items():
                for msg_id in self.schedules[name].due(WALL, now):
                    self._send((link,), msg_id)
            if now - self._cpu_mark[0] >= CPU_WINDOW_S:
                self.messages.cpu_share = self._cpu_share(self._cpu_mark)
                self._cpu_mark = (now, time.process_time())
            for text in self._counter_texts.due(now, self._rejection_lines()):
                logger.warning(text)
                self.statustext(mavlink2.MAV_SEVERITY_WARNING, text)
            if now >= stats_next:
                stats_next = now + STATS_PERIOD_S
                self._write_stats()
            if now >= summary_next:
                summary_next += self.config.summary_period_s
                self._log_summary()
            next_due = min(
                (s.next_due(WALL) for s in self.schedules.values()), default=now + MAX_SLEEP_S
            )
            await asyncio.sleep(min(0.1, max(0.005, next_due - time.monotonic())))

    # --- what the vehicle tells about itself -------------------------------------------------

    def _rejection_lines(self) -> dict[str, str]:
        """The counters' summaries: one per kind of input refused, one per link that refused."""
        lines = self.counters.rejection_lines()
        for name, link in self.links.items():
            if line := link_rejection_line(name, link.stats):
                lines[f"link {name}"] = line
        return lines

    @staticmethod
    def _cpu_share(mark: tuple[float, float]) -> float:
        wall = time.monotonic() - mark[0]
        return (time.process_time() - mark[1]) / wall if wall > 0 else 0.0

    def _log_summary(self) -> None:
        """One line: simulated time, mode, links, counters and CPU share since the last line."""
        sim, commander = self.sim, self.sim.commander
        links = []
        for name, link in self.links.items():
            refused = " ".join(f"{k}={v}" for k, v in link_rejections(link.stats).items())
            stats = link.stats
            links.append(f"{name} rx={stats.rx_packets} tx={stats.tx_packets} {refused}".strip())
        logger.info(
            "t=%.1f s %s %s | %s | counters: %s | overruns=%d | cpu=%.1f%%",
            sim.time_s,
            "armed" if commander.armed else "disarmed",
            self.profile.mode_names[commander.mode] + (" (failsafe)" if commander.failsafe else ""),
            " | ".join(links),
            self.counters.summary(),
            self.overruns,
            100.0 * self._cpu_share(self._summary_mark),
        )
        self._summary_mark = (time.monotonic(), time.process_time())

    def stats(self, final: bool = False) -> dict:
        """State and every counter, as written to --stats-file (docs/PROTOCOL.md)."""
        commander = self.sim.commander
        return {
            "pid": os.getpid(),
            "final": final,
            "wall_time_s": time.time(),
            "uptime_s": time.monotonic() - self._started,
            "time_boot_ms": self.sim.time_boot_ms,
            "profile": self.profile.name,
            "lockstep": self.config.lockstep,
            "armed": commander.armed,
            "position_ned": [float(v) for v in self.sim.plant.x[:3]],  # the truth, m
            "on_ground": bool(self.sim.plant.on_ground),
            "mode": self.profile.mode_names[commander.mode],
            "failsafe": commander.failsafe,
            "ready": commander.ready,
            "system_status": commander.system_status,
            "signing": self.signing,
            **self.counters.as_dict(),
            "links": {name: link.stats.as_dict() for name, link in self.links.items()},
            "overruns": self.overruns,
            "cpu_share": self.messages.cpu_share,
        }

    def _write_stats_or_raise(self) -> None:
        """The first write: an unusable --stats-file stops the daemon before it serves."""
        try:
            self._write_stats(raise_errors=True)
        except OSError as exc:
            path = self.config.stats_file
            raise ValueError(f"cannot write stats file {path}: {_reason(exc)}") from None

    def _write_stats(self, final: bool = False, raise_errors: bool = False) -> None:
        if not self.config.stats_file:
            return
        try:
            write_json(self.config.stats_file, self.stats(final))
            self._stats_failed = False
        except OSError as exc:
            if raise_errors:
                raise
            if not self._stats_failed:  # say it once, not every second
                logger.error("cannot write stats file %s: %s", self.config.stats_file, exc)
            self._stats_failed = True


def _reason(exc: OSError) -> str:
    """'no such file or directory', from an OSError."""
    return (exc.strerror or str(exc)).lower()
