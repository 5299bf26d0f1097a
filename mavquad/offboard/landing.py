"""Where a flight is in its plan's landing, as the supervisor judges it each period: begun, its
reference at the ground, the vehicle down (or out of time for it), and the lift-off before.

The plan's clock and reference are the control loop's (`ControlLoop.plan`, `plan_time_s`,
`ref_state`); the ground is home's height (NED z), where the landing ends below it.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.telemetry import Telemetry
from mavquad.offboard.handback import LANDED_TIMEOUT_S
from mavquad.offboard.loop import ControlLoop, warn

LIFTOFF_M = 0.05  # above home: airborne (when the vehicle does not say so)


def lifted_off(telemetry: Telemetry, ground_z_ned: float) -> bool:
    """The vehicle left the ground: it says so, or it is LIFTOFF_M up."""
    in_air = telemetry.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
    return in_air or telemetry.sample.state[2] < ground_z_ned - LIFTOFF_M


def landing_span_s(loop: ControlLoop) -> tuple[float, float] | None:
    """(start, end) of the loop's plan's landing on its clock; None without one (--end hold)."""
    try:
        return loop.plan.trajectory.span_s("landing")
    except KeyError:
        return None


def landing_started(loop: ControlLoop) -> bool:
    span = landing_span_s(loop)
    return span is not None and loop.plan_time_s >= span[0]


def landing_at_ground(loop: ControlLoop, ground_z_ned: float) -> bool:
    """The plan is landing and its reference has reached the ground."""
    return landing_started(loop) and loop.ref_state[2] >= ground_z_ned


def touched_down(loop: ControlLoop, telemetry: Telemetry, ground_z_ned: float) -> bool:
    """Landed (as the vehicle or its telemetry says), or LANDED_TIMEOUT_S past the landing's
    end (said on stderr); the plan has a landing."""
    if telemetry.on_ground(ground_z_ned):
        return True
    _, end_s = landing_span_s(loop)
    if loop.plan_time_s > end_s + LANDED_TIMEOUT_S:
        warn(f"no touchdown {LANDED_TIMEOUT_S:g} s after the landing: disarming anyway")
        return True
    return False
