"""The SITL's commander: readiness, arming, flight modes, the setpoint-stream failsafe, landing.

Pure logic on simulated time, as PX4's commander: it decides who flies (`Mode`) and whether the
rotors may turn (`armed`, only once `ready`: `--ready-delay-s` stands for PX4's estimator
settling); the Simulator does the flying. Every decision a pilot should see
is queued in `messages` as (MAV_SEVERITY, text) for STATUSTEXT.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from sitl.config import SitlConfig
from sitl.profiles import Mode, Profile

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink2.MAV_RESULT_DENIED

STREAM_GAP_S = 0.5  # a gap longer than this (below 2 Hz) restarts the stream's age
STREAM_READY_S = 1.0  # how long the stream must have run before OFFBOARD is allowed
TAKEOFF_REACHED_M = 0.1  # takeoff is done this close to its altitude

INFO = mavlink2.MAV_SEVERITY_INFO
CRITICAL = mavlink2.MAV_SEVERITY_CRITICAL


class Commander:
    """Arming state, mode and failsafe of one vehicle."""

    def __init__(self, profile: Profile, config: SitlConfig) -> None:
        self.profile = profile
        self.config = config
        self.armed = False
        self.ready = config.ready_delay_s <= 0  # arming allowed (PX4: preflight checks pass)
        self.mode = Mode.IDLE
        self.mode_since_s = 0.0
        self.mode_changes = 0  # bumped on every transition, so the flyer can re-target
        self.failsafe = False  # in HOLD/LAND because the stream was lost
        self.resumable = False  # generic: a returning stream may take over this HOLD/LAND
        self.takeoff_z_ned_m = 0.0
        self.land_detected = False  # read in LAND only: on the ground for --land-detect-s
        self.flown = False  # armed off the ground since it was last disarmed
        self.messages: list[tuple[int, str]] = []
        self._last_setpoint_s: float | None = None
        self._stream_start_s = 0.0
        self._idle_since_s = 0.0
        self._ground_since_s: float | None = 0.0

    # --- the setpoint stream -----------------------------------------------------------------

    def on_setpoint(self, t_s: float) -> bool:
        """Record a valid setpoint at t_s; True if it is to be flown now."""
        if self._last_setpoint_s is None or t_s - self._last_setpoint_s > STREAM_GAP_S:
            self._stream_start_s = t_s
        self._last_setpoint_s = t_s
        takes_over = self.mode == Mode.IDLE or (
            self.resumable and self.mode in (Mode.HOLD, Mode.LAND)
        )
        if self.armed and self.profile.setpoints_take_over and takes_over:
            if self.failsafe:
                self._say(INFO, "Setpoints are back: external control resumed")
            self.failsafe = self.resumable = False
            self._enter(Mode.EXTERNAL, t_s)
        return self.armed and self.mode == Mode.EXTERNAL

    def expire_stream(self) -> None:
        """Forget the last setpoint: the stream counts as lost from now (lockstep's wall watch)."""
        self._last_setpoint_s = None

    def stream_fresh(self, t_s: float) -> bool:
        """A setpoint arrived within the failsafe timeout."""
        last = self._last_setpoint_s
        return last is not None and t_s - last <= self.config.failsafe_timeout_s

    def stream_ready(self, t_s: float) -> bool:
        """Setpoints have streamed above 2 Hz for about a second (PX4's offboard entry rule)."""
        last = self._last_setpoint_s
        return (
            last is not None
            and t_s - last <= STREAM_GAP_S
            and t_s - self._stream_start_s >= STREAM_READY_S
        )

    # --- commands ----------------------------------------------------------------------------

    def arm(self, t_s: float, force: bool = False) -> tuple[int, str | None]:
        """Arm; before readiness only with force (as PX4: force skips the preflight checks)."""
        if self.armed:
            return ACCEPTED, None
        if not self.ready and not force:
            return TEMPORARILY_REJECTED, "Arming denied: Resolve system health failures first"
        self.armed = True
        self.failsafe = self.resumable = False
        self._idle_since_s = t_s
        if self.profile.setpoints_take_over:
            self._enter(Mode.EXTERNAL if self.stream_fresh(t_s) else Mode.IDLE, t_s)
        self._say(INFO, "Armed")
        return ACCEPTED, None

    @property
    def detects_landing(self) -> bool:
        """Its land detector works (--land-undetected: not once it has flown)."""
        return not (self.config.land_undetected and self.flown)

    def disarm(self, t_s: float, on_ground: bool, force: bool) -> tuple[int, str | None]:
        if not self.armed:
            return ACCEPTED, None
        if not (on_ground and self.detects_landing) and not force:
            return self.profile.disarm_in_air_result, "Disarming denied: not landed"
        self._disarm(t_s, "Disarmed" if on_ground else "Disarmed in flight (forced)")
        return ACCEPTED, None

    def set_mode(self, mode: Mode, t_s: float, on_ground: bool) -> tuple[int, str | None]:
        """Switch to mode on request (DO_SET_MODE, NAV_LAND, NAV_TAKEOFF)."""
        name = self.profile.mode_names[mode]
        if mode == Mode.EXTERNAL:
            ready = (
                self.stream_ready(t_s)
                if not self.profile.setpoints_take_over
                else (self.armed and self.stream_fresh(t_s))
            )
            if not ready:
                return TEMPORARILY_REJECTED, f"Switching to {name} is currently not available"
        elif mode == Mode.IDLE:
            if self.armed and not on_ground and not self.profile.idle_holds_in_air:
                return DENIED, f"{name} denied: vehicle is flying"
        elif not self.armed:
            return TEMPORARILY_REJECTED, f"{name} denied: arm first"
        if mode != self.mode:
            self._enter(mode, t_s)
            self._say(INFO, f"Mode: {name}")
        self.failsafe = self.resumable = False
        return ACCEPTED, None

    def takeoff(self, z_ned_m: float, t_s: float, vehicle_z_ned_m: float) -> tuple[int, str | None]:
        """Climb to z_ned_m (NED down, m), then hold."""
        if z_ned_m > vehicle_z_ned_m - TAKEOFF_REACHED_M:
            return DENIED, "Takeoff denied: altitude not above the vehicle"
        self.takeoff_z_ned_m = z_ned_m
        return self.set_mode(Mode.TAKEOFF, t_s, on_ground=True)

    def start_in_air(self) -> None:
        """A vehicle created airborne starts armed in HOLD, which the stream may take over."""
        self.armed = True
        self._ground_since_s = None
        self._enter(Mode.HOLD, 0.0)
        self.resumable = True

    # --- time --------------------------------------------------------------------------------

    def update(self, t_s: float, on_ground: bool, z_ned_m: float) -> None:
        """Advance the mode logic to t_s given the vehicle's ground contact and altitude."""
        if not self.ready and t_s >= self.config.ready_delay_s:
            self.ready = True
            self._say(INFO, "Ready to arm")
        if on_ground:
            if self._ground_since_s is None:
                self._ground_since_s = t_s
        else:
            self._ground_since_s = None
            self.flown = self.flown or self.armed
        if not self.armed:
            if self.mode == Mode.EXTERNAL and not self.stream_fresh(t_s):
                self._enter(Mode.IDLE, t_s)
            return
        mode = self.mode
        if mode == Mode.EXTERNAL and not self.stream_fresh(t_s):
            self.failsafe = self.resumable = True
            self._enter(Mode.LAND if on_ground else Mode.HOLD, t_s)
            action = "landing" if on_ground else "holding position"
            self._say(CRITICAL, f"Failsafe: setpoint stream lost, {action}")
        elif mode == Mode.IDLE:
            if not on_ground:
                if not self.profile.idle_holds_in_air:
                    self.resumable = True
                    self._enter(Mode.HOLD, t_s)
            elif t_s - max(self._idle_since_s, self.mode_since_s) > self.config.disarm_preflight_s:
                self._disarm(t_s, "Auto-disarmed: no takeoff")
        elif mode == Mode.HOLD:
            if on_ground:
                self._enter(Mode.LAND, t_s)
            elif self.failsafe and t_s - self.mode_since_s >= self.config.hold_before_land_s:
                self._enter(Mode.LAND, t_s)
                self._say(CRITICAL, "Failsafe: landing")
        elif mode == Mode.LAND:
            landed_s = 0.0 if self._ground_since_s is None else t_s - self._ground_since_s
            self.land_detected = landed_s >= self.config.land_detect_s and self.detects_landing
            disarm_s = self.config.land_detect_s + (self.profile.disarm_after_land_s or 0.0)
            detected = self.land_detected and landed_s >= disarm_s
            if detected and not self.config.never_disarm:
                self._disarm(t_s, "Landed, disarmed")
        elif mode == Mode.TAKEOFF and z_ned_m <= self.takeoff_z_ned_m + TAKEOFF_REACHED_M:
            self._enter(Mode.HOLD, t_s)
            self._say(INFO, "Takeoff done: holding")

    @property
    def system_status(self) -> int:
        if not self.armed:
            return mavlink2.MAV_STATE_STANDBY if self.ready else mavlink2.MAV_STATE_UNINIT
        return mavlink2.MAV_STATE_CRITICAL if self.failsafe else mavlink2.MAV_STATE_ACTIVE

    # --- internals ---------------------------------------------------------------------------

    def _enter(self, mode: Mode, t_s: float) -> None:
        self.mode = mode
        self.mode_since_s = t_s
        self.mode_changes += 1
        if mode == Mode.IDLE:
            self._idle_since_s = t_s

    def _disarm(self, t_s: float, reason: str) -> None:
        self.armed = self.flown = False
        self.failsafe = self.resumable = False
        if self.profile.setpoints_take_over or self.mode != Mode.EXTERNAL:
            self._enter(Mode.IDLE, t_s)
        self._say(INFO, reason)

    def _say(self, severity: int, text: str) -> None:
        self.messages.append((severity, text))
