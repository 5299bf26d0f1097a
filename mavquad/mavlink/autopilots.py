"""What each autopilot family calls things on the wire: flight-mode encodings and gain names.

The one place for these numbers; the offboard controller (`mavquad.offboard.outputs`) and the
SITL's profiles (`sitl.profiles`) both read them from here.

- PX4: HEARTBEAT custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h); a
  MAV_CMD_DO_SET_MODE carries the main mode in param2 and the sub-mode in param3.
- ArduCopter: custom_mode is the mode number itself (ArduCopter/mode.h), sent in param2.
- generic: mavquad-sitl's own modes for MAV_AUTOPILOT_GENERIC, custom_mode as listed.

Attitude loops: P gains (1/s, roll, pitch, yaw) by parameter name, with their defaults.
"""

from __future__ import annotations

# PX4 main modes (px4_custom_mode.h PX4_CUSTOM_MAIN_MODE_*)
PX4_POSCTL, PX4_AUTO, PX4_OFFBOARD = 3, 4, 6
# PX4 sub-modes of AUTO (PX4_CUSTOM_SUB_MODE_AUTO_*)
PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_LAND = 2, 3, 6
_PX4_WITHOUT_SUB_MODE = (PX4_POSCTL, PX4_OFFBOARD)  # sub-mode ignored when set

# ArduCopter flight modes (ArduCopter/mode.h Mode::Number)
ARDUCOPTER_MODES = {"GUIDED": 4, "LOITER": 5, "LAND": 9, "BRAKE": 17, "GUIDED_NOGPS": 20}

# mavquad-sitl's generic custom modes (docs/PROTOCOL.md)
GENERIC_MODES = {"STANDBY": 0, "EXTERNAL": 1, "HOLD": 2, "LAND": 3, "TAKEOFF": 4}

# attitude loop P gains (roll, pitch, yaw; 1/s): parameter names and defaults
PX4_ATTITUDE_P = {"MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5, "MC_YAW_P": 2.8}
ARDUPILOT_ATTITUDE_P = {"ATC_ANG_RLL_P": 4.5, "ATC_ANG_PIT_P": 4.5, "ATC_ANG_YAW_P": 4.5}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode of a main mode and sub-mode."""
    return main_mode << 16 | sub_mode << 24


def px4_mode_params(custom_mode: int) -> tuple[float, float]:
    """DO_SET_MODE param2, param3 (main mode, sub-mode) for a PX4 custom_mode."""
    return float(custom_mode >> 16 & 0xFF), float(custom_mode >> 24 & 0xFF)


def px4_requested_mode(param2: float, param3: float) -> int:
    """The custom_mode a PX4 DO_SET_MODE asks for (POSCTL and OFFBOARD ignore the sub-mode)."""
    main_mode = int(param2)
    if main_mode in _PX4_WITHOUT_SUB_MODE:
        return px4_custom_mode(main_mode)
    return px4_custom_mode(main_mode, int(param3))
