"""`mavquad fly`'s command line: its flags, their checks, and the flights they start.

Every flag is checked before anything is opened: a bad one ends with one line on stderr
naming the fix, and exit status 2.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import signal
import time
from dataclasses import replace
from pathlib import Path

from mavquad.control.config import CONTROLLERS, ControllerConfig, load_controller_config
from mavquad.core.vehicle import builtin_vehicles, load_vehicle
from mavquad.guard import GuardLimits
from mavquad.mavlink.signing import load_key
from mavquad.mavlink.transports import LinkError, parse_url
from mavquad.offboard.flight import EXIT_INTERRUPTED, FAULTS, Flight
from mavquad.offboard.loop import warn
from mavquad.offboard.options import FlightOptions
from mavquad.offboard.outputs import OUTPUTS
from mavquad.offboard.rate_check import check_rate, time_tick
from mavquad.offboard.summary import summarize
from mavquad.planning.missions import PATTERNS, pattern_segments
from mavquad.planning.trajectories import TAKEOFF_ALTITUDE_M

DESCRIPTION = """\
Fly a MAVLink vehicle offboard (mavquad-sitl, PX4, ArduPilot): wait for its heartbeat, arm,
take off, fly the trajectory with the MPC or LQR controller, land, disarm; write the logs
(flight.csv, flight.tlog, metrics.json, summary.json; vehicle.toml, the vehicle file flown) and
print a summary."""
EXAMPLES = """\
examples:
  mavquad-sitl &              # the built-in SITL; it sends to udp 14540, where fly listens
  mavquad fly                 # hover 10 s, logs in logs/fly-<date>-<time>
  mavquad fly --trajectory helix --controller lqr --log out/helix
  mavquad fly --trajectory waypoints:examples/waypoints.toml
  mavquad-sitl --lockstep & mavquad fly --lockstep --trajectory figure8   # faster than real time
  mavquad report out/helix    # that flight's figures again, as a table
"""
SYSTEM_IDS = (1, 255)  # a MAVLink system id; 0 is the broadcast address, not a vehicle


def add_arguments(parser) -> None:
    parser.add_argument(
        "--connect",
        type=_connection,
        default="udpin:0.0.0.0:14540",
        help="MAVLink connection: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT or a serial device /dev/ttyX[,BAUD] (default: %(default)s)",
    )
    parser.add_argument(
        "--controller",
        choices=CONTROLLERS,
        help="mpc (with constraints) or lqr (default: --controller-config's, else mpc)",
    )
    parser.add_argument(
        "--controller-config",
        metavar="FILE",
        help="controller settings (TOML, examples/controller.toml): solver, horizon, weights, "
        "noise, guard; the flags given here override it",
    )
    parser.add_argument(
        "--trajectory",
        default="hover",
        help=f"one of {', '.join(PATTERNS)}; take-off before it, landing after (default: "
        "%(default)s)",
    )
    parser.add_argument(
        "--duration",
        type=_positive("s"),
        help="s spent in the pattern (default: its own; not for demo, whose parts are fixed)",
    )
    parser.add_argument(
        "--rate-hz",
        type=_positive("Hz"),
        help=f"control loop rate, Hz (default: --controller-config's, else "
        f"{ControllerConfig.rate_hz:g})",
    )
    parser.add_argument("--log", help="log folder (default: logs/fly-<date>-<time>)")
    parser.add_argument(
        "--output",
        choices=("auto", *OUTPUTS),
        default="auto",
        help="setpoint message; auto: by autopilot (generic: actuator, PX4, ArduPilot: rates) "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--vehicle",
        default="default",
        help=f"shipped vehicle ({', '.join(builtin_vehicles())}) or a vehicle TOML path "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--lockstep", action="store_true", help="one tick per telemetry sample, echoing its time"
    )
    parser.add_argument(
        "--no-rate-check",
        action="store_true",
        help="fly a real-time rate even where the tick, timed before take-off, does not fit "
        "its period (to measure what it does)",
    )
    parser.add_argument(
        "--takeoff-altitude-m",
        type=_positive("m"),
        default=TAKEOFF_ALTITUDE_M,
        help="climb this far above home before the pattern, m (default: %(default)g)",
    )
    parser.add_argument(
        "--heartbeat-timeout-s",
        type=_positive("s"),
        default=10.0,
        help="give up after this long without a heartbeat (before take-off) or telemetry "
        "(in flight), s (default: %(default)g)",
    )
    parser.add_argument(
        "--target-system",
        type=_system_id,
        default=1,
        help="the vehicle's MAVLink system id, 1..255; also ours (default: %(default)s)",
    )
    parser.add_argument(
        "--telemetry-delay-ms",
        type=_delay_ms,
        help="round-trip delay to compensate, ms in [0, 1000) (default: measured by TIMESYNC, "
        "0 unanswered)",
    )
    parser.add_argument(
        "--attitude-p",
        type=_gains,
        help="with --output attitude: the autopilot's attitude P gains ROLL,PITCH,YAW in 1/s "
        "(default: read from its parameters, e.g. PX4's MC_ROLL_P, MC_PITCH_P, MC_YAW_P)",
    )
    parser.add_argument(
        "--max-restarts",
        type=_count,
        default=1,
        help="times a restarted vehicle is taken over again: handshake, then the mission anew "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--pattern-frame",
        choices=("ned", "heading"),
        default="ned",
        help="the pattern's axes: north-east-down, or turned to the vehicle's heading at take-off "
        "(x forward, y right) (default: %(default)s)",
    )
    guard = GuardLimits()
    parser.add_argument(
        "--guard-position-error-m",
        type=_positive("m"),
        help="guard: hand the vehicle back when the position error exceeds this for "
        f"{guard.position_error_s:g} s (default: --controller-config's, else "
        f"{guard.position_error_m:g})",
    )
    parser.add_argument(
        "--guard-tilt-margin-deg",
        type=_positive("deg"),
        help="guard: hand back at a tilt this far beyond the controller's limit "
        f"(default: --controller-config's, else {guard.tilt_margin_deg:g})",
    )
    parser.add_argument(
        "--no-guard",
        action="store_true",
        help="fly without the flight-envelope guard (a diverging flight is not stopped)",
    )
    parser.add_argument(
        "--set-guid-options",
        action="store_true",
        help="ArduPilot: set GUID_OPTIONS bit 3 (thrust is thrust) if clear (default: refuse)",
    )
    parser.add_argument(
        "--signing-key",
        help="MAVLink 2 signing key file (32 bytes or 64 hex digits, mode 600): sign all we "
        "send, drop unsigned or badly signed packets",
    )
    parser.add_argument(
        "--takeover",
        choices=("hold", "refuse"),
        default="hold",
        help="a vehicle already flying: take it over where it is (hold it there, then fly the "
        "pattern from there; no take-off), or refuse it and leave it as it is, exit 1 "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--end",
        choices=("land", "hold"),
        default="land",
        help="after the pattern: land and disarm, or hand the vehicle back to the autopilot's "
        "position hold (ArduPilot LOITER, PX4 AUTO.LOITER), still flying (default: %(default)s)",
    )
    parser.add_argument(
        "--inject-fault",
        type=_fault,
        metavar="KIND@SECONDS",
        help=f"for tests, as PX4's `failure` command: at that flight time, {FAULTS[0]} (the "
        f"telemetry handler raises once) or {FAULTS[1]} (the controller's command turns NaN)",
    )
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no live status line and no progress of waits on stderr (warnings still)",
    )


def _connection(text: str) -> str:
    """A connection string parse_url accepts (argparse type); kept as text for the link."""
    try:
        parse_url(text)
    except LinkError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _fault(text: str) -> tuple[str, float]:
    """KIND@SECONDS, KIND one of FAULTS (argparse type)."""
    kind, _, at = text.partition("@")
    if kind not in FAULTS:
        raise argparse.ArgumentTypeError(f"want KIND@SECONDS, KIND one of {', '.join(FAULTS)}")
    at_s = _number(at)
    if at_s < 0:
        raise argparse.ArgumentTypeError(f"want SECONDS >= 0, got {at}")
    return kind, at_s


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"want a finite number, got {text!r}")
    return value


def _positive(unit: str):
    """argparse type: a finite number > 0 in unit."""

    def positive(text: str) -> float:
        value = _number(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0 {unit}, got {text}")
        return value

    return positive


def _delay_ms(text: str) -> float:
    value = _number(text)
    if not 0 <= value < 1000:
        raise argparse.ArgumentTypeError(f"must be in [0, 1000) ms, got {text}")
    return value


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None


def _system_id(text: str) -> int:
    value = _integer(text)
    low, high = SYSTEM_IDS
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(
            f"must be {low}..{high} (0 is MAVLink's broadcast, not a vehicle), got {value}"
        )
    return value


def _count(text: str) -> int:
    value = _integer(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _gains(text: str) -> tuple[float, float, float]:
    """Three positive numbers, comma-separated (argparse type)."""
    try:
        gains = tuple(float(part) for part in text.split(","))
    except ValueError:
        gains = ()
    if len(gains) != 3 or not all(0 < g < math.inf for g in gains):
        raise argparse.ArgumentTypeError(f"want three positive numbers ROLL,PITCH,YAW: {text!r}")
    return gains


def _log_folder(text: str | None) -> Path:
    """The log folder, checked but not made (the flight makes it once a vehicle answers);
    ValueError naming the flag if it could not be created or written."""
    log_dir = Path(text or time.strftime("logs/fly-%Y%m%d-%H%M%S"))
    existing = log_dir
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    probe = existing / f".mavquad-probe-{os.getpid()}"  # made and removed at once
    try:
        probe.mkdir()
        probe.rmdir()
    except OSError as exc:
        reason = (exc.strerror or str(exc)).lower()
        raise ValueError(
            f"--log {log_dir}: cannot create the folder ({reason}): give --log a folder that "
            "can be created and written"
        ) from None
    return log_dir


def flight_config(args) -> ControllerConfig:
    """The controller settings of a flight: --controller-config's (or the defaults), with the
    flags that were given over them."""
    path = args.controller_config
    base = load_controller_config(path) if path else ControllerConfig()
    guard = None
    if not args.no_guard:
        overrides = {
            name: value
            for name, value in (
                ("position_error_m", args.guard_position_error_m),
                ("tilt_margin_deg", args.guard_tilt_margin_deg),
            )
            if value is not None
        }
        guard = replace(base.guard or GuardLimits(), **overrides)
    # real time: a solve that would miss the tick falls back to the LQR (the file's limit, else
    # a share of the period); lockstep waits for every solve
    limit_s = base.solve_time_limit_s
    if args.lockstep:
        limit_s = math.inf
    elif limit_s == math.inf:
        limit_s = None
    return replace(
        base,
        controller=args.controller or base.controller,
        rate_hz=args.rate_hz or base.rate_hz,
        guard=guard,
        solve_time_limit_s=limit_s,
    )


def run_from_args(args) -> int:
    if args.duration is not None and args.trajectory == "demo":
        raise ValueError(
            "--duration does not apply to --trajectory demo (its step and helix have fixed "
            "lengths): drop --duration, or fly one pattern"
        )
    signing_key = load_key(args.signing_key) if args.signing_key else None
    vehicle = load_vehicle(args.vehicle)
    config = flight_config(args)
    args.controller, args.rate_hz = config.controller, config.rate_hz
    pattern = pattern_segments(
        args.trajectory,
        vehicle,
        config.plan_limits,
        args.duration,
        args.takeoff_altitude_m,
        config.yaw_return_s,
    )
    tick_cost = None  # lockstep has no deadlines to fit
    if not args.lockstep:
        tick_cost = (
            time_tick(vehicle, config) if args.no_rate_check else check_rate(vehicle, config)
        )
    log_dir = _log_folder(args.log)
    flight_dir = log_dir
    try:
        for restarts in range(args.max_restarts + 1):
            if restarts:
                flight_dir = log_dir / f"restart-{restarts}"
                warn(
                    f"the vehicle restarted: handshake again, then the mission anew in {flight_dir}"
                )
            # outside the flight's event loop (which handles signals itself) a signal just ends
            signal.signal(signal.SIGTERM, _interrupt)
            flight = Flight(
                FlightOptions.from_args(args),
                vehicle,
                config,
                pattern,
                flight_dir,
                signing_key,
                restarts > 0,
            )
            flight.tick_cost = tick_cost
            code = asyncio.run(flight.run())
            if flight.recorder is not None and flight.recorder.rows:
                print(summarize(flight, flight_dir))
            if not flight.vehicle_restarted or flight.signals:  # told to stop: not again
                break
    except KeyboardInterrupt:  # before the flight's event loop took the signals
        warn("interrupted before take-off")
        return EXIT_INTERRUPTED
    return code


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
