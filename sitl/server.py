"""The SITL daemon: one simulated vehicle served on MAVLink links, in real time or in lockstep.

Real time: physics runs in whole steps up to "now" of a monotonic clock (scaled by the speed
factor) whenever the loop wakes for the next telemetry sample, and before any setpoint or
command is applied, so a setpoint acts from the instant it arrived. Lockstep: see
docs/PROTOCOL.md; time advances one control period per setpoint that echoes the last tick.
Status streams (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE) and housekeeping run on wall time.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.link import LinkError, MavLink
from mavquad.transports import parse_url
from mavquad.vehicle import Vehicle
from sitl.commands import Command, CommandHandler
from sitl.config import SitlConfig
from sitl.counters import Counters
from sitl.profiles import PROFILES
from sitl.setpoints import SetpointError, actuator_setpoint, attitude_setpoint
from sitl.simulator import Simulator
from sitl.telemetry import (
    SIM,
    TICK_MESSAGES,
    WALL,
    Schedule,
    Telemetry,
    default_rates_hz,
    statustext_messages,
)

logger = logging.getLogger("sitl")

SYSTEM_ID, COMPONENT_ID = 1, 1
MAX_SLEEP_S = 0.02  # the real-time loop wakes at least this often
MAX_LAG_S = 0.25  # simulated time this far behind the clock slips instead of catching up
COUNTERS_TEXT_PERIOD_S = 1.0  # at most one counters STATUSTEXT per this
CPU_WINDOW_S = 1.0  # SYS_STATUS load is the CPU share over this window
_LINK_ERRORS = (
    "rx_bad_crc",
    "rx_bad_signature",
    "rx_unsigned_rejected",
    "rx_mavlink1",
    "rx_unknown_id",
    "rx_other_errors",
    "tx_errors",
)


def _addressed_to_us(msg) -> bool:
    """Target system and component are ours or broadcast (0)."""
    return msg.target_system in (0, SYSTEM_ID) and msg.target_component in (0, COMPONENT_ID)


class SitlServer:
    """The vehicle, its links and its clocks; `await run(stop)` serves until stop is set."""

    def __init__(self, config: SitlConfig, vehicle: Vehicle) -> None:
        self.config = config
        self.profile = PROFILES[config.profile]
        self.sim = Simulator(config, vehicle, self.profile)
        self.telemetry = Telemetry(self.sim, config, self.profile)
        self.links: dict[str, MavLink] = {}
        self.schedules: dict[str, Schedule] = {}
        self.counters = Counters()
        self.commands = CommandHandler(
            self.sim, self.telemetry, self.schedules.__getitem__, config.lockstep
        )
        self.overruns = 0
        self._steps_per_tick = max(1, round(config.physics_rate_hz / config.rate_hz))
        self._steps_per_wall_s = config.physics_rate_hz * config.speed_factor
        self._clock_base = (time.monotonic(), 0)  # (wall s, simulated steps) in real time
        self._tick_ms: int | None = None  # lockstep: time_boot_ms of the last tick sent
        self._tick_wall = 0.0
        self._free_running = False
        self._woken: asyncio.Event | None = None
        self._status: tuple | None = None  # last (base_mode, custom_mode, system_status) sent
        self._statustext_id = 0
        self._counters_text_wall = -math.inf
        self._peers: set[tuple[str, int, int]] = set()
        self._cpu_mark = (time.monotonic(), time.process_time())
        self._summary_mark = self._cpu_mark
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_ACTUATOR_CONTROL_TARGET": self._on_setpoint,
            "SET_ATTITUDE_TARGET": self._on_setpoint,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
        }

    # --- life cycle --------------------------------------------------------------------------

    async def open_links(self) -> None:
        """Open the offboard and gcs links (a link given as 'none' is left out)."""
        c = self.config
        specs = (
            ("offboard", c.offboard, c.offboard_source_port),
            ("gcs", c.gcs, c.gcs_source_port),
        )
        rates = default_rates_hz(c)
        try:
            for name, url, source_port in specs:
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
                        source_port=source_port if udpout else None,
                        answer_senders=True,
                    )
                except LinkError as exc:
                    raise LinkError(f"{name} link: {exc}") from None
                link.on_message(functools.partial(self._dispatch, name))
                self.links[name] = link
                self.schedules[name] = Schedule(rates, c.physics_rate_hz)
                logger.info("%s link %s (local %s)", name, url, link.local_address)
        except BaseException:
            await self.close()
            raise
        if not self.links:
            raise LinkError("no link to serve: both --offboard and --gcs are none")

    async def close(self) -> None:
        for link in self.links.values():
            await link.close()
        self.links.clear()

    async def run(self, stop: asyncio.Event) -> None:
        """Open the links and serve until stop is set; a failing loop is re-raised."""
        if self.config.tlog_dir:
            Path(self.config.tlog_dir).mkdir(parents=True, exist_ok=True)
        await self.open_links()
        self._woken = asyncio.Event()
        mode = "lockstep" if self.config.lockstep else f"real time x{self.config.speed_factor:g}"
        logger.info(
            "serving %s profile, vehicle %s, %s", self.profile.name, self.sim.vehicle.name, mode
        )
        physics = self._lockstep_loop() if self.config.lockstep else self._realtime_loop()
        tasks = [asyncio.create_task(physics), asyncio.create_task(self._wall_loop())]
        stopper = asyncio.create_task(stop.wait())
        try:
            await asyncio.wait([stopper, *tasks], return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (stopper, *tasks):
                task.cancel()
            results = await asyncio.gather(stopper, *tasks, return_exceptions=True)
            self._log_summary()
            await self.close()
        for result in results:
            if isinstance(result, Exception):
                raise result

    # --- clocks ------------------------------------------------------------------------------

    def _steps_now(self) -> int:
        """Physics steps the real-time clock has reached."""
        wall0, steps0 = self._clock_base
        return steps0 + math.floor((time.monotonic() - wall0) * self._steps_per_wall_s)

    def _catch_up(self) -> None:
        """Real time: integrate up to now, sending each sample stream as it falls due."""
        if self.config.lockstep:
            return
        sim = self.sim
        target = self._steps_now()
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
        self._flush_events()

    def _next_sample_step(self) -> float:
        return min((s.next_due(SIM) for s in self.schedules.values()), default=math.inf)

    async def _realtime_loop(self) -> None:
        self._clock_base = (time.monotonic(), self.sim.steps)
        while True:
            self._catch_up()
            wait_s = (self._next_sample_step() - self._steps_now()) / self._steps_per_wall_s
            await asyncio.sleep(min(MAX_SLEEP_S, max(0.0, wait_s)))

    async def _lockstep_loop(self) -> None:
        """Tick on echoes; without one for lockstep_timeout_s, tick in real time until one comes."""
        period_s = self._steps_per_tick * self.sim.dt_s / self.config.speed_factor
        self._send_tick()
        while True:
            wait_for = period_s if self._free_running else self.config.lockstep_timeout_s
            deadline = self._tick_wall + wait_for
            if (left := deadline - time.monotonic()) > 0:
                self._woken.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(left):
                        await self._woken.wait()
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

    def _lockstep_echo(self) -> None:
        """A setpoint echoed the last tick: integrate one control period and send the next."""
        if self._free_running:
            logger.info("lockstep: echoes are back")
        self._free_running = False
        self.sim.advance_steps(self._steps_per_tick)
        self._send_tick()
        self._woken.set()

    # --- sending -----------------------------------------------------------------------------

    def _broadcast(self, msg) -> None:
        for link in self.links.values():
            link.send(msg)

    def _send(self, links, msg_id: int) -> None:
        """Build and send one telemetry message; a failure to pack is counted, not raised."""
        try:
            msg = self.telemetry.message(msg_id)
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
        self._flush_events()

    def _statustext(self, severity: int, text: str) -> None:
        """Send text on every link; long texts go out as numbered chunks."""
        self._statustext_id = self._statustext_id % 65535 + 1
        for msg in statustext_messages(severity, text, self._statustext_id):
            self._broadcast(msg)

    def _flush_events(self) -> None:
        """Announce the commander's decisions, and send a HEARTBEAT at once when state changed."""
        commander = self.sim.commander
        for severity, text in commander.messages:
            level = logging.WARNING if severity <= mavlink2.MAV_SEVERITY_WARNING else logging.INFO
            logger.log(level, text)
            self._statustext(severity, text)
        commander.messages.clear()
        heartbeat = self.telemetry.heartbeat()
        status = (heartbeat.base_mode, heartbeat.custom_mode, heartbeat.system_status)
        if status != self._status:
            self._status = status
            self._broadcast(heartbeat)

    async def _wall_loop(self) -> None:
        """Status streams on wall time, CPU share, counters STATUSTEXT and the summary line."""
        summary_next = time.monotonic() + self.config.summary_period_s
        while True:
            now = time.monotonic()
            for name, link in self.links.items():
                for msg_id in self.schedules[name].due(WALL, now):
                    self._send((link,), msg_id)
            if now - self._cpu_mark[0] >= CPU_WINDOW_S:
                self.telemetry.cpu_share = self._cpu_share(self._cpu_mark)
                self._cpu_mark = (now, time.process_time())
            if (
                self.counters.rejected_changed()
                and now - self._counters_text_wall >= COUNTERS_TEXT_PERIOD_S
            ):
                self._counters_text_wall = now
                text = self.counters.rejected_text()
                logger.warning(text)
                self._statustext(mavlink2.MAV_SEVERITY_WARNING, text)
            if now >= summary_next:
                summary_next += self.config.summary_period_s
                self._log_summary()
            next_due = min(
                (s.next_due(WALL) for s in self.schedules.values()), default=now + MAX_SLEEP_S
            )
            await asyncio.sleep(min(0.1, max(0.005, next_due - time.monotonic())))

    @staticmethod
    def _cpu_share(mark: tuple[float, float]) -> float:
        wall = time.monotonic() - mark[0]
        return (time.process_time() - mark[1]) / wall if wall > 0 else 0.0

    def _log_summary(self) -> None:
        """One line: simulated time, mode, links, counters and CPU share since the last line."""
        sim, commander = self.sim, self.sim.commander
        links = []
        for name, link in self.links.items():
            stats = link.stats
            errors = sum(getattr(stats, k) for k in _LINK_ERRORS)
            links.append(f"{name} rx={stats.rx_packets} tx={stats.tx_packets} errors={errors}")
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

    # --- receiving ---------------------------------------------------------------------------

    def _dispatch(self, link: str, msg) -> None:
        """Route one good message; nothing a peer sends may stop the daemon."""
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return
        if msg.get_srcSystem() == SYSTEM_ID and msg.get_srcComponent() == COMPONENT_ID:
            self.counters.add("ignored_own_identity")
            return
        try:
            handler(link, msg)
        except Exception as exc:
            self.counters.add("handler_errors")
            logger.error("handling %s from %s failed: %r", msg.get_type(), link, exc)
            logger.debug("handler failure", exc_info=True)

    def _on_heartbeat(self, link: str, msg) -> None:
        peer = (link, msg.get_srcSystem(), msg.get_srcComponent())
        if peer not in self._peers:
            self._peers.add(peer)
            logger.info(
                "%s link: peer %d/%d (type %d, autopilot %d) from %s",
                link,
                peer[1],
                peer[2],
                msg.type,
                msg.autopilot,
                self.links[link].peer,
            )

    def _on_timesync(self, link: str, msg) -> None:
        if msg.tc1 == 0:
            now_ns = self.sim.steps * round(self.sim.dt_s * 1e9)
            self.links[link].send(mavlink2.MAVLink_timesync_message(now_ns, msg.ts1))

    def _on_ping(self, link: str, msg) -> None:
        """Answer a PING request (target 0/0) as PX4 does; MAVSDK measures latency with it."""
        if msg.target_system == 0 and msg.target_component == 0:
            reply = mavlink2.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
            )
            self.links[link].send(reply)

    def _on_command(self, link: str, msg) -> None:
        if not _addressed_to_us(msg):
            self.counters.add("ignored_command_for_other")
            return
        cmd = Command.from_message(msg)
        self._catch_up()
        reply = self.commands.handle(cmd, link)
        if not self.commands.supports(cmd.command):
            self.counters.add("unsupported_command")
            logger.debug("unsupported command %d from %s", cmd.command, link)
        ack = mavlink2.MAVLink_command_ack_message(
            cmd.command, reply.result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self.links[link].send(ack)
        if reply.text:
            if reply.notify:
                logger.warning("command %d from %s: %s", cmd.command, link, reply.text)
                self._statustext(mavlink2.MAV_SEVERITY_WARNING, reply.text)
            else:
                logger.debug("command %d from %s: %s", cmd.command, link, reply.text)
        for answer in reply.then_send:
            self.links[link].send(answer)
        self._flush_events()

    def _on_setpoint(self, link: str, msg) -> None:
        if not _addressed_to_us(msg):
            self.counters.add("ignored_setpoint_for_other")
            return
        kind = msg.get_type()
        if kind != self.profile.setpoint_message:
            self.counters.add("rejected_unsupported_by_profile")
            return
        actuator = kind == "SET_ACTUATOR_CONTROL_TARGET"
        try:
            sp = actuator_setpoint(msg) if actuator else attitude_setpoint(msg)
        except SetpointError as exc:
            self.counters.add(f"rejected_{exc.kind}")
            logger.debug("%s from %s rejected: %s", kind, link, exc)
            return
        self._catch_up()
        if actuator:
            self.sim.actuator_setpoint(sp)
            echo_ms = sp.time_usec // 1000
        else:
            self.sim.attitude_setpoint(sp)
            echo_ms = sp.time_boot_ms
        if self.config.lockstep and echo_ms == self._tick_ms:
            self._lockstep_echo()
        else:
            self._flush_events()
