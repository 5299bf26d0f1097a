"""Before anything moves the vehicle: find it, find its state, wait until it is ready.

The supervisor's (`mavquad.offboard.flight.Flight`) checks and waits between the first
HEARTBEAT and the take-off or take-over, each on what it needs only: the heartbeat wait and its
hints at the usual mistakes, the start state (airborne or on the ground), the readiness to arm,
the sample rate, and the parameters the offboard mode needs or the plan can use.  A wait says
now and then on stderr what it waits for (`Progress`); one that times out raises FlightError.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.client import ParameterError, VehicleClient
from mavquad.mavlink.link import MavLink
from mavquad.mavlink.telemetry import AT_REST_SPEED_MPS, Telemetry
from mavquad.offboard.errors import EXIT_USAGE, FlightError
from mavquad.offboard.loop import warn
from mavquad.offboard.options import FlightOptions
from mavquad.offboard.outputs import Autopilot
from mavquad.offboard.states import State, StateLog
from mavquad.offboard.status import Progress

SUPERVISOR_PERIOD_S = 0.05  # how often the supervisor's waits look again
PARAM_TIMEOUT_S = 1.0  # for the parameters asked for; those untold take their defaults
HEARTBEAT_TELL_S = 1.0  # the heartbeat wait says what it waits for after this long
ROUND_TRIP_TIMEOUT_S = 5.0  # for a TIMESYNC answer (requested 5 a second until one comes)
READY_TIMEOUT_S = 120.0  # for position and pre-arm readiness (ArduPilot SITL: ~42 s, PX4 ~35 s)
# before arming the estimate must have been at rest (AT_REST_SPEED_MPS) this long, and its
# latest reset this long ago: after its GPS reset (tens to hundreds of metres) PX4 SIH's EKF2
# pulls its position in for seconds more (0.6 m still to go after 5 s, 0.2 m after 7 s); a CI
# take-off 1-2 s after one tipped to the guard's 65 deg (with the pre-start setpoints since
# made idle, `ControlLoop`)
AT_REST_HOLD_S = 1.0
RESET_SETTLE_S = 6.0
RATE_SHARE_MIN = 0.8  # samples/s (counted while setpoints stream before arming) below this
# share of the loop rate are warned about
HOVER_PARAM_RANGE = (0.05, 0.95)  # an autopilot's hover thrust parameter outside is not used

# taking over in the air
LANDED_STATE_WAIT_S = 2.0  # for EXTENDED_SYS_STATE (asked for at 5 Hz); then judged without it
AIRBORNE_ALTITUDE_M = 0.3  # armed, landed state unknown, this far over home: airborne
IN_THE_AIR = (
    mavlink2.MAV_LANDED_STATE_IN_AIR,
    mavlink2.MAV_LANDED_STATE_TAKEOFF,
    mavlink2.MAV_LANDED_STATE_LANDING,
)


async def wait_heartbeat(
    options: FlightOptions, telemetry: Telemetry, link: MavLink, progress: Progress
):
    """The vehicle's first autopilot HEARTBEAT, or None after --heartbeat-timeout-s; what
    is awaited, and where, is said after HEARTBEAT_TELL_S, then now and then."""
    timeout_s = options.heartbeat_timeout_s
    started = time.monotonic()
    told = False
    while (waited_s := time.monotonic() - started) < timeout_s:
        wait_s = min(timeout_s - waited_s, HEARTBEAT_TELL_S)
        if (heartbeat := await telemetry.wait_heartbeat(wait_s)) is not None:
            return heartbeat
        if time.monotonic() - started >= timeout_s:
            break  # the error says it all
        if not told:
            warn(f"waiting for {heartbeat_awaited(options, telemetry, link)}")
            told = True
        else:
            awaited = f"a HEARTBEAT from system {options.target_system}"
            progress(awaited, time.monotonic() - started, timeout_s)
    return None


def heartbeat_awaited(options: FlightOptions, telemetry: Telemetry, link: MavLink) -> str:
    """What the heartbeat wait waits for, where, and the hint for the usual mistakes: the
    udpin/udpout direction, the port, the system id."""
    system = options.target_system
    text = f"a HEARTBEAT from system {system} (its autopilot, component 1) on {options.connect}"
    kind, _, rest = options.connect.partition(":")
    port = rest.rpartition(":")[2]
    if telemetry.other_systems:
        heard = ", ".join(str(s) for s in sorted(telemetry.other_systems))
        return f"{text}: heard system {heard}, not {system}: pass --target-system {heard}"
    if link.stats.rx_packets:
        return f"{text}: {link.stats.rx_packets} messages came, none an autopilot's HEARTBEAT"
    if kind == "udpout":
        return (
            f"{text}: nothing came; udpout sends there and hears only replies: a vehicle "
            f"that sends first (mavquad-sitl, PX4 SITL) needs udpin:0.0.0.0:PORT, PORT the "
            "one it sends to"
        )
    if kind in ("udpin", "udp"):
        return (
            f"{text}: nothing came to port {port}: is the vehicle sending to it "
            f"(mavquad-sitl --offboard udpout:127.0.0.1:{port}; PX4 SITL sends to 14540), "
            "or does it wait to be sent to first (then udpout:HOST:PORT)?"
        )
    return f"{text}: nothing came"


def check_output(output_name: str, ap: Autopilot) -> None:
    """An output the autopilot ignores is refused now, not after the mode switch fails."""
    if output_name == "actuator" and ap.name != "generic":
        raise FlightError(
            f"--output actuator: {ap.name} does not fly SET_ACTUATOR_CONTROL_TARGET: use "
            "--output rates or --output attitude (or leave --output auto)",
            EXIT_USAGE,
        )
    if output_name != "actuator" and ap.name == "generic":
        raise FlightError(
            f"--output {output_name}: a generic autopilot (mavquad-sitl --profile "
            "generic) flies SET_ACTUATOR_CONTROL_TARGET only: use --output actuator (or "
            "auto), or start mavquad-sitl --profile px4",
            EXIT_USAGE,
        )


async def find_start_state(
    telemetry: Telemetry, ap: Autopilot, states: StateLog, progress: Progress, takeover: str
) -> bool:
    """Whether the vehicle is airborne, found before anything that moves it is sent: armed
    (HEARTBEAT base_mode), its landed state (EXTENDED_SYS_STATE, asked for; up to
    LANDED_STATE_WAIT_S), its altitude over home (LOCAL_POSITION_NED's origin, where it
    booted) and its mode.  Airborne with takeover "refuse": left as it is, in one line
    (FlightError, exit 1)."""
    started = time.monotonic()
    while True:
        waited_s = time.monotonic() - started
        stale = telemetry.stale(time.monotonic())
        if not stale and (telemetry.landed_state_known or waited_s > LANDED_STATE_WAIT_S):
            break
        if waited_s > READY_TIMEOUT_S:
            raise FlightError(
                f"the vehicle's position estimate did not come within {READY_TIMEOUT_S:g} s"
            )
        awaited = "position estimate" if stale else "landed state (EXTENDED_SYS_STATE)"
        progress(f"the vehicle's {awaited}", waited_s, READY_TIMEOUT_S, awaited)
        await asyncio.sleep(SUPERVISOR_PERIOD_S)
    altitude_m = -float(telemetry.sample.state[2])
    landed = telemetry.landed_state if telemetry.landed_state_known else None
    if not telemetry.armed:
        airborne = False
    elif landed is not None and landed != mavlink2.MAV_LANDED_STATE_UNDEFINED:
        airborne = landed in IN_THE_AIR
    else:
        airborne = altitude_m > AIRBORNE_ALTITUDE_M
    landed_name = "landed state unknown"
    if landed is not None:
        landed_name = mavlink2.enums["MAV_LANDED_STATE"][landed].name
    mode = ap.name_mode(telemetry.heartbeat)
    warn(
        f"the vehicle is {'armed' if telemetry.armed else 'disarmed'}, {landed_name}, "
        f"{altitude_m:.2f} m over home, in {mode}"
    )
    if not airborne:
        states.enter(State.ARMED_ON_GROUND if telemetry.armed else State.DISARMED_ON_GROUND)
        return False
    states.enter(State.AIRBORNE_UNDER_AUTOPILOT)
    if takeover == "refuse":
        states.enter(State.DONE, "--takeover refuse")
        raise FlightError(
            f"the vehicle is airborne ({altitude_m:.1f} m over home, in {mode}): "
            "--takeover refuse leaves it to the autopilot as it is",
            hand_back=False,
        )
    warn(f"taking it over in the air from {mode}: no take-off, the plan starts here")
    return True


async def wait_round_trip(telemetry: Telemetry, progress: Progress) -> bool:
    """Wait up to ROUND_TRIP_TIMEOUT_S for the link's round trip (a TIMESYNC answer), the
    delay the loop compensates from its first tick: a take-off on a 40 ms round trip left
    uncompensated oscillates to the guard's tilt limit.  False if none came."""
    started = time.monotonic()
    while telemetry.round_trip_s is None:
        waited_s = time.monotonic() - started
        if waited_s > ROUND_TRIP_TIMEOUT_S:
            return False
        progress("the link's round trip (a TIMESYNC answer)", waited_s, ROUND_TRIP_TIMEOUT_S)
        await asyncio.sleep(SUPERVISOR_PERIOD_S)
    return True


async def wait_ready(
    telemetry: Telemetry, ap: Autopilot, progress: Progress, prearm: bool, settled: bool = False
) -> None:
    """Wait for a position estimate (fresh samples), with prearm the autopilot's pre-arm
    readiness if it reports one, and, disarmed, an estimate at rest (AT_REST_SPEED_MPS);
    settled: at rest for AT_REST_HOLD_S and RESET_SETTLE_S after the estimator's latest
    reset.  Say on stderr what is awaited now and then (Progress).
    PX4 judges readiness in its current mode: disarmed in AUTO.LAND or in OFFBOARD (where
    its last flight may have left it) it is never ready, or only while setpoints stream."""
    started = time.monotonic()
    samples = ("ODOMETRY or " if ap.odometry else "") + "ATTITUDE and LOCAL_POSITION_NED"
    while True:
        now = time.monotonic()
        if telemetry.stale(now):
            awaited = key = f"position estimate ({samples})"
        elif prearm and ap.prearm_check and not telemetry.ready_to_arm:
            awaited = key = "pre-arm checks (SYS_STATUS)"
        elif not telemetry.armed and not _at_rest(telemetry, now, AT_REST_HOLD_S if settled else 0):
            key = "estimate at rest"
            speed_mps = float(np.linalg.norm(telemetry.sample.state[6:9]))
            awaited = (
                f"estimate to rest on the ground (it says {speed_mps:.2f} m/s; "
                f"< {AT_REST_SPEED_MPS:g} m/s"
                + (f" for {AT_REST_HOLD_S:g} s" if settled else "")
                + " to take off)"
            )
        elif not telemetry.armed and settled and _settling(telemetry):
            key = "estimate settled"
            awaited = (
                f"estimate to settle after its reset ({telemetry.since_reset_s():.1f} s ago; "
                f"take-off {RESET_SETTLE_S:g} s after one)"
            )
        else:
            return
        waited_s = now - started
        if waited_s > READY_TIMEOUT_S:
            raise FlightError(f"the vehicle's {awaited} did not come within {READY_TIMEOUT_S:g} s")
        progress(f"the vehicle's {awaited}", waited_s, READY_TIMEOUT_S, key)
        await asyncio.sleep(SUPERVISOR_PERIOD_S)


def _at_rest(telemetry: Telemetry, now_s: float, rest_s: float) -> bool:
    """The estimate has been at rest for rest_s up to now_s (0: the latest sample is)."""
    rest_for_s = telemetry.at_rest_for_s(now_s)
    return rest_for_s is not None and rest_for_s >= rest_s


def _settling(telemetry: Telemetry) -> bool:
    """The vehicle's estimator reset less than RESET_SETTLE_S ago."""
    since_reset_s = telemetry.since_reset_s()
    return since_reset_s is not None and since_reset_s < RESET_SETTLE_S


def check_telemetry_rate(telemetry: Telemetry, since: tuple[float, int], rate_hz: float) -> None:
    """Samples per second since (time.monotonic(), seq): warn if far below rate_hz, the loop
    rate asked for."""
    since_s, first = since
    sent_hz = (telemetry.sample.seq - first) / (time.monotonic() - since_s)
    if sent_hz < RATE_SHARE_MIN * rate_hz:
        warn(
            f"the vehicle sends {sent_hz:.0f} samples/s, not the {rate_hz:g} asked"
            " for: the estimator predicts between them"
        )


async def require_bits(
    client: VehicleClient, ap: Autopilot, name: str, bits: int, may_set: bool
) -> None:
    """The offboard mode needs parameter name's bits set: check; set them if may_set (the
    user's consent, --set-guid-options)."""
    value = await client.read_parameter(name, PARAM_TIMEOUT_S)
    if value is None:
        warn(f"the vehicle did not tell {name}: flying on, assuming bits {bits} are set")
        return
    if int(value) & bits == bits:
        return
    wanted = int(value) | bits
    if not may_set:
        raise FlightError(
            f"{name} is {int(value)}: {ap.mode_name} needs bits {bits} set "
            f"({name} {wanted}); set it, or pass --set-guid-options to let mavquad do it",
            EXIT_USAGE,
        )
    try:
        await client.set_parameter(name, wanted, PARAM_TIMEOUT_S)
    except ParameterError as exc:
        raise FlightError(str(exc)) from None
    warn(f"set {name} {int(value)} -> {wanted}")


async def autopilot_hover_thrust(client: VehicleClient, ap: Autopilot) -> float | None:
    """The autopilot's own hover thrust (its parameter, normalized), None if it has none or
    tells none in HOVER_PARAM_RANGE."""
    if ap.hover_thrust_param is None:
        return None
    told = await client.read_parameter(ap.hover_thrust_param, PARAM_TIMEOUT_S)
    if told is None or not HOVER_PARAM_RANGE[0] < told < HOVER_PARAM_RANGE[1]:
        return None
    return told


async def read_attitude_p(client: VehicleClient, ap: Autopilot) -> tuple[float, float, float]:
    """The autopilot's attitude P gains from its parameters, defaults for those untold."""
    defaults = ap.attitude_p
    told = await client.read_parameters(tuple(defaults), PARAM_TIMEOUT_S)
    gains = {name: told.get(name, default) for name, default in defaults.items()}
    untold = [name for name in defaults if name not in told]
    text = ", ".join(f"{name} {value:g}" for name, value in gains.items())
    warn(f"attitude P gains {text}" + (f" ({', '.join(untold)}: default)" if untold else ""))
    return tuple(gains.values())
