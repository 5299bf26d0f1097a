"""Vehicle parameters: loaded from TOML files shipped in the package, validated once."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

GRAVITY_MPS2 = 9.80665
AIR_DENSITY_KGPM3 = 1.225
FRAMES = ("plus", "x")


class VehicleError(ValueError):
    """A vehicle file that is missing, unreadable or physically impossible."""


@dataclass(frozen=True)
class Vehicle:
    """Physical parameters of a quadcopter (SI units, body FRD axes)."""

    name: str
    frame: str
    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    arm_length_m: float
    k_thrust: float
    k_torque: float
    motor_speed_min_radps: float
    motor_speed_max_radps: float
    motor_time_constant_s: float
    drag_coefficient: float
    drag_area_m2: float
    # how long after a body-rate setpoint is sent the autopilot's closed rate loop flies it (s;
    # the rates output asks that far ahead); None: one control period plus the motor lag, as a
    # rate loop that answers at once through these motors does. Optional in a file.
    rate_loop_delay_s: float | None = None

    @property
    def motor_thrust_max_n(self) -> float:
        """Thrust of one rotor at full speed."""
        return self.k_thrust * self.motor_speed_max_radps**2

    @property
    def motor_thrust_min_n(self) -> float:
        """Thrust of one rotor at idle speed."""
        return self.k_thrust * self.motor_speed_min_radps**2

    @property
    def weight_n(self) -> float:
        return self.mass_kg * GRAVITY_MPS2

    @property
    def thrust_to_weight(self) -> float:
        return 4.0 * self.motor_thrust_max_n / self.weight_n

    @property
    def drag_factor_kg_per_m(self) -> float:
        """½ ρ C_d A: drag force = drag_factor · |v_air| · v_air."""
        return 0.5 * AIR_DENSITY_KGPM3 * self.drag_coefficient * self.drag_area_m2

    def scaled(self, mass_scale: float = 1.0, inertia_scale: float = 1.0) -> Vehicle:
        """A copy with mass and inertia scaled: a plant that differs from the model on purpose."""
        return replace(
            self,
            name=f"{self.name} (mass x{mass_scale:g}, inertia x{inertia_scale:g})",
            mass_kg=self.mass_kg * mass_scale,
            inertia_kg_m2=tuple(j * inertia_scale for j in self.inertia_kg_m2),
        )


_POSITIVE = (
    "mass_kg",
    "arm_length_m",
    "k_thrust",
    "k_torque",
    "motor_speed_max_radps",
    "motor_time_constant_s",
)
_NON_NEGATIVE = ("motor_speed_min_radps", "drag_coefficient", "drag_area_m2")
_OPTIONAL = {"rate_loop_delay_s": 1.0}  # optional positive fields, each below its bound


def vehicle_from_mapping(data: dict, source: str = "<mapping>") -> Vehicle:
    """Validate a parsed vehicle table and build a Vehicle; raises VehicleError naming the field."""
    fields = {f for f in Vehicle.__dataclass_fields__}
    missing = sorted(fields - data.keys() - _OPTIONAL.keys())
    if missing:
        raise VehicleError(f"{source}: missing field(s): {', '.join(missing)}")
    unknown = sorted(data.keys() - fields)
    if unknown:
        raise VehicleError(f"{source}: unknown field(s): {', '.join(unknown)}")
    if data["frame"] not in FRAMES:
        raise VehicleError(f"{source}: frame must be one of {FRAMES}, got {data['frame']!r}")
    values = {}
    for key in _POSITIVE + _NON_NEGATIVE:
        value = data[key]
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise VehicleError(f"{source}: {key} must be a finite number, got {value!r}")
        if key in _POSITIVE and value <= 0:
            raise VehicleError(f"{source}: {key} must be > 0, got {value!r}")
        if value < 0:
            raise VehicleError(f"{source}: {key} must be >= 0, got {value!r}")
        values[key] = float(value)
    for key, bound in _OPTIONAL.items():
        value = data.get(key)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < bound:
            raise VehicleError(f"{source}: {key} must be a number in (0, {bound:g}), got {value!r}")
        values[key] = float(value)
    inertia = data["inertia_kg_m2"]
    if (
        not isinstance(inertia, list)
        or len(inertia) != 3
        or not all(isinstance(j, int | float) and math.isfinite(j) and j > 0 for j in inertia)
    ):
        raise VehicleError(f"{source}: inertia_kg_m2 must be 3 positive numbers, got {inertia!r}")
    jxx, jyy, jzz = (float(j) for j in inertia)
    if jxx + jyy < jzz or jyy + jzz < jxx or jzz + jxx < jyy:
        raise VehicleError(f"{source}: inertia_kg_m2 {inertia} violates the triangle inequality")
    if values["motor_speed_min_radps"] >= values["motor_speed_max_radps"]:
        raise VehicleError(f"{source}: motor_speed_min_radps must be below motor_speed_max_radps")
    vehicle = Vehicle(
        name=str(data["name"]), frame=data["frame"], inertia_kg_m2=(jxx, jyy, jzz), **values
    )
    if vehicle.thrust_to_weight <= 1.0:
        raise VehicleError(
            f"{source}: thrust-to-weight {vehicle.thrust_to_weight:.2f} <= 1: it cannot hover"
        )
    return vehicle


def builtin_vehicles() -> list[str]:
    """Names of the vehicle files shipped in the package."""
    folder = resources.files("mavquad.core") / "vehicles"
    return sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )


def load_vehicle(name_or_path: str | Path = "default") -> Vehicle:
    """Load a shipped vehicle by name or a TOML file by path."""
    text_source = str(name_or_path)
    if text_source in builtin_vehicles():
        resource = resources.files("mavquad.core") / "vehicles" / f"{text_source}.toml"
        text = resource.read_text()
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise VehicleError(
                f"unknown vehicle {text_source!r}: not a file and not one of {builtin_vehicles()}"
            )
        text = path.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise VehicleError(f"{text_source}: invalid TOML: {exc}") from None
    return vehicle_from_mapping(data, text_source)


FLOWN_VEHICLE = "vehicle.toml"  # in a `mavquad fly --log` folder: the vehicle file flown


def vehicle_toml(vehicle: Vehicle, comments: list[str]) -> str:
    """A vehicle file (the format of mavquad/core/vehicles) with comment lines on top."""
    lines = [f"# {line}" if line else "#" for line in comments]
    for key in Vehicle.__dataclass_fields__:
        value = getattr(vehicle, key)
        if value is None:  # an optional field not given
            continue
        if isinstance(value, str):
            text = f'"{value}"'
        elif isinstance(value, tuple):
            text = "[" + ", ".join(repr(float(v)) for v in value) + "]"
        else:
            text = repr(float(value))  # the shortest text that reads back the same number
        lines.append(f"{key} = {text}")
    text = "\n".join(lines) + "\n"
    vehicle_from_mapping(tomllib.loads(text), "written vehicle")  # it must load back
    return text
