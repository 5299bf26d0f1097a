"""Output adapters: one controller command -> the setpoint message an autopilot accepts.

The controller commands a wrench (T, τx, τy, τz) and predicts the state one tick ahead; each
adapter turns that into one MAVLink message, with `mavquad.core.mixer.Mixer.normalize` as the only
normalization (PROTOCOL.md):

- ``actuator``: SET_ACTUATOR_CONTROL_TARGET group 0, controls = normalized (roll, pitch, yaw
  torque, thrust).  What mavquad-sitl's generic profile flies; PX4 (since v1.14) and ArduPilot
  ignore it.
- ``rates``: SET_ATTITUDE_TARGET with body rates and normalized collective thrust, attitude
  ignored.  The default for PX4 and ArduPilot.  The rates are the predicted ones (one tick
  ahead) led by the motor time constant τ_m: ω⁺ + τ_m J⁻¹ τ.  The autopilot's rate loop only
  reaches a setpoint through its motors' lag, which our model already spent once between the
  torque and ω⁺; without the lead the loop carries that lag twice (in mavquad-sitl's px4
  profile the paper's step then tilts past 70° instead of 43°).
- ``attitude``: SET_ATTITUDE_TARGET with an attitude as a quaternion and thrust, rates
  ignored.  The autopilot's attitude loop is P on the attitude error (PX4's MC_ROLL_P, ...):
  rate setpoint = P (q_sp - q).  Sending the predicted attitude itself would add a lag of
  1 / P that the model does not know (the paper's step then overshoots 265 % in mavquad-sitl's
  px4 profile); so the attitude sent is the predicted one turned by ω / P (body axes), with ω
  the rates the ``rates`` output would send: the P loop then asks for those rates.  P must be
  the autopilot's: `--attitude-p`, or read from its parameters (PX4 MC_ROLL_P, MC_PITCH_P,
  MC_YAW_P; ArduPilot ATC_ANG_RLL_P, ...), or their defaults when it does not answer.

Each also has a safe command for when telemetry goes stale: hover thrust, no torque
(actuator) or level attitude at the last heading (both SET_ATTITUDE_TARGET adapters).

Autopilots (`AUTOPILOTS`): which output `--output auto` picks and which mode hands control to
an offboard computer (MAV_CMD_DO_SET_MODE param1 = 1 custom, param2 / param3 = custom modes).

- MAV_AUTOPILOT_GENERIC (mavquad-sitl generic): actuator; custom mode 1 = EXTERNAL, which
  arming enters by itself while setpoints stream, so it arms first and confirms the mode after.
- MAV_AUTOPILOT_PX4: rates; OFFBOARD, main mode 6 (HEARTBEAT custom_mode 6 << 16), before
  arming.  Setpoints must stream for about a second before the switch and keep coming
  (COM_OF_LOSS_T, 1 s).  Samples from ODOMETRY (ATTITUDE is not streamed until EKF2 uses
  GPS); integer parameters come bit-cast; AUTO.LAND ends the mission and disarms by itself.
- MAV_AUTOPILOT_ARDUPILOTMEGA (Copter): rates; GUIDED_NOGPS, mode 20, before arming (flown
  against ArduCopter 4.6.2 SITL, tests/test_ardupilot.py).  ArduCopter reads
  SET_ATTITUDE_TARGET's thrust as a climb-rate demand (0.5 = hold altitude) unless
  GUID_OPTIONS bit 3 (value 8, "SetAttitudeTarget interprets thrust as thrust") is set: the
  supervisor checks it (and sets it with the user's consent).  Attitude and rate targets
  time out after GUID_TIMEOUT (default 3 s): it then levels and holds altitude.  Arming waits
  ARMING_DELAY (2 s) and a 0.5 s spool-up; LAND ends the mission and disarms by itself.
  (ArduPilot wiki, copter-commands-in-guided-mode; ArduCopter mode_guided.cpp.)

Both: pre-arm readiness is SYS_STATUS health bit MAV_SYS_STATUS_PREARM_CHECK.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.mavutil import mode_string_v10

from mavquad.control.common import ControlOutput
from mavquad.core.dynamics import hover_wrench
from mavquad.core.frames import (
    quaternion_from_euler,
    quaternion_from_rotation_vector,
    quaternion_multiply,
)
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import Vehicle
from mavquad.estimation.kalman import MEASURED_POSE, NoiseLevels
from mavquad.mavlink.autopilots import (
    ARDUCOPTER_MODES,
    ARDUPILOT_ATTITUDE_P,
    GENERIC_MODES,
    PX4_ATTITUDE_P,
    PX4_AUTO,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    px4_custom_mode,
)
from mavquad.mavlink.link import MavLink
from mavquad.mavlink.telemetry import AUTOPILOT_COMPONENT

OUTPUTS = ("actuator", "rates", "attitude")
_IGNORE_RATES = (
    mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)
_IGNORE_ATTITUDE = mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
_IDENTITY = (1.0, 0.0, 0.0, 0.0)
_CONTROLS_MIN = np.array([-1.0, -1.0, -1.0, 0.0])  # roll, pitch, yaw torque; thrust

# the autopilots whose HEARTBEAT custom modes pymavlink names
NAMED_BY_PYMAVLINK = (mavlink2.MAV_AUTOPILOT_PX4, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)


@dataclass(frozen=True)
class Autopilot:
    """What an autopilot family needs from an offboard computer."""

    name: str
    output: str  # the --output auto picks
    mode_name: str
    mode_params: tuple[float, float]  # DO_SET_MODE param2, param3
    custom_mode: int  # HEARTBEAT custom_mode while in that mode
    arm_first: bool  # arm, then switch mode (else switch, then arm)
    attitude_p: dict[str, float]  # attitude P gain parameters (roll, pitch, yaw) and defaults
    hold_name: str  # the autopilot's own position hold, to brake in when it takes over
    hold_params: tuple[float, float]  # DO_SET_MODE param2, param3
    hold_custom_mode: int  # HEARTBEAT custom_mode in that mode
    land_name: str  # and its own landing, which disarms at touchdown
    land_params: tuple[float, float]
    land_custom_mode: int  # HEARTBEAT custom_mode in that mode
    odometry: bool = False  # samples from ODOMETRY (else ATTITUDE + LOCAL_POSITION_NED)
    prearm_check: bool = False  # wait for SYS_STATUS pre-arm health before arming
    spool_s: float = 0.0  # after arming, before the plan's clock starts: arming delay, spool-up
    lands_itself: bool = False  # the mission ends in its LAND, which disarms by itself
    required_bits: tuple[str, int] | None = None  # a parameter whose bits must be set
    params_bytewise: bool = False  # integer parameters come bit-cast in PARAM_VALUE
    noise: NoiseLevels | None = None  # of its estimates, for our estimator (None: the default)
    measured: tuple[int, ...] | None = None  # states our estimator fuses (None: all)
    # its own hover thrust (normalized), the first guess before ours is learned in flight
    hover_thrust_param: str | None = None

    def name_mode(self, heartbeat) -> str:
        """The mode a HEARTBEAT (or None) shows, named: ours for the offboard and landing
        modes, pymavlink's for the rest of PX4's and ArduPilot's, ours for the generic
        SITL's hold, its number otherwise."""
        if heartbeat is None:
            return "mode unknown"
        names = {self.custom_mode: self.mode_name, self.land_custom_mode: self.land_name}
        if heartbeat.custom_mode in names:
            return names[heartbeat.custom_mode]
        if heartbeat.autopilot in NAMED_BY_PYMAVLINK:
            return mode_string_v10(heartbeat)
        if heartbeat.custom_mode == self.hold_custom_mode:  # the generic SITL's hold
            return self.hold_name
        return f"mode {heartbeat.custom_mode}"


_GENERIC, _ARDUCOPTER = GENERIC_MODES, ARDUCOPTER_MODES
AUTOPILOTS = {
    mavlink2.MAV_AUTOPILOT_GENERIC: Autopilot(
        "generic",
        "actuator",
        "EXTERNAL",
        (_GENERIC["EXTERNAL"], 0),
        _GENERIC["EXTERNAL"],
        True,
        PX4_ATTITUDE_P,  # mavquad-sitl's gains are named as PX4's
        "HOLD",
        (_GENERIC["HOLD"], 0),
        _GENERIC["HOLD"],
        "LAND",
        (_GENERIC["LAND"], 0),
        _GENERIC["LAND"],
    ),
    mavlink2.MAV_AUTOPILOT_PX4: Autopilot(
        "px4",
        "rates",
        "OFFBOARD",
        (PX4_OFFBOARD, 0),
        px4_custom_mode(PX4_OFFBOARD),
        False,
        PX4_ATTITUDE_P,
        "AUTO.LOITER",
        (PX4_AUTO, PX4_AUTO_LOITER),
        px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER),
        "AUTO.LAND",
        (PX4_AUTO, PX4_AUTO_LAND),
        px4_custom_mode(PX4_AUTO, PX4_AUTO_LAND),
        odometry=True,  # ATTITUDE only streams once EKF2 fuses GPS; ODOMETRY all along
        prearm_check=True,
        spool_s=0.2,  # its motors answer the first thrust at once (lift-off 0.4-0.8 s)
        lands_itself=True,  # AUTO.LAND disarms ~10 s after the command
        params_bytewise=True,
        # EKF2's velocity in SIH disagrees with its own position by ~0.3 m/s (hover: mean vy
        # 0.34 m/s, dy/dt -0.02 m/s): ours comes from the positions (fused, even at 0.2 m/s,
        # it pulled the demo's pattern RMSE to 116-229 mm). Its ODOMETRY's noise in flight is
        # at most 1.2-1.3 mm, 0.002-0.003 rad, 0.09 rad/s (tools/rate_loop_response.py);
        # position at 2 mm (not 10) flew the demo's pattern at 42-45 mm (54-65 mm), by hand
        measured=MEASURED_POSE + (9, 10, 11),
        noise=NoiseLevels(position_m=0.002, attitude_rad=0.01, rate_radps=0.1),
        hover_thrust_param="MPC_THR_HOVER",  # set per airframe (0.5 by default)
    ),
    mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: Autopilot(
        "ardupilot",
        "rates",
        "GUIDED_NOGPS",
        (_ARDUCOPTER["GUIDED_NOGPS"], 0),
        _ARDUCOPTER["GUIDED_NOGPS"],
        False,
        ARDUPILOT_ATTITUDE_P,
        "LOITER",
        (_ARDUCOPTER["LOITER"], 0),
        _ARDUCOPTER["LOITER"],
        "LAND",
        (_ARDUCOPTER["LAND"], 0),
        _ARDUCOPTER["LAND"],
        prearm_check=True,
        spool_s=2.6,  # ARMING_DELAY 2 s, then MOT_SPOOL_TIME 0.5 s once thrust is positive
        lands_itself=True,  # LAND disarms ~2.4 s after touchdown; a disarm in flight FAILS
        required_bits=("GUID_OPTIONS", 8),  # bit 3: SET_ATTITUDE_TARGET thrust is thrust
        hover_thrust_param="MOT_THST_HOVER",  # learned in flight (MOT_HOVER_LEARN 2)
        # Its EKF's velocity is biased in hover (vy -25 to -31 mm/s where dy/dt is -1 to -4),
        # which held the vehicle 20-25 mm off in y (the step settled there in 4.0-4.7 s).
        # Not fused, the default vehicle file's step swung into the guard (2 flights of 4):
        # it is fused for its damping, with a bias of its own that the positions show.
        noise=NoiseLevels(velocity_bias_walk_mps_per_sqrt_s=0.02),
    ),
}


def autopilot_for(autopilot_type: int) -> Autopilot:
    """The Autopilot entry of a HEARTBEAT's autopilot field; ValueError if unsupported."""
    if autopilot_type not in AUTOPILOTS:
        entry = mavlink2.enums["MAV_AUTOPILOT"].get(autopilot_type)
        name = entry.name if entry else str(autopilot_type)
        raise ValueError(f"unsupported autopilot {name}: mavquad flies generic, PX4, ArduPilot")
    return AUTOPILOTS[autopilot_type]


def hover_controls(vehicle: Vehicle) -> np.ndarray:
    """The normalized controls (roll, pitch, yaw torque, thrust) that hold vehicle in hover."""
    return Mixer.for_vehicle(vehicle).normalize(hover_wrench(vehicle))


class Output:
    """Common part: the link, the vehicle's mixer and the addressee of every setpoint."""

    name = ""

    def __init__(self, link: MavLink, vehicle: Vehicle, target: int):
        self.link, self.target = link, target
        self.mixer = Mixer.for_vehicle(vehicle)
        self._hover_wrench = hover_wrench(vehicle)
        # the vehicle's hover thrust over the file's, learned in flight
        # (`mavquad.estimation.hover_thrust`): every normalized thrust is sent times this
        self.thrust_scale = 1.0

    def controls(self, wrench: np.ndarray) -> np.ndarray:
        """The normalized controls (roll, pitch, yaw torque, thrust) to send for wrench."""
        controls = self.mixer.normalize(wrench)
        controls[3] *= self.thrust_scale
        return controls

    @property
    def hover_controls(self) -> np.ndarray:
        """The normalized controls that hold the vehicle in hover, level (as sent)."""
        return self.controls(self._hover_wrench)

    @property
    def filed_hover_thrust(self) -> float:
        """The normalized thrust that hovers the vehicle as its file says (unscaled)."""
        return float(self.mixer.normalize(self._hover_wrench)[3])

    def send(self, out: ControlOutput, time_us: int) -> None:
        """The setpoint for one controller command, stamped time_us (lockstep echoes it)."""
        raise NotImplementedError

    def send_safe(self, yaw_rad: float, time_us: int) -> None:
        """Hover thrust and level (or no torque): what to send while blind."""
        raise NotImplementedError

    def send_idle(self, yaw_rad: float, time_us: int) -> None:
        """No thrust and level (or no torque): what to send on the ground before take-off."""
        raise NotImplementedError


class ActuatorOutput(Output):
    """SET_ACTUATOR_CONTROL_TARGET group 0: normalized torques and thrust."""

    name = "actuator"

    def send(self, out: ControlOutput, time_us: int) -> None:
        self._controls(self.controls(out.wrench), time_us)

    def send_safe(self, yaw_rad: float, time_us: int) -> None:
        self._controls(self.hover_controls, time_us)

    def send_idle(self, yaw_rad: float, time_us: int) -> None:
        self._controls(np.zeros(4), time_us)

    def _controls(self, controls: np.ndarray, time_us: int) -> None:
        # the message's ranges (a saturated wrench is inside them but for rounding)
        controls = controls.clip(_CONTROLS_MIN, 1.0)
        padded = [*map(float, controls), 0.0, 0.0, 0.0, 0.0]
        self.link.send(
            self.link.mav.set_actuator_control_target_encode(
                time_us, 0, self.target, AUTOPILOT_COMPONENT, padded
            )
        )


class AttitudeTargetOutput(Output):
    """SET_ATTITUDE_TARGET, level at hover thrust when blind and at none on the ground before
    take-off; subclasses choose what to fly."""

    def send_safe(self, yaw_rad: float, time_us: int) -> None:
        self._send_level(yaw_rad, float(self.hover_controls[3]), time_us)

    def send_idle(self, yaw_rad: float, time_us: int) -> None:
        self._send_level(yaw_rad, 0.0, time_us)

    def _send_level(self, yaw_rad: float, thrust: float, time_us: int) -> None:
        level = quaternion_from_euler(0.0, 0.0, yaw_rad)
        self._send(time_us, _IGNORE_RATES, level, (0.0, 0.0, 0.0), thrust)

    def _send(self, time_us, type_mask, q, rates, thrust) -> None:
        thrust = min(1.0, max(0.0, thrust))  # the message's range; rounding may leave it
        self.link.send(
            self.link.mav.set_attitude_target_encode(
                time_us // 1000, self.target, AUTOPILOT_COMPONENT, type_mask, q, *rates, thrust
            )
        )


class RatesOutput(AttitudeTargetOutput):
    """SET_ATTITUDE_TARGET: the predicted body rates, led by τ_m (or by the vehicle's rate
    loop delay less one period), and collective thrust."""

    name = "rates"

    def __init__(self, link: MavLink, vehicle: Vehicle, target: int, period_s: float):
        super().__init__(link, vehicle, target)
        lead_s = vehicle.motor_time_constant_s
        if vehicle.rate_loop_delay_s is not None:  # the rates one period ahead are predicted
            lead_s = max(0.0, vehicle.rate_loop_delay_s - period_s)
        self.lead = lead_s / np.array(vehicle.inertia_kg_m2)  # per unit torque (s / kg m²)

    def send(self, out: ControlOutput, time_us: int) -> None:
        self._send(time_us, _IGNORE_ATTITUDE, _IDENTITY, self.wanted(out), self.thrust(out))

    def thrust(self, out: ControlOutput) -> float:
        """The collective thrust to ask for, normalized 0..1."""
        return float(self.controls(out.wrench)[3])

    def wanted(self, out: ControlOutput) -> np.ndarray:
        """Body rates to ask for (rad/s): the predicted ones, led by the motor lag."""
        return out.predicted_state[9:12] + self.lead * out.wrench[1:]


class AttitudeOutput(RatesOutput):
    """SET_ATTITUDE_TARGET: the attitude whose error the autopilot's P loop turns into the
    rates the rates output would send, as a quaternion, and collective thrust."""

    name = "attitude"

    def __init__(
        self, link: MavLink, vehicle: Vehicle, target: int, period_s: float, attitude_p=None
    ):
        super().__init__(link, vehicle, target, period_s)
        self.attitude_p = np.asarray(attitude_p or tuple(PX4_ATTITUDE_P.values()), dtype=float)

    def send(self, out: ControlOutput, time_us: int) -> None:
        predicted = quaternion_from_euler(*out.predicted_state[3:6])
        ahead = quaternion_from_rotation_vector(self.wanted(out) / self.attitude_p)
        q = quaternion_multiply(predicted, ahead)  # turned by ω / P in body axes
        self._send(time_us, _IGNORE_RATES, q, (0.0, 0.0, 0.0), self.thrust(out))


def make_output(
    name: str, link: MavLink, vehicle: Vehicle, target: int, period_s: float, attitude_p=None
) -> Output:
    """The adapter called name (one of OUTPUTS) for vehicle, addressed to system target, for a
    loop of period_s; attitude_p: the autopilot's attitude P gains (roll, pitch, yaw; 1/s) for
    ``attitude``."""
    if name == AttitudeOutput.name:
        return AttitudeOutput(link, vehicle, target, period_s, attitude_p)
    if name == RatesOutput.name:
        return RatesOutput(link, vehicle, target, period_s)
    return ActuatorOutput(link, vehicle, target)
