"""Every `mavquad-sitl` default in one place, and how flags and a TOML file override them.

Precedence: the defaults below < the TOML file (`--config FILE`) < flags given on the command
line. TOML keys are the flag names with underscores (`physics_rate_hz = 500`), plus two tables:
`[wind]` (passed to `mavquad.sim.wind.wind_from_config`) and `[noise]` (to
`SensorNoise.from_config`).
A few flags write into those tables, e.g. `--wind-ned` sets `wind.constant_ned`.
"""

from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from sitl import plants, profiles

PROFILES = tuple(profiles.PROFILES)  # the profile names
LOG_LEVELS = ("debug", "info", "warning", "error")

# flags that write into the [wind] / [noise] tables: flag name -> path inside the config
TABLE_FLAGS: dict[str, tuple[str, ...]] = {
    "wind_ned": ("wind", "constant_ned"),
    "turbulence_scale": ("wind", "dryden", "sigma_scale"),
    "noise_position_m": ("noise", "sigma_position_m"),
    "noise_velocity_mps": ("noise", "sigma_velocity_mps"),
    "noise_attitude_rad": ("noise", "sigma_attitude_rad"),
    "noise_rate_radps": ("noise", "sigma_rate_radps"),
}
TABLE_FLAG_HELP = {
    "wind_ned": "constant wind N E D in m/s (wind.constant_ned)",
    "turbulence_scale": "add Dryden turbulence with this sigma scale (wind.dryden.sigma_scale)",
    "noise_position_m": "position noise sigma (noise.sigma_position_m)",
    "noise_velocity_mps": "velocity noise sigma (noise.sigma_velocity_mps)",
    "noise_attitude_rad": "attitude noise sigma (noise.sigma_attitude_rad)",
    "noise_rate_radps": "body rate noise sigma (noise.sigma_rate_radps)",
}


def _opt(default: Any, help_text: str) -> Any:
    """A dataclass field whose help text also documents its command-line flag."""
    return field(default=default, metadata={"help": help_text})


@dataclass(frozen=True)
class SitlConfig:
    """Everything that configures one SITL run (units in the names where not SI)."""

    profile: str = _opt("generic", "autopilot behaviour: generic (actuator setpoints) or px4")
    vehicle: str = _opt(
        "",
        "vehicle name or TOML path of the SITL's own loops and mixer (empty: the plant's own, "
        "'default' or the RotorPy vehicle's file)",
    )
    physics: str = _opt(
        "builtin",
        "plant: builtin (mavquad's physics) or rotorpy (RotorPy's Multirotor, extra '.[rotorpy]'; "
        "its steps are slow: see the README for the rates it sustains)",
    )
    rotorpy_vehicle: str = _opt(
        "hummingbird", f"with --physics rotorpy: one of {', '.join(plants.ROTORPY_VEHICLES)}"
    )
    plant_mass_scale: float = _opt(1.0, "the plant's mass over the vehicle file's (mismatch)")
    plant_inertia_scale: float = _opt(1.0, "the plant's inertia over the vehicle file's")
    start_ned: tuple[float, float, float] = _opt((0.0, 0.0, 0.0), "start position N E D, m")
    start_yaw_deg: float = _opt(0.0, "start heading, deg")
    offboard: str = _opt("udpout:127.0.0.1:14540", "offboard link connection string")
    offboard_source_port: int = _opt(14580, "local UDP port of a udpout offboard link (0: any)")
    gcs: str = _opt("udpout:127.0.0.1:14550", "ground-station link connection string, or none")
    gcs_source_port: int = _opt(18570, "local UDP port of a udpout gcs link (0: any)")
    lockstep: bool = _opt(False, "advance time only on setpoints echoing the tick (PROTOCOL.md)")
    rate_hz: float = _opt(100.0, "lockstep tick rate (control period 1/rate_hz)")
    lockstep_timeout_s: float = _opt(1.0, "wall time without an echo before time runs anyway")
    speed_factor: float = _opt(1.0, "simulated seconds per wall second (real-time mode)")
    physics_rate_hz: float = _opt(1000.0, "physics integration rate")
    autopilot_rate_hz: float = _opt(250.0, "rate of the SITL's own attitude and rate loops")
    position_loop_rate_hz: float = _opt(50.0, "rate of its own hold/land/takeoff position loop")
    attitude_rate_hz: float = _opt(100.0, "ATTITUDE and ATTITUDE_QUATERNION rate")
    position_rate_hz: float = _opt(50.0, "LOCAL_POSITION_NED rate")
    global_position_rate_hz: float = _opt(10.0, "GLOBAL_POSITION_INT rate")
    failsafe_timeout_s: float = _opt(1.0, "setpoint stream loss before failsafe (COM_OF_LOSS_T)")
    hold_before_land_s: float = _opt(5.0, "failsafe hold time before landing")
    land_speed_mps: float = _opt(0.7, "descent speed of the SITL's own landing")
    land_detect_s: float = _opt(1.0, "time on the ground before a landing disarms")
    takeoff_altitude_m: float = _opt(2.5, "MAV_CMD_NAV_TAKEOFF altitude when param7 is NaN")
    disarm_preflight_s: float = _opt(10.0, "auto-disarm when armed idle on the ground this long")
    ready_delay_s: float = _opt(0.0, "simulated s before arming is allowed (PX4 SITL: ~26-33)")
    home_lat_deg: float = _opt(47.397742, "latitude of the NED origin")
    home_lon_deg: float = _opt(8.545594, "longitude of the NED origin")
    home_alt_m: float = _opt(488.0, "altitude (AMSL) of the NED origin")
    seed: int = _opt(0, "seed of sensor noise and turbulence unless their tables set one")
    tlog_dir: str = _opt("", "write offboard.tlog and gcs.tlog into this folder")
    log_level: str = _opt("info", "stderr log level: debug, info, warning, error")
    summary_period_s: float = _opt(10.0, "period of the counters summary log line")
    stats_file: str = _opt("", "write state and counters as JSON here every second and at exit")
    signing_key: str = _opt("", "MAVLink 2 signing key file (32 bytes or 64 hex digits, mode 600)")
    allow_setup_signing: bool = _opt(False, "accept a signed SETUP_SIGNING that changes the key")
    # faults of an autopilot that will not land, for the hand-back's tests
    refuse_land: bool = _opt(False, "fault: answer every commanded LAND with DENIED")
    ignore_land: bool = _opt(False, "fault: never answer (nor act on) a commanded LAND")
    never_disarm: bool = _opt(False, "fault: a landing never disarms by itself")
    land_undetected: bool = _opt(
        False,
        "fault: once flown, its land detector never fires: no landing disarms, it never says "
        "it is on the ground while armed, and it refuses a disarm not forced (ArduPilot after "
        "a hard landing)",
    )
    # a link that loses the first TIMESYNC answers, or an autopilot that never answers (inf)
    timesync_from_s: float = _opt(
        0.0, "fault: answer no TIMESYNC before this many s of the vehicle's time (inf: never)"
    )
    wind: dict = field(default_factory=dict, metadata={"table": True})
    noise: dict = field(default_factory=dict, metadata={"table": True})

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {PROFILES}, got {self.profile!r}")
        if self.physics not in plants.PHYSICS:
            raise ValueError(f"physics must be one of {plants.PHYSICS}, got {self.physics!r}")
        if self.rotorpy_vehicle not in plants.ROTORPY_VEHICLES:
            names, got = tuple(plants.ROTORPY_VEHICLES), self.rotorpy_vehicle
            raise ValueError(f"rotorpy_vehicle must be one of {names}, got {got!r}")
        if self.log_level not in LOG_LEVELS:
            raise ValueError(f"log_level must be one of {LOG_LEVELS}, got {self.log_level!r}")
        for name in (
            "rate_hz",
            "lockstep_timeout_s",
            "speed_factor",
            "physics_rate_hz",
            "autopilot_rate_hz",
            "position_loop_rate_hz",
            "failsafe_timeout_s",
            "land_speed_mps",
            "land_detect_s",
            "takeoff_altitude_m",
            "disarm_preflight_s",
            "summary_period_s",
            "plant_mass_scale",
            "plant_inertia_scale",
        ):
            _check(name, getattr(self, name), lambda v: v > 0, "> 0")
        for name in ("attitude_rate_hz", "position_rate_hz", "global_position_rate_hz"):
            _check(name, getattr(self, name), lambda v: v >= 0, ">= 0 (0 disables)")
        for name in ("hold_before_land_s", "ready_delay_s"):
            _check(name, getattr(self, name), lambda v: v >= 0, ">= 0")
        if isinstance(self.timesync_from_s, bool) or not self.timesync_from_s >= 0:
            got = self.timesync_from_s
            raise ValueError(f"timesync_from_s must be >= 0 (inf: never), got {got!r}")
        _check("start_yaw_deg", self.start_yaw_deg, lambda v: True, "finite")
        _check("home_lat_deg", self.home_lat_deg, lambda v: -90 < v < 90, "in (-90, 90)")
        _check("home_lon_deg", self.home_lon_deg, lambda v: -180 <= v <= 180, "in [-180, 180]")
        _check("home_alt_m", self.home_alt_m, lambda v: True, "finite")
        if len(self.start_ned) != 3:
            raise ValueError(f"start_ned must be 3 numbers, got {self.start_ned!r}")
        for i, v in enumerate(self.start_ned):
            _check(f"start_ned[{i}]", v, lambda v: True, "finite")
        if self.start_ned[2] > 0:
            down = self.start_ned[2]
            raise ValueError(f"start_ned down must be <= 0 (on or above the ground), got {down}")
        if self.physics_rate_hz < max(self.autopilot_rate_hz, self.rate_hz):
            raise ValueError("physics_rate_hz must be >= autopilot_rate_hz and >= rate_hz")
        if self.autopilot_rate_hz < self.position_loop_rate_hz:
            raise ValueError("autopilot_rate_hz must be >= position_loop_rate_hz")
        if self.allow_setup_signing and not self.signing_key:
            raise ValueError("allow_setup_signing needs signing_key (a key to sign it with)")
        for name in ("offboard_source_port", "gcs_source_port", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        for name in ("offboard_source_port", "gcs_source_port"):
            if getattr(self, name) > 65535:
                raise ValueError(f"{name} must be <= 65535, got {getattr(self, name)}")

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.physics_rate_hz

    @property
    def log_level_number(self) -> int:
        return getattr(logging, self.log_level.upper())


def _check(name: str, value: Any, ok, expected: str) -> None:
    """Raise ValueError unless value is a finite number satisfying ok."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not ok(value):
        raise ValueError(f"{name} must be {expected}, got {value!r}")


def option_fields() -> list:
    """The dataclass fields that are also command-line flags (not the [wind]/[noise] tables)."""
    return [f for f in fields(SitlConfig) if not f.metadata.get("table")]


def read_toml(path: str | Path) -> dict:
    """Parse a config file into a plain dict; raise ValueError with the file name on error."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    except OSError as exc:
        reason = (exc.strerror or str(exc)).lower()
        raise ValueError(f"cannot read config {path}: {reason}") from None


def build_config(file_values: dict, flag_values: dict) -> SitlConfig:
    """SitlConfig from TOML values overridden by the flags that were given."""
    known = {f.name: f for f in fields(SitlConfig)}
    values: dict[str, Any] = {}
    for key, value in file_values.items():
        if key not in known:
            raise ValueError(f"config: unknown key {key!r}")
        is_table = bool(known[key].metadata.get("table"))
        if is_table != isinstance(value, dict):
            kind = "a table" if is_table else "a value, not a table"
            raise ValueError(f"config: {key} must be {kind}")
        values[key] = _coerce(known[key], value) if not is_table else _deep_copy(value)
    for key, value in flag_values.items():
        if key in TABLE_FLAGS:
            _set_path(values, TABLE_FLAGS[key], list(value) if isinstance(value, tuple) else value)
        else:
            values[key] = value
    return SitlConfig(**values)


def _coerce(f, value: Any) -> Any:
    """Accept TOML integers for float fields and arrays for tuple fields."""
    default = f.default
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(default, tuple):
        if not isinstance(value, list):
            raise ValueError(f"config: {f.name} must be an array, got {value!r}")
        return tuple(value)
    if type(value) is not type(default) and not (
        isinstance(default, float) and isinstance(value, float)
    ):
        raise ValueError(f"config: {f.name} must be {type(default).__name__}, got {value!r}")
    return value


def _deep_copy(table: dict) -> dict:
    return {k: _deep_copy(v) if isinstance(v, dict) else v for k, v in table.items()}


def _set_path(values: dict, path: tuple[str, ...], value: Any) -> None:
    node = values
    for key in path[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ValueError(f"config: {'.'.join(path)} conflicts with a non-table value")
    node[path[-1]] = value
