"""Frames and attitude: world NED, body FRD, ZYX Euler angles (MAVLink's conventions).

The only place that builds rotation matrices, Euler-rate matrices and quaternions, and the one
named boundary where the paper's z-up coordinates become NED (`paper_to_ned`).
"""

from __future__ import annotations

import functools
import math
from types import SimpleNamespace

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


def tilt_rad(roll, pitch):
    """Angle between body z and world z: a float, or elementwise for arrays (a flight log's
    columns); the float path stays in `math`, as the tick calls it each period."""
    if isinstance(roll, (float, int)) and isinstance(pitch, (float, int)):
        return math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))
    return np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0))


def wrap_angle(angle):
    """An angle (rad) wrapped to (-π, π]: a float, or elementwise for an array.

    Angles already in range come back unchanged; a float is wrapped exactly (IEEE remainder).
    """
    if isinstance(angle, (float, int)):
        if -math.pi < angle <= math.pi:
            return float(angle)
        wrapped = math.remainder(angle, 2.0 * math.pi)  # exact, in [-π, π]
        return math.pi if wrapped <= -math.pi else wrapped
    angle = np.asarray(angle, dtype=float)
    if angle.size and float(np.abs(angle).max()) < math.pi:  # each tick's window: in range
        return angle.copy()
    wrapped = np.pi - np.mod(np.pi - angle, 2.0 * np.pi)  # rounding may leave it at -π
    wrapped = np.where(wrapped <= -np.pi, np.pi, wrapped)
    return np.where((angle > -np.pi) & (angle <= np.pi), angle, wrapped)


def attitude_and_thrust(thrust_along_body_z_n, yaw):
    """ZYX Euler angles (..., 3) and thrust T (...) of the attitude whose body z axis b3 points
    along the given vector T b3 (N, NED; the rotors push along -b3) and whose ZYX yaw is yaw.

    T b3 = m (g e_z - a) + F_ext for an acceleration a under an external force F_ext. Body x is
    b1 = y_c × b3 / |y_c × b3| with the heading's horizontal y_c = (-sin ψ, cos ψ, 0). Takes one
    vector (3,) and a yaw, or many (L, 3) with as many yaws; written by components, on Python
    floats for one vector (the SITL's position loop and `coordinated_yaw` ask one at a time).
    """
    if np.ndim(yaw) == 0 and np.ndim(thrust_along_body_z_n) == 1:
        try:
            return _attitude_and_thrust(*map(float, thrust_along_body_z_n), float(yaw), _FLOATS)
        except ZeroDivisionError:  # no thrust, or b3 along y_c: no attitude, NaN as below
            pass
    vector = np.asarray(thrust_along_body_z_n, dtype=float)
    return _attitude_and_thrust(vector[..., 0], vector[..., 1], vector[..., 2], yaw, np)


# what _attitude_and_thrust needs of NumPy, for Python floats
_FLOATS = SimpleNamespace(
    sqrt=math.sqrt,
    cos=math.cos,
    sin=math.sin,
    arcsin=math.asin,
    arctan2=math.atan2,
    minimum=min,
    maximum=max,
)


def _attitude_and_thrust(tx, ty, tz, yaw, xp):
    """attitude_and_thrust by components: floats with xp = _FLOATS, arrays with xp = np."""
    thrust = xp.sqrt(tx * tx + ty * ty + tz * tz)
    b3x, b3y, b3z = tx / thrust, ty / thrust, tz / thrust
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    b1x, b1y, b1z = cy * b3z, sy * b3z, -sy * b3y - cy * b3x  # y_c × b3
    norm = xp.sqrt(b1x * b1x + b1y * b1y + b1z * b1z)
    b1x, b1y, b1z = b1x / norm, b1y / norm, b1z / norm
    b2z = b3x * b1y - b3y * b1x  # (b3 × b1)_z
    # R = [b1 b2 b3]; the extraction of euler_from_rotation (.T: (3, L) -> (L, 3))
    pitch = -xp.arcsin(xp.minimum(xp.maximum(b1z, -1.0), 1.0))
    euler = np.array([xp.arctan2(b2z, b3z), pitch, xp.arctan2(b1y, b1x)]).T
    return euler, thrust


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
    if out.ndim == 1:  # one vector, each tick: Python floats, not 0-d array arithmetic
        for i in first_indices:
            x, y = float(out[i]), float(out[i + 1])
            out[i], out[i + 1] = c * x - s * y, s * x + c * y
        return out
    # many vectors (the reference window, each tick): every pair in one product, [x y] R
    columns = _pair_columns(tuple(first_indices))
    pairs = out[..., columns].reshape(*out.shape[:-1], -1, 2)
    out[..., columns] = (pairs @ np.array([[c, s], [-s, c]])).reshape(*out.shape[:-1], -1)
    return out


@functools.cache
def _pair_columns(first_indices: tuple[int, ...]) -> np.ndarray:
    """The columns (i, i + 1, j, j + 1, ...) of the pairs that first_indices start."""
    return np.array([[i, i + 1] for i in first_indices]).ravel()


def to_heading_frame(states: np.ndarray, heading_rad: float) -> np.ndarray:
    """States (..., >= 12) from NED into the heading frame: x, y and vx, vy turned by -heading,
    yaw measured from the heading; roll, pitch, z and body rates are unchanged."""
    out = turn_xy_pairs(states, STATE_XY_PAIRS, -heading_rad)
    out[..., 5] = wrap_angle(out[..., 5] - heading_rad)
    return out


def from_heading_frame(states: np.ndarray, heading_rad: float) -> np.ndarray:
    """Inverse of to_heading_frame (yaw wrapped to (-π, π])."""
    out = turn_xy_pairs(states, STATE_XY_PAIRS, heading_rad)
    out[..., 5] = wrap_angle(out[..., 5] + heading_rad)
    return out
