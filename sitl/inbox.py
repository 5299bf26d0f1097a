"""What the SITL does with each good message its links deliver: check, count, apply, answer.

The links have already dropped bad frames (and, with a key, anything not signed with it).
Here nothing a peer sends may stop the daemon or reach the vehicle unchecked: setpoints and
commands are validated (sitl.setpoints, sitl.command_handler), input for other systems or that must
not be flown is counted by kind, and refusals are told through a Throttle so that a flood of
bad commands cannot become a flood of STATUSTEXT.
"""

from __future__ import annotations

import logging
import time
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.link import MavLink
from sitl.command_handler import Command, CommandHandler, Reply
from sitl.config import SitlConfig
from sitl.counters import Counters
from sitl.params import Parameters, parameter_table
from sitl.profiles import Profile
from sitl.setpoints import SetpointError, actuator_setpoint, attitude_setpoint
from sitl.simulated_vehicle import Simulator
from sitl.throttle import Throttle

logger = logging.getLogger("sitl")

SYSTEM_ID, COMPONENT_ID = 1, 1  # the vehicle on every link (MAV_COMP_ID_AUTOPILOT1)
REFUSAL_TEXTS_PER_S = 5  # refusals told as STATUSTEXT and logged per second; the rest counted
PARAM_ANSWERS_PER_S = 20  # parameter and mission-list requests answered per second (the rest
# counted): a flood of requests must not turn into a bigger flood of answers
MAX_PEERS_LOGGED = 16  # distinct (link, system, component) HEARTBEAT senders logged
_RESULT_KINDS = {
    mavlink2.MAV_RESULT_DENIED: "denied",
    mavlink2.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily_rejected",
    mavlink2.MAV_RESULT_UNSUPPORTED: "unsupported",
}


def _addressed_to_us(msg) -> bool:
    """Target system and component are ours or broadcast (0)."""
    return msg.target_system in (0, SYSTEM_ID) and msg.target_component in (0, COMPONENT_ID)


class Daemon(Protocol):
    """What the inbox uses of the daemon that owns the links (sitl.server.SitlServer)."""

    config: SitlConfig
    profile: Profile
    sim: Simulator
    counters: Counters
    commands: CommandHandler
    links: dict[str, MavLink]
    signing: bool

    def statustext(self, severity: int, text: str) -> None: ...
    def vehicle_time_ns(self) -> int: ...
    def catch_up(self) -> None: ...
    def flush_events(self) -> None: ...
    def setpoint_applied(self, echo_ms: int) -> None: ...
    def change_signing_key(self, key: bytes, initial_timestamp: int) -> None: ...


class Inbox:
    """Routes the messages of every link; `dispatch(link_name, msg)` is their callback."""

    def __init__(self, server: Daemon) -> None:
        self.server = server
        self.counters = server.counters
        self.texts = Throttle(REFUSAL_TEXTS_PER_S, 1.0)
        self.request_answers = Throttle(PARAM_ANSWERS_PER_S, 1.0)
        self.parameters = Parameters(
            parameter_table(server.sim.gains, server.config.failsafe_timeout_s)
        )
        self._peers: set[tuple[str, int, int]] = set()
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_MODE": self._on_set_mode,
            "SET_ACTUATOR_CONTROL_TARGET": self._on_setpoint,
            "SET_ATTITUDE_TARGET": self._on_setpoint,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "SETUP_SIGNING": self._on_setup_signing,
            "PARAM_REQUEST_LIST": self._on_param_request,
            "PARAM_REQUEST_READ": self._on_param_request,
            "PARAM_SET": self._on_param_request,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
        }

    def dispatch(self, link: str, msg) -> None:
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
            if self._allow_text():
                logger.error("handling %s from %s failed: %r", msg.get_type(), link, exc)
                logger.debug("handler failure", exc_info=True)

    def _allow_text(self) -> bool:
        """Within REFUSAL_TEXTS_PER_S; what is held back is counted (texts_suppressed)."""
        if self.texts.allow(time.monotonic()):
            return True
        self.counters.add("texts_suppressed")
        return False

    def _refused(self, link: str, what: str, text: str, notify: bool = True) -> None:
        """Tell a refusal: STATUSTEXT and a warning, within REFUSAL_TEXTS_PER_S."""
        if not notify:
            logger.debug("%s from %s: %s", what, link, text)
        elif self._allow_text():
            logger.warning("%s from %s: %s", what, link, text)
            self.server.statustext(mavlink2.MAV_SEVERITY_WARNING, text)

    # --- link monitoring ---------------------------------------------------------------------

    def _on_heartbeat(self, link: str, msg) -> None:
        if msg.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER:
            self.server.controller_heard()
        peer = (link, msg.get_srcSystem(), msg.get_srcComponent())
        if peer in self._peers or len(self._peers) > MAX_PEERS_LOGGED:
            return
        self._peers.add(peer)
        if len(self._peers) > MAX_PEERS_LOGGED:
            logger.warning("more than %d peers: no more are logged", MAX_PEERS_LOGGED)
            return
        logger.info(
            "%s link: peer %d/%d (type %d, autopilot %d) from %s",
            link,
            peer[1],
            peer[2],
            msg.type,
            msg.autopilot,
            self.server.links[link].peer,
        )

    def _on_timesync(self, link: str, msg) -> None:
        """Answer a request (tc1 == 0) as PX4 does: tc1 = our clock in ns, ts1 echoed (none
        before `timesync_from_s`)."""
        now_ns = self.server.vehicle_time_ns()
        if msg.tc1 == 0 and now_ns >= self.server.config.timesync_from_s * 1e9:
            reply = mavlink2.MAVLink_timesync_message(now_ns, msg.ts1)
            self.server.links[link].send(reply)

    def _on_ping(self, link: str, msg) -> None:
        """Answer a PING request (target 0/0) as PX4 does; MAVSDK measures latency with it."""
        if msg.target_system == 0 and msg.target_component == 0:
            reply = mavlink2.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
            )
            self.server.links[link].send(reply)

    # --- commands ----------------------------------------------------------------------------

    def _for_us(self, what: str, msg) -> bool:
        """msg is addressed to this vehicle; one that is not is counted as refused."""
        if _addressed_to_us(msg):
            return True
        self.counters.reject(what, "other_target")
        return False

    def _on_command(self, link: str, msg) -> None:
        if not self._for_us("command", msg):
            return
        cmd = Command.from_message(msg)
        reply = self._run(link, cmd)
        if reply.silent:
            return
        ack = mavlink2.MAVLink_command_ack_message(
            cmd.command, reply.result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self.server.links[link].send(ack)
        self._tell(link, cmd, reply)
        for answer in reply.then_send:
            self.server.links[link].send(answer)
        self.server.flush_events()

    def _on_set_mode(self, link: str, msg) -> None:
        """SET_MODE (11), as PX4: the DO_SET_MODE it stands for, without a COMMAND_ACK."""
        if msg.target_system not in (0, SYSTEM_ID):
            self.counters.reject("command", "other_target")
            return
        param2, param3 = self.server.profile.set_mode_params(msg.custom_mode)
        params = (float(msg.base_mode), param2, param3, 0.0, 0.0, 0.0, 0.0)
        cmd = Command(mavlink2.MAV_CMD_DO_SET_MODE, params)
        self._tell(link, cmd, self._run(link, cmd))
        self.server.flush_events()

    def _run(self, link: str, cmd: Command) -> Reply:
        """Handle cmd at the current simulated time and count its outcome."""
        self.server.catch_up()
        reply = self.server.commands.handle(cmd, link)
        if reply.result == mavlink2.MAV_RESULT_ACCEPTED:
            self.counters.accept("command")
        else:
            self.counters.reject("command", reply.kind or _RESULT_KINDS.get(reply.result, "failed"))
        return reply

    def _tell(self, link: str, cmd: Command, reply: Reply) -> None:
        if reply.text:
            self._refused(link, f"command {cmd.command}", reply.text, reply.notify)

    # --- setpoints ---------------------------------------------------------------------------

    def _on_setpoint(self, link: str, msg) -> None:
        if not self._for_us("setpoint", msg):
            return
        kind = msg.get_type()
        if kind != self.server.profile.setpoint_message:
            self.counters.reject("setpoint", "wrong_message")
            return
        actuator = kind == "SET_ACTUATOR_CONTROL_TARGET"
        try:
            sp = actuator_setpoint(msg) if actuator else attitude_setpoint(msg)
        except SetpointError as exc:
            self.counters.reject("setpoint", exc.kind)
            logger.debug("%s from %s rejected: %s", kind, link, exc)
            return
        self.server.catch_up()
        if actuator:
            self.server.sim.actuator_setpoint(sp)
            echo_ms = sp.time_usec // 1000
        else:
            self.server.sim.attitude_setpoint(sp)
            echo_ms = sp.time_boot_ms
        self.counters.accept("setpoint")
        self.server.setpoint_applied(echo_ms)

    # --- parameters (sitl.params) and missions ----------------------------------------------

    def _answerable(self, what: str, msg) -> bool:
        """A request for us, within PARAM_ANSWERS_PER_S; what is not is counted as refused."""
        if not self._for_us(what, msg):
            return False
        if not self.request_answers.allow(time.monotonic()):
            self.counters.reject(what, "rate_limited")
            return False
        return True

    def _on_param_request(self, link: str, msg) -> None:
        """PARAM_REQUEST_LIST: all; PARAM_REQUEST_READ: one (unknown: no answer, as PX4);
        PARAM_SET: refused (read-only), answered with the value as it stands."""
        if not self._answerable("param", msg):
            return
        kind, params = msg.get_type(), self.parameters
        if kind == "PARAM_REQUEST_LIST":
            answers = list(params.messages.values())
        else:
            name = params.lookup(msg.param_id, getattr(msg, "param_index", -1))
            if name is None:
                self.counters.reject("param", "unknown")
                return
            answers = [params.messages[name]]
        if kind == "PARAM_SET":
            self.counters.reject("param", "read_only")
            self._refused(link, "PARAM_SET", f"{name} is read-only in the SITL")
        else:
            self.counters.accept("param")
        for answer in answers:
            self.server.links[link].send(answer)

    def _on_mission_request_list(self, link: str, msg) -> None:
        """No missions are flown here (offboard only): every list (mission, fence, rally) is
        empty, which QGroundControl and MAVSDK fetch on connect."""
        if not self._answerable("mission", msg):
            return
        self.counters.accept("mission")
        answer = mavlink2.MAVLink_mission_count_message(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
        )
        self.server.links[link].send(answer)

    # --- signing -----------------------------------------------------------------------------

    def _on_setup_signing(self, link: str, msg) -> None:
        """A new key: only signed with the current one, and only with --allow-setup-signing."""
        if not self._for_us("setup_signing", msg):
            return
        server, key = self.server, bytes(msg.secret_key)
        if not server.signing:
            kind, text = "no_key", "SETUP_SIGNING refused: this vehicle has no signing key"
        elif not server.config.allow_setup_signing:
            kind, text = "not_allowed", "SETUP_SIGNING refused: not allowed on this vehicle"
        elif not any(key):
            kind, text = "zero_key", "SETUP_SIGNING refused: a zero key would end signing"
        else:
            server.change_signing_key(key, msg.initial_timestamp)
            self.counters.accept("setup_signing")
            logger.warning("signing key changed by SETUP_SIGNING on the %s link", link)
            server.statustext(mavlink2.MAV_SEVERITY_NOTICE, "Signing key changed")
            return
        self.counters.reject("setup_signing", kind)
        self._refused(link, "message 256", text)
