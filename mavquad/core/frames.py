"""Frames and attitude: world NED, body FRD, ZYX Euler angles (MAVLink's conventions).

The only place that builds rotation matrices, Euler-rate matrices and quaternions, and the one
named boundary where the paper's z-up coordinates become NED (`paper_to_ned`).
"""

from __future__ import annotations

import math

import numpy as np


def rotation_body_to_ned(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll): maps body FRD vectors to world NED (the paper's eq. 6)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
            [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
            [-sp, sr * cp, cr * cp],
        ]
    )


def euler_rate_matrix(roll: float, pitch: float) -> np.ndarray:
    """W with d(roll, pitch, yaw)/dt = W · (p, q, r); singular at pitch = ±90°."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, tp = math.cos(pitch), math.tan(pitch)
    return np.array([[1.0, sr * tp, cr * tp], [0.0, cr, -sr], [0.0, sr / cp, cr / cp]])


def euler_from_rotation(rotation: np.ndarray) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of a body-to-NED rotation matrix."""
    pitch = -math.asin(max(-1.0, min(1.0, float(rotation[2, 0]))))
    roll = math.atan2(float(rotation[2, 1]), float(rotation[2, 2]))
    yaw = math.atan2(float(rotation[1, 0]), float(rotation[0, 0]))
    return roll, pitch, yaw


def quaternion_from_euler(
    roll: float, pitch: float, yaw: float
) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the NED-to-body attitude, as MAVLink's ATTITUDE_QUATERNION and q fields."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quaternion(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """ZYX Euler angles of a (w, x, y, z) quaternion; normalizes it first."""
    w, x, y, z = q
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quaternion_multiply(a, b) -> tuple[float, float, float, float]:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quaternion_from_rotation_vector(v) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation by |v| rad about v."""
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    s = math.sin(angle / 2) / angle
    return (math.cos(angle / 2), v[0] * s, v[1] * s, v[2] * s)


def tilt_rad(roll: float, pitch: float) -> float:
    """Angle between body z and world z."""
    return math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))


def wrap_angle(angle: float) -> float:
    """Wrap to (-π, π]."""
    return math.pi - (math.pi - angle) % (2 * math.pi)


def paper_to_ned(xyz_up) -> np.ndarray:
    """The paper's (x, y, z-up) position in metres -> NED: z = 1 m of altitude is NED z = -1."""
    x, y, z_up = xyz_up
    return np.array([x, y, -z_up], dtype=float)


def ned_to_paper(xyz_ned) -> np.ndarray:
    """Inverse of paper_to_ned, for plots and tables in the paper's frame."""
    return paper_to_ned(xyz_ned)


# The heading frame: world axes turned about z by a heading ψ (x along the heading, z down).
# The hover model is linearized at yaw 0; written in the heading frame of the vehicle's heading,
# its position and velocity errors obey that same model at any heading, because ZYX roll and
# pitch are already measured in this frame (R = Rz(ψ) Ry(θ) Rx(φ)).
STATE_XY_PAIRS = (0, 6)  # indices of (x, y) position and (vx, vy) velocity in the 12-state


def turn_xy_pairs(values: np.ndarray, first_indices, angle_rad: float) -> np.ndarray:
    """A copy of values (..., n) with each pair (i, i + 1) for i in first_indices turned by
    angle_rad about z: the coordinates of the same vectors in axes turned by -angle_rad."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    out = np.array(values, dtype=float, copy=True)
    for i in first_indices:
        x, y = values[..., i], values[..., i + 1]
        out[..., i] = c * x - s * y
        out[..., i + 1] = s * x + c * y
    return out


def to_heading_frame(states: np.ndarray, heading_rad: float) -> np.ndarray:
    """States (..., >= 12) from NED into the heading frame: x, y and vx, vy turned by -heading,
    yaw measured from the heading; roll, pitch, z and body rates are unchanged."""
    out = turn_xy_pairs(states, STATE_XY_PAIRS, -heading_rad)
    out[..., 5] = (out[..., 5] - heading_rad + math.pi) % (2 * math.pi) - math.pi
    return out


def from_heading_frame(states: np.ndarray, heading_rad: float) -> np.ndarray:
    """Inverse of to_heading_frame (yaw wrapped to (-π, π])."""
    out = turn_xy_pairs(states, STATE_XY_PAIRS, heading_rad)
    out[..., 5] = (out[..., 5] + heading_rad + math.pi) % (2 * math.pi) - math.pi
    return out
