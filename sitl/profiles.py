"""Autopilot profiles: how each one names its flight modes on the wire and what it accepts.

The SITL has one set of flight modes (`Mode`); a profile maps them to HEARTBEAT custom_mode
and back from MAV_CMD_DO_SET_MODE, as docs/PROTOCOL.md fixes them, with the encodings of
`mavquad.mavlink.autopilots`.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.autopilots import (
    GENERIC_MODES,
    PX4_AUTO,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_TAKEOFF,
    PX4_OFFBOARD,
    PX4_POSCTL,
    px4_custom_mode,
    px4_mode_params,
    px4_requested_mode,
)


class Mode(enum.Enum):
    """What flies the vehicle: nothing (idle), the external stream, or the autopilot itself."""

    IDLE = "idle"  # generic STANDBY, px4 POSCTL (holds position if airborne)
    EXTERNAL = "external"  # generic EXTERNAL, px4 OFFBOARD
    HOLD = "hold"  # generic HOLD, px4 AUTO.LOITER
    LAND = "land"  # generic LAND, px4 AUTO.LAND
    TAKEOFF = "takeoff"  # generic TAKEOFF, px4 AUTO.TAKEOFF


_CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)


@dataclass(frozen=True)
class Profile:
    """One autopilot personality of the SITL."""

    name: str
    autopilot: int  # HEARTBEAT autopilot (MAV_AUTOPILOT_*)
    setpoint_message: str  # the setpoint it flies on in EXTERNAL
    capabilities: int  # AUTOPILOT_VERSION capabilities
    custom_modes: dict[Mode, int]
    mode_names: dict[Mode, str]
    setpoints_take_over: bool  # generic: setpoints enter EXTERNAL by themselves when armed
    idle_holds_in_air: bool  # px4: POSCTL without sticks holds position
    requested_custom_mode: Callable[[float, float], int]  # DO_SET_MODE param2, param3 ->
    set_mode_params: Callable[[int], tuple[float, float]]  # SET_MODE custom_mode -> param2, 3
    takeoff_param7_amsl: bool  # NAV_TAKEOFF param7: AMSL (PX4) or above home (as ArduPilot)
    disarm_in_air_result: int  # MAV_RESULT of a disarm in the air without the force value
    disarm_after_land_s: float | None  # px4: LAND reports LANDING until its land detection
    # (`--land-detect-s` on the ground), then ON_GROUND, and disarms this long after
    # (COM_DISARM_LAND); None: ON_GROUND at touchdown, disarmed at land detection
    reports_prearm_check: bool  # SYS_STATUS health has MAV_SYS_STATUS_PREARM_CHECK when ready
    offboard_rates_hz: dict[int, float] | None  # unasked streams of the offboard link (None:
    # the configured rates, as on the gcs link); any other stream starts off
    held_until_ready: tuple[int, ...]  # not sent at all before readiness (PX4: no attitude
    # estimate before EKF2 fuses GPS), whatever their rate

    def custom_mode(self, mode: Mode) -> int:
        return self.custom_modes[mode]

    def mode_from_command(self, param2: float, param3: float) -> Mode | None:
        """The Mode a DO_SET_MODE (param1 with CUSTOM_MODE_ENABLED) asks for, None if unknown."""
        wanted = self.requested_custom_mode(param2, param3)
        for mode, value in self.custom_modes.items():
            if value == wanted:
                return mode
        return None


_GENERIC_NAMES = {
    Mode.IDLE: "STANDBY",
    Mode.EXTERNAL: "EXTERNAL",
    Mode.HOLD: "HOLD",
    Mode.LAND: "LAND",
    Mode.TAKEOFF: "TAKEOFF",
}

GENERIC = Profile(
    name="generic",
    autopilot=mavlink2.MAV_AUTOPILOT_GENERIC,
    setpoint_message="SET_ACTUATOR_CONTROL_TARGET",
    # bit 1024 was MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET before it was retired
    capabilities=_CAPABILITIES | mavlink2.MAV_PROTOCOL_CAPABILITY_RESERVED3,
    custom_modes={mode: GENERIC_MODES[name] for mode, name in _GENERIC_NAMES.items()},
    mode_names=_GENERIC_NAMES,
    setpoints_take_over=True,
    idle_holds_in_air=False,
    requested_custom_mode=lambda param2, _param3: int(param2),
    set_mode_params=lambda custom_mode: (float(custom_mode), 0.0),
    takeoff_param7_amsl=False,  # MAVSDK sends the height above home to non-PX4 autopilots
    disarm_in_air_result=mavlink2.MAV_RESULT_DENIED,
    disarm_after_land_s=None,
    reports_prearm_check=False,
    offboard_rates_hz=None,
    held_until_ready=(),
)

# What PX4 1.15 SITL's offboard link (MAVLink mode "onboard") streams unasked, rounded from the
# rates measured there (docs/PROTOCOL.md); the rest only on request.
PX4_ONBOARD_RATES_HZ = {
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 100.0,  # these three only once the estimator is up
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink2.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mavlink2.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    mavlink2.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    mavlink2.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
}

PX4 = Profile(
    name="px4",
    autopilot=mavlink2.MAV_AUTOPILOT_PX4,
    setpoint_message="SET_ATTITUDE_TARGET",
    capabilities=_CAPABILITIES | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
    custom_modes={
        Mode.IDLE: px4_custom_mode(PX4_POSCTL),
        Mode.EXTERNAL: px4_custom_mode(PX4_OFFBOARD),
        Mode.HOLD: px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER),
        Mode.LAND: px4_custom_mode(PX4_AUTO, PX4_AUTO_LAND),
        Mode.TAKEOFF: px4_custom_mode(PX4_AUTO, PX4_AUTO_TAKEOFF),
    },
    mode_names={
        Mode.IDLE: "Position",
        Mode.EXTERNAL: "Offboard",
        Mode.HOLD: "Hold",
        Mode.LAND: "Land",
        Mode.TAKEOFF: "Takeoff",
    },
    setpoints_take_over=False,
    idle_holds_in_air=True,
    requested_custom_mode=px4_requested_mode,
    set_mode_params=px4_mode_params,
    takeoff_param7_amsl=True,
    disarm_in_air_result=mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
    disarm_after_land_s=2.0,  # COM_DISARM_LAND
    reports_prearm_check=True,
    offboard_rates_hz=PX4_ONBOARD_RATES_HZ,
    held_until_ready=(
        mavlink2.MAVLINK_MSG_ID_ATTITUDE,
        mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
        mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    ),
)

PROFILES = {p.name: p for p in (GENERIC, PX4)}
