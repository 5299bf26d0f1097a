"""What the SITL vehicle sends: message builders, per-link stream schedules, STATUSTEXT chunks.

Samples (attitude, position, odometry, IMU, ...) are scheduled on simulated time in physics
steps, so their time stamps are exact multiples of the interval; status messages (HEARTBEAT,
SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, TIMESYNC) run on the wall clock so discovery
works whatever simulated time does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.dialects.v20.common import MAVLink_message

from mavquad.core.frames import quaternion_from_euler
from sitl.config import SitlConfig
from sitl.profiles import Profile
from sitl.simulated_vehicle import Simulator

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius, for the flat-earth conversion
STATUSTEXT_LEN = 50
SW_VERSION = 0 << 24 | 1 << 16 | 0 << 8 | 255  # 0.1.0, release (PX4's encoding)
BATTERY_CELLS = 4
BATTERY_ENDURANCE_S = 1200.0  # armed time from full to empty
BATTERY_CURRENT_A = (0.3, 15.0)  # disarmed, armed

HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = mavlink2.MAVLINK_MSG_ID_SYS_STATUS
ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL_POSITION_INT = mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
EXTENDED_SYS_STATE = mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
HOME_POSITION = mavlink2.MAVLINK_MSG_ID_HOME_POSITION
AUTOPILOT_VERSION = mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
ODOMETRY = mavlink2.MAVLINK_MSG_ID_ODOMETRY
ALTITUDE = mavlink2.MAVLINK_MSG_ID_ALTITUDE
VFR_HUD = mavlink2.MAVLINK_MSG_ID_VFR_HUD
ATTITUDE_TARGET = mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET
TIMESYNC = mavlink2.MAVLINK_MSG_ID_TIMESYNC
HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION

TICK_MESSAGES = (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED)  # every lockstep tick
WALL = "wall"
SIM = "sim"
WALL_STREAMS = (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, TIMESYNC)
MILLI_G = 1000.0 / 9.80665  # HIL_STATE_QUATERNION accelerations are in mG
# ODOMETRY covariance: the diagonal of a 6x6 symmetric matrix in its 21-value upper triangle
_DIAGONAL = (0, 6, 11, 15, 18, 20)

_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
)


def default_rates_hz(
    config: SitlConfig, profile: Profile, link: str
) -> dict[int, tuple[float, str]]:
    """Every stream link can send: default rate (0: off until requested) and clock.

    The offboard link of a profile with its own table (px4: what PX4's "onboard" mode streams)
    starts with that table; every other link with the configured rates.
    """
    rates = {
        HEARTBEAT: 1.0,
        SYS_STATUS: 1.0,
        EXTENDED_SYS_STATE: 1.0,
        ATTITUDE: config.attitude_rate_hz,
        ATTITUDE_QUATERNION: config.attitude_rate_hz,
        LOCAL_POSITION_NED: config.position_rate_hz,
        GLOBAL_POSITION_INT: config.global_position_rate_hz,
        HIGHRES_IMU: 0.0,
        HOME_POSITION: 0.0,
        ODOMETRY: 0.0,
        ALTITUDE: 0.0,
        VFR_HUD: 0.0,
        ATTITUDE_TARGET: 0.0,
        TIMESYNC: 0.0,
        HIL_STATE_QUATERNION: 0.0,
    }
    if link == "offboard" and profile.offboard_rates_hz is not None:
        rates = dict.fromkeys(rates, 0.0) | profile.offboard_rates_hz
    return {msg_id: (hz, WALL if msg_id in WALL_STREAMS else SIM) for msg_id, hz in rates.items()}


@dataclass
class _Stream:
    default_interval: float  # in the clock's units (physics steps or seconds); 0 = off
    clock: str
    interval: float
    next_due: float


class Schedule:
    """When each stream of one link is next due; SET_MESSAGE_INTERVAL edits it."""

    def __init__(self, rates_hz: dict[int, tuple[float, str]], physics_rate_hz: float) -> None:
        self._steps_per_s = physics_rate_hz
        self._streams: dict[int, _Stream] = {}
        for msg_id, (rate_hz, clock) in rates_hz.items():
            interval = self._interval(1.0 / rate_hz, clock) if rate_hz > 0 else 0.0
            self._streams[msg_id] = _Stream(interval, clock, interval, 0.0)

    def _interval(self, seconds: float, clock: str) -> float:
        return max(1.0, round(seconds * self._steps_per_s)) if clock == SIM else seconds

    def knows(self, msg_id: int) -> bool:
        return msg_id in self._streams

    def set_interval_us(self, msg_id: int, interval_us: float) -> None:
        """-1 disables, 0 restores the default, > 0 sets the interval (microseconds); due now."""
        stream = self._streams[msg_id]
        if interval_us < 0:
            stream.interval = 0.0
        elif interval_us == 0:
            stream.interval = stream.default_interval
        else:
            stream.interval = self._interval(interval_us * 1e-6, stream.clock)
        stream.next_due = 0.0

    def interval_us(self, msg_id: int) -> int:
        """Current interval for MESSAGE_INTERVAL: -1 when disabled."""
        stream = self._streams[msg_id]
        if stream.interval == 0:
            return -1
        seconds = stream.interval / self._steps_per_s if stream.clock == SIM else stream.interval
        return round(seconds * 1e6)

    def next_due(self, clock: str) -> float:
        return min(
            (s.next_due for s in self._streams.values() if s.clock == clock and s.interval),
            default=math.inf,
        )

    def due(self, clock: str, now: float, skip: tuple[int, ...] = ()) -> list[int]:
        """Streams due at now (then rescheduled); a stream that fell behind skips, not bursts."""
        ids = []
        for msg_id, s in self._streams.items():
            if s.clock != clock or not s.interval or s.next_due > now or msg_id in skip:
                continue
            ids.append(msg_id)
            s.next_due += s.interval
            if s.next_due <= now:
                s.next_due = now + s.interval
        return ids


def statustext_messages(severity: int, text: str, chunk_id: int) -> list[MAVLink_message]:
    """STATUSTEXT messages for text: one if it fits in 50 characters, else numbered chunks."""
    data = text.encode("utf-8", "replace")
    if len(data) <= STATUSTEXT_LEN:
        return [mavlink2.MAVLink_statustext_message(severity, data, 0, 0)]
    chunks = [data[i : i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")  # a short chunk ends the sequence
    return [
        mavlink2.MAVLink_statustext_message(severity, chunk, chunk_id, seq)
        for seq, chunk in enumerate(chunks)
    ]


def ned_to_global(
    north_m: float, east_m: float, down_m: float, lat_deg: float, lon_deg: float, alt_m: float
) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of a NED offset from a home point, flat-earth."""
    lat = lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat_deg))))
    return lat, lon, alt_m - down_m


class VehicleMessages:
    """Builds each message the vehicle sends, from the simulator's current reading and modes."""

    def __init__(self, sim: Simulator, config: SitlConfig, profile: Profile) -> None:
        self.sim = sim
        self.config = config
        self.profile = profile
        self.cpu_share = 0.0  # of one core, reported as SYS_STATUS load
        self._builders = {
            HEARTBEAT: self.heartbeat,
            SYS_STATUS: self.sys_status,
            EXTENDED_SYS_STATE: self.extended_sys_state,
            ATTITUDE: self.attitude,
            ATTITUDE_QUATERNION: self.attitude_quaternion,
            LOCAL_POSITION_NED: self.local_position_ned,
            GLOBAL_POSITION_INT: self.global_position_int,
            HIGHRES_IMU: self.highres_imu,
            HOME_POSITION: self.home_position,
            AUTOPILOT_VERSION: self.autopilot_version,
            ODOMETRY: self.odometry,
            ALTITUDE: self.altitude,
            VFR_HUD: self.vfr_hud,
            ATTITUDE_TARGET: self.attitude_target,
            TIMESYNC: self.timesync,
            HIL_STATE_QUATERNION: self.hil_state_quaternion,
        }

    def available(self, msg_id: int) -> bool:
        """False for what the profile holds back until the vehicle is ready (its estimate)."""
        return self.sim.commander.ready or msg_id not in self.profile.held_until_ready

    def can_build(self, msg_id: int) -> bool:
        return msg_id in self._builders

    def message(self, msg_id: int) -> MAVLink_message:
        return self._builders[msg_id]()

    def heartbeat(self) -> MAVLink_message:
        commander = self.sim.commander
        base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if commander.armed:
            base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR,
            self.profile.autopilot,
            base_mode,
            self.profile.custom_mode(commander.mode),
            commander.system_status,
            3,
        )

    def sys_status(self) -> MAVLink_message:
        health = _SENSORS
        if self.profile.reports_prearm_check and self.sim.commander.ready:
            health |= mavlink2.MAV_SYS_STATUS_PREARM_CHECK  # in health only, as PX4
        charge = max(0.0, 1.0 - self.sim.armed_time_s / BATTERY_ENDURANCE_S)
        volts = BATTERY_CELLS * (3.5 + 0.7 * charge)
        amps = BATTERY_CURRENT_A[self.sim.commander.armed]
        return mavlink2.MAVLink_sys_status_message(
            _SENSORS,
            _SENSORS,
            health,
            min(1000, round(self.cpu_share * 1000)),
            round(volts * 1000),
            round(amps * 100),
            round(charge * 100),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def extended_sys_state(self) -> MAVLink_message:
        return mavlink2.MAVLink_extended_sys_state_message(
            mavlink2.MAV_VTOL_STATE_UNDEFINED, self.sim.landed_state
        )

    def attitude(self) -> MAVLink_message:
        s = self.sim.sample()
        x = s.state
        return mavlink2.MAVLink_attitude_message(
            s.time_boot_ms, x[3], x[4], x[5], x[9], x[10], x[11]
        )

    def attitude_quaternion(self) -> MAVLink_message:
        s = self.sim.sample()
        x = s.state
        q = quaternion_from_euler(x[3], x[4], x[5])
        return mavlink2.MAVLink_attitude_quaternion_message(
            s.time_boot_ms, *q, x[9], x[10], x[11], [0.0, 0.0, 0.0, 0.0]
        )

    def local_position_ned(self) -> MAVLink_message:
        s = self.sim.sample()
        x = s.state
        return mavlink2.MAVLink_local_position_ned_message(
            s.time_boot_ms, x[0], x[1], x[2], x[6], x[7], x[8]
        )

    def global_position_int(self) -> MAVLink_message:
        s = self.sim.sample()
        x = s.state
        c = self.config
        home = (c.home_lat_deg, c.home_lon_deg, c.home_alt_m)
        lat, lon, alt = ned_to_global(x[0], x[1], x[2], *home)
        heading_cdeg = round(math.degrees(x[5]) * 100) % 36000
        return mavlink2.MAVLink_global_position_int_message(
            s.time_boot_ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            round(-x[2] * 1000),
            *(_int16(v * 100) for v in (x[6], x[7], x[8])),
            heading_cdeg,
        )

    def highres_imu(self) -> MAVLink_message:
        s = self.sim.sample()
        x = s.state
        ax, ay, az = self.sim.specific_force_frd()
        updated = 0b111111  # x/y/z acc, x/y/z gyro
        return mavlink2.MAVLink_highres_imu_message(
            s.time_usec, ax, ay, az, x[9], x[10], x[11], 0, 0, 0, 0, 0, 0, 0, updated, 0
        )

    def odometry(self) -> MAVLink_message:
        """As PX4 sends it: frame and child frame LOCAL_NED (velocity NED), body rates."""
        s = self.sim.sample()
        x = s.state
        sigmas = self.sim.noise.sigmas  # the 12-state's order: position, attitude, velocity, rates
        pose_covariance = [math.nan] * 21  # as PX4: variances only, NaN off the diagonal
        velocity_covariance = [math.nan] * 21
        for k, index in enumerate(_DIAGONAL):
            pose_covariance[index] = float(sigmas[k]) ** 2
            velocity_covariance[index] = float(sigmas[6 + k]) ** 2
        local_ned = mavlink2.MAV_FRAME_LOCAL_NED
        return mavlink2.MAVLink_odometry_message(
            s.time_usec,
            local_ned,
            local_ned,
            x[0],
            x[1],
            x[2],
            quaternion_from_euler(x[3], x[4], x[5]),
            x[6],
            x[7],
            x[8],
            x[9],
            x[10],
            x[11],
            pose_covariance,
            velocity_covariance,
            0,
            mavlink2.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            0,
        )

    def altitude(self) -> MAVLink_message:
        """Flat ground at the origin's height: local, relative and terrain heights are all -z."""
        s = self.sim.sample()
        height = -s.state[2]
        amsl = self.config.home_alt_m + height
        return mavlink2.MAVLink_altitude_message(
            s.time_usec, amsl, amsl, height, height, height, height
        )

    def vfr_hud(self) -> MAVLink_message:
        """Ground speed (as airspeed too: no airspeed sensor), heading, collective throttle."""
        s = self.sim.sample()
        x = s.state
        throttle = self.sim.mixer.normalize(self.sim.plant.wrench())[3]
        speed = math.hypot(x[6], x[7])
        heading_deg = round(math.degrees(x[5])) % 360
        amsl = self.config.home_alt_m - x[2]
        return mavlink2.MAVLink_vfr_hud_message(
            speed, speed, heading_deg, round(100 * throttle), amsl, -x[8]
        )

    def attitude_target(self) -> MAVLink_message:
        """What the attitude loops track (level with no thrust while they track nothing)."""
        target = self.sim.attitude_target()
        s = self.sim.sample()
        if target is None:
            return mavlink2.MAVLink_attitude_target_message(
                s.time_boot_ms, 0b111, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0
            )
        if target.q is None:
            ignore_attitude = mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
            return mavlink2.MAVLink_attitude_target_message(
                s.time_boot_ms,
                ignore_attitude,
                [1.0, 0.0, 0.0, 0.0],
                *target.rates_radps,
                target.thrust,
            )
        return mavlink2.MAVLink_attitude_target_message(
            s.time_boot_ms, 0b111, list(target.q), 0.0, 0.0, 0.0, target.thrust
        )

    def timesync(self) -> MAVLink_message:
        """A TIMESYNC request (tc1 0) stamped with the vehicle's clock, as PX4 sends them."""
        return mavlink2.MAVLink_timesync_message(0, round(self.sim.time_s * 1e9))

    def hil_state_quaternion(self) -> MAVLink_message:
        """Ground truth, as PX4 SIH sends it on request: the noise-free state."""
        x = self.sim.plant.x
        c = self.config
        home = (c.home_lat_deg, c.home_lon_deg, c.home_alt_m)
        lat, lon, alt = ned_to_global(x[0], x[1], x[2], *home)
        accel = (_int16(a * MILLI_G) for a in self.sim.specific_force_frd())
        speed_cmps = _int16(100 * math.hypot(x[6], x[7], x[8]))
        return mavlink2.MAVLink_hil_state_quaternion_message(
            self.sim.sample().time_usec,
            quaternion_from_euler(x[3], x[4], x[5]),
            x[9],
            x[10],
            x[11],
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            *(_int16(v * 100) for v in (x[6], x[7], x[8])),
            speed_cmps,
            speed_cmps,
            *accel,
        )

    def home_position(self) -> MAVLink_message:
        c = self.config
        return mavlink2.MAVLink_home_position_message(
            round(c.home_lat_deg * 1e7),
            round(c.home_lon_deg * 1e7),
            round(c.home_alt_m * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self.sim.sample().time_usec,
        )

    def autopilot_version(self) -> MAVLink_message:
        return mavlink2.MAVLink_autopilot_version_message(
            self.profile.capabilities,
            SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            1,
            [0] * 18,
        )


def _int16(value: float) -> int:
    return max(-32768, min(32767, round(value)))
