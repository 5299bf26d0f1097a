"""`mavquad fly`'s command line: its flags, their checks, and the flights they start."""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import time
from pathlib import Path

from mavquad.control.config import CONTROLLERS, ControllerConfig
from mavquad.core.vehicle import load_vehicle
from mavquad.mavlink.signing import load_key
from mavquad.offboard.flight import Flight
from mavquad.offboard.loop import warn
from mavquad.offboard.outputs import OUTPUTS
from mavquad.offboard.summary import summarize
from mavquad.planning.trajectories import PATTERNS, pattern_segments


def add_arguments(parser) -> None:
    parser.add_argument(
        "--connect", default="udpin:0.0.0.0:14540", help="MAVLink URL (default: %(default)s)"
    )
    parser.add_argument("--controller", choices=CONTROLLERS, default="mpc")
    parser.add_argument(
        "--trajectory", default="hover", help=f"one of {', '.join(PATTERNS)} (default: hover)"
    )
    parser.add_argument("--duration", type=float, help="s spent in the pattern (default: its own)")
    parser.add_argument(
        "--rate-hz", type=float, default=ControllerConfig.rate_hz, help="control loop rate"
    )
    parser.add_argument("--log", help="log folder (default: logs/fly-<date>-<time>)")
    parser.add_argument(
        "--output",
        choices=("auto", *OUTPUTS),
        default="auto",
        help="setpoint message; auto: by autopilot (generic: actuator, PX4, ArduPilot: rates)",
    )
    parser.add_argument("--vehicle", default="default", help="shipped vehicle name or TOML path")
    parser.add_argument(
        "--lockstep", action="store_true", help="one tick per telemetry sample, echoing its time"
    )
    parser.add_argument("--takeoff-altitude-m", type=float, default=1.0)
    parser.add_argument("--heartbeat-timeout-s", type=float, default=10.0)
    parser.add_argument(
        "--target-system", type=int, default=1, help="the vehicle's system id (also ours)"
    )
    parser.add_argument(
        "--telemetry-delay-ms",
        type=float,
        help="round-trip delay to compensate, ms (default: measured by TIMESYNC, 0 unanswered)",
    )
    parser.add_argument(
        "--attitude-p",
        type=_gains,
        help="with --output attitude: the autopilot's attitude P gains ROLL,PITCH,YAW in 1/s "
        "(default: read from its parameters, e.g. PX4's MC_ROLL_P, MC_PITCH_P, MC_YAW_P)",
    )
    parser.add_argument(
        "--max-restarts",
        type=int,
        default=1,
        help="times a restarted vehicle is taken over again: handshake, then the mission anew",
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


def _gains(text: str) -> tuple[float, float, float]:
    """Three positive numbers, comma-separated (argparse type)."""
    try:
        gains = tuple(float(part) for part in text.split(","))
    except ValueError:
        gains = ()
    if len(gains) != 3 or not all(0 < g < math.inf for g in gains):
        raise argparse.ArgumentTypeError(f"want three positive numbers ROLL,PITCH,YAW: {text!r}")
    return gains


def run_from_args(args) -> int:
    if not args.takeoff_altitude_m > 0:
        raise ValueError("--takeoff-altitude-m must be > 0")
    if not args.heartbeat_timeout_s > 0:
        raise ValueError("--heartbeat-timeout-s must be > 0")
    if args.telemetry_delay_ms is not None and not 0 <= args.telemetry_delay_ms < 1000:
        raise ValueError("--telemetry-delay-ms must be in [0, 1000)")
    if args.max_restarts < 0:
        raise ValueError("--max-restarts must be >= 0")
    signing_key = load_key(args.signing_key) if args.signing_key else None
    vehicle = load_vehicle(args.vehicle)
    config = ControllerConfig(controller=args.controller, rate_hz=args.rate_hz)
    pattern = pattern_segments(args.trajectory, vehicle, config, args.duration)
    log_dir = Path(args.log or time.strftime("logs/fly-%Y%m%d-%H%M%S"))
    log_dir.mkdir(parents=True, exist_ok=True)
    flight_dir = log_dir
    try:
        for restarts in range(args.max_restarts + 1):
            if restarts:
                flight_dir = log_dir / f"restart-{restarts}"
                flight_dir.mkdir(exist_ok=True)
                warn(
                    f"the vehicle restarted: handshake again, then the mission anew in {flight_dir}"
                )
            # outside the flight's event loop (which handles signals itself) a signal just ends
            signal.signal(signal.SIGTERM, _interrupt)
            flight = Flight(args, vehicle, config, pattern, flight_dir, signing_key, restarts > 0)
            code = asyncio.run(flight.run())
            if flight.recorder is not None and flight.recorder.rows:
                print(summarize(flight, flight_dir))
            if not flight.vehicle_restarted or flight.signals:  # told to stop: not again
                break
    except KeyboardInterrupt:
        warn("interrupted")
        return 0
    return code


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
