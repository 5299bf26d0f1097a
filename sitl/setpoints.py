"""Validation of incoming setpoints: a setpoint is flown only if every value it uses is sane.

A rejected setpoint raises SetpointError with a short kind ("nan", "range", "quaternion",
"type_mask", "group") that the server counts and reports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

RATE_LIMIT_RADPS = 20.0  # |body rate| setpoints beyond this are refused, not clipped
QUATERNION_TOLERANCE = 1e-3  # allowed | |q| - 1 |

IGNORE_ROLL_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
IGNORE_PITCH_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
IGNORE_YAW_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
IGNORE_THRUST = mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
IGNORE_ATTITUDE = mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


class SetpointError(ValueError):
    """A setpoint that must not be flown; kind names the reason for the counters."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


@dataclass(frozen=True)
class ActuatorSetpoint:
    """SET_ACTUATOR_CONTROL_TARGET group 0: normalized (roll, pitch, yaw, thrust)."""

    controls: tuple[float, float, float, float]
    time_usec: int


@dataclass(frozen=True)
class AttitudeSetpoint:
    """SET_ATTITUDE_TARGET: an attitude quaternion or body rates, with normalized thrust."""

    q: tuple[float, float, float, float] | None  # None: fly rates
    rates_radps: tuple[float, float, float]
    thrust: float
    time_boot_ms: int


def all_finite(*values: float) -> bool:
    """No NaN or infinity among values: MAVLink float fields carry them as any other float."""
    return all(math.isfinite(v) for v in values)


def _finite(values, what: str) -> None:
    if not all_finite(*values):
        raise SetpointError("nan", f"{what} not finite: {list(values)}")


def _within(value: float, low: float, high: float, what: str) -> None:
    if not low <= value <= high:
        raise SetpointError("range", f"{what} {value} outside [{low}, {high}]")


def actuator_setpoint(msg) -> ActuatorSetpoint:
    """Validate a SET_ACTUATOR_CONTROL_TARGET; only group 0 and its first four controls count."""
    if msg.group_mlx != 0:
        raise SetpointError("group", f"actuator group {msg.group_mlx} (only 0 is supported)")
    controls = tuple(float(c) for c in msg.controls[:4])
    _finite(controls, "controls")
    for i, name in enumerate(("roll", "pitch", "yaw")):
        _within(controls[i], -1.0, 1.0, name)
    _within(controls[3], 0.0, 1.0, "thrust")
    return ActuatorSetpoint(controls, int(msg.time_usec))


def attitude_setpoint(msg) -> AttitudeSetpoint:
    """Validate a SET_ATTITUDE_TARGET: quaternion + thrust, or body rates + thrust."""
    mask = int(msg.type_mask)
    if mask & IGNORE_THRUST:
        raise SetpointError("type_mask", f"type_mask {mask}: thrust ignored")
    thrust = float(msg.thrust)
    _finite((thrust,), "thrust")
    _within(thrust, 0.0, 1.0, "thrust")
    if not mask & IGNORE_ATTITUDE:
        q = tuple(float(c) for c in msg.q)
        _finite(q, "quaternion")
        norm = math.sqrt(sum(c * c for c in q))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise SetpointError("quaternion", f"|q| = {norm:.4g}, not a unit quaternion")
        return AttitudeSetpoint(
            tuple(c / norm for c in q), (0.0, 0.0, 0.0), thrust, int(msg.time_boot_ms)
        )
    used = [not mask & bit for bit in (IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE)]
    if not any(used):
        raise SetpointError("type_mask", f"type_mask {mask}: neither attitude nor rates")
    raw = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
    rates = tuple(float(r) if u else 0.0 for r, u in zip(raw, used, strict=True))
    _finite(rates, "body rates")
    for r in rates:
        _within(r, -RATE_LIMIT_RADPS, RATE_LIMIT_RADPS, "body rate")
    return AttitudeSetpoint(None, rates, thrust, int(msg.time_boot_ms))
