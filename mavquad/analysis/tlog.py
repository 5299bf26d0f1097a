"""A flight log rebuilt from a MAVLink telemetry log (.tlog), ours or any autopilot's.

One row per LOCAL_POSITION_NED (its time_boot_ms is the clock), with the latest ATTITUDE and
the latest setpoints: position and yaw from (SET_)POSITION_TARGET_LOCAL_NED, roll and pitch
from (SET_)ATTITUDE_TARGET, where their type_mask does not ignore them.  The columns follow
`flightlog.LOG_COLUMNS`; roll_ref and pitch_ref are added when there are attitude setpoints.
With a position setpoint the flight starts at its first one (before it there is nothing to
track); a time_boot_ms that goes back (a restarted vehicle) ends it.  Only one vehicle's
messages are read (`vehicle_system`): a link may carry another's too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pymavlink import mavutil

from mavquad.core.frames import euler_from_quaternion

POSITION_IGNORED = 0b111  # POSITION_TARGET_TYPEMASK_X/Y/Z_IGNORE
YAW_IGNORED = 1024  # POSITION_TARGET_TYPEMASK_YAW_IGNORE
ATTITUDE_IGNORED = 128  # ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
POSITION_TARGETS = ("POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_LOCAL_NED")
ATTITUDE_TARGETS = ("ATTITUDE_TARGET", "SET_ATTITUDE_TARGET")
KINDS = ("LOCAL_POSITION_NED", "ATTITUDE", *POSITION_TARGETS, *ATTITUDE_TARGETS)
NAN3 = (np.nan, np.nan, np.nan)
COLUMNS = ("t", "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "p", "q", "r")
COLUMNS += ("x_ref", "y_ref", "z_ref", "yaw_ref", "roll_ref", "pitch_ref")
SETPOINTS = ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET", "SET_POSITION_TARGET_LOCAL_NED")


def vehicle_system(path: str | Path) -> int | None:
    """The system id of the vehicle a tlog is of: the one its first setpoint was sent to (0,
    broadcast, names none), else the first to send LOCAL_POSITION_NED; None if neither is in
    it.  A link may carry other systems' messages too (another vehicle's, which PX4 and MAVLink
    routers relay), each on its own clock: read together, one vehicle's time_boot_ms goes back
    against the other's."""
    reader = mavutil.mavlink_connection(str(path))
    first_position = None
    while (msg := reader.recv_match(type=[*SETPOINTS, "LOCAL_POSITION_NED"])) is not None:
        if msg.get_type() in SETPOINTS and msg.target_system:
            reader.close()
            return msg.target_system
        if first_position is None and msg.get_type() == "LOCAL_POSITION_NED":
            first_position = msg.get_srcSystem()
    reader.close()
    return first_position


def of_vehicle(msg, system: int | None) -> bool:
    """Whether msg is the vehicle's own or a setpoint sent to it or to all (system None: any)."""
    target = getattr(msg, "target_system", None)
    if system is None or target == 0:
        return True
    return (msg.get_srcSystem() if target is None else target) == system


def read_tlog(path: str | Path) -> dict[str, np.ndarray]:
    """The flight in a .tlog as log columns; ValueError if it holds no positions and attitudes."""
    try:
        system = vehicle_system(path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {(exc.strerror or str(exc)).lower()}") from None
    reader = mavutil.mavlink_connection(str(path))
    rows: list[tuple] = []
    attitude = position_ref = None
    yaw_ref = np.nan
    tilt_ref = (np.nan, np.nan)
    seen_tilt_ref = False
    last_ms = -1
    while (msg := reader.recv_match(type=list(KINDS))) is not None:
        kind = msg.get_type()
        if not of_vehicle(msg, system):
            continue
        if kind == "ATTITUDE":
            attitude = msg
        elif kind in POSITION_TARGETS and not msg.type_mask & POSITION_IGNORED:
            position_ref = (msg.x, msg.y, msg.z)
            yaw_ref = np.nan if msg.type_mask & YAW_IGNORED else msg.yaw
        elif kind in ATTITUDE_TARGETS and not msg.type_mask & ATTITUDE_IGNORED:
            tilt_ref, seen_tilt_ref = euler_from_quaternion(tuple(msg.q))[:2], True
        elif kind == "LOCAL_POSITION_NED" and attitude is not None:
            if msg.time_boot_ms < last_ms:
                break
            if msg.time_boot_ms > last_ms:
                a = attitude
                rows.append(
                    (msg.time_boot_ms / 1e3, msg.x, msg.y, msg.z, a.roll, a.pitch, a.yaw)
                    + (msg.vx, msg.vy, msg.vz, a.rollspeed, a.pitchspeed, a.yawspeed)
                    + (*(position_ref or NAN3), yaw_ref, *tilt_ref)
                )
            last_ms = msg.time_boot_ms
    reader.close()
    if not rows:
        raise ValueError(f"{path}: no LOCAL_POSITION_NED with ATTITUDE in it: not a flight")
    table = np.array(rows, dtype=float)
    tracked = ~np.isnan(table[:, COLUMNS.index("x_ref")])
    if tracked.any():
        table = table[tracked]
    table[:, 0] -= table[0, 0]
    log = {name: table[:, i] for i, name in enumerate(COLUMNS)}
    unset = ("x_ref", "y_ref", "z_ref", "yaw_ref")
    if np.isnan(log["x_ref"]).all():
        log = {k: v for k, v in log.items() if k not in unset}
    elif np.isnan(log["yaw_ref"]).all():
        del log["yaw_ref"]
    if not seen_tilt_ref:
        del log["roll_ref"], log["pitch_ref"]
    return log
