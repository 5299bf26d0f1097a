"""RotorPy's `Multirotor` as a plant with the interface of `mavquad.sim.physics.Plant`: the
SITL's (`--physics rotorpy`) and an in-process flight's (a campaign's `plant = "rotorpy"`).

RotorPy integrates its own model (rotor lag, ω² thrust and drag torque, parasitic and rotor drag,
induced inflow, translational lift) with its own parameters (rotorpy/vehicles/<name>_params.py),
so the controller's vehicle file is a model of it, not a copy.  Frames: RotorPy's world is
z-up and its body z points along the thrust; we take its world as north-west-up and its body
as front-left-up, so both become MAVLink's NED and FRD by one half turn about x, and RotorPy's
identity attitude is level, heading north.  Its quaternions are scipy's (x, y, z, w), which is
what RotorPy itself reads them with.  RotorPy's own ground is off: the ground contact here is
the built-in plant's rule (rest level on it, never sink below it).
"""

from __future__ import annotations

import copy
import importlib
import importlib.util
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mavquad.core.frames import euler_from_rotation, rotation_body_to_ned, wrap_angle
from mavquad.core.mixer import mixer_matrix
from mavquad.core.vehicle import Vehicle
from mavquad.sim.physics import resting_on_ground

# RotorPy's vehicles (rotorpy/vehicles/<name>_params.py) -> the mavquad vehicle file derived
# from each, which the SITL's own loops and the controller fly it with
ROTORPY_VEHICLES = {
    "hummingbird": "rotorpy_hummingbird",
    "px4_sihsim_quadx": "rotorpy_px4_sihsim_quadx",
    "crazyflie": "crazyflie",
}
# NWU -> NED and FLU -> FRD: a half turn about x, i.e. diag(1, -1, -1); its own inverse
FLIP = np.round(rotation_body_to_ned(math.pi, 0.0, 0.0))
ARM_ANGLE_TOLERANCE_RAD = math.radians(5.0)  # a rotor of the model sits where one of the plant's
ROTORPY_MISSING = "RotorPy's plant needs the rotorpy package: pip install -e '.[rotorpy]'"


def _require_rotorpy() -> None:
    """ValueError naming the extra when rotorpy is not installed (it is imported only when a
    plant is made, so that this module's names are there without it)."""
    if importlib.util.find_spec("rotorpy") is None:
        raise ValueError(ROTORPY_MISSING)


def rotorpy_params(name: str, mass_scale: float = 1.0, inertia_scale: float = 1.0) -> dict:
    """A copy of RotorPy's quad_params for one of its vehicles, mass and inertia scaled."""
    _require_rotorpy()
    try:
        module = importlib.import_module(f"rotorpy.vehicles.{name}_params")
    except ModuleNotFoundError:
        raise ValueError(f"RotorPy has no vehicle {name!r}") from None
    params = copy.deepcopy(module.quad_params)
    params["mass"] *= mass_scale
    for key in ("Ixx", "Iyy", "Izz", "Ixy", "Iyz", "Ixz"):
        params[key] *= inertia_scale
    return params


def rotor_order(vehicle: Vehicle, params: dict) -> tuple[int, ...]:
    """For each rotor of the vehicle file's mixer, the index of RotorPy's rotor that is it.

    A rotor is matched by the angle of its arm in body FRD and by the sign of the yaw torque its
    drag makes: the mixer's spin (+1 pushes +τz FRD) against RotorPy's rotor_directions, whose
    torque is about body z up, so FRD's τz sign is minus it.
    """
    model = [(math.atan2(-col[1], col[2]), np.sign(col[3])) for col in mixer_matrix(vehicle).T]
    plant = []
    for position, direction in zip(
        params["rotor_pos"].values(), params["rotor_directions"], strict=True
    ):
        x, y, _ = FLIP @ np.asarray(position, dtype=float)
        plant.append((math.atan2(y, x), -np.sign(direction)))
    order = []
    for i, (angle, spin) in enumerate(model):
        same = [
            j
            for j, (a, s) in enumerate(plant)
            if abs(wrap_angle(a - angle)) < ARM_ANGLE_TOLERANCE_RAD and s == spin
        ]
        if len(same) != 1:
            raise ValueError(
                f"vehicle {vehicle.name!r} ({vehicle.frame} frame): its rotor {i + 1} at "
                f"{math.degrees(angle):.0f} deg, spin {spin:+.0f}, has no single RotorPy rotor "
                f"at that place with that spin; give a vehicle file of the same layout"
            )
        order.append(same[0])
    return tuple(order)


@dataclass(frozen=True)
class RotorPyBody:
    """Which RotorPy vehicle an in-process flight flies, its mass and inertia scaled."""

    name: str
    mass_scale: float = 1.0
    inertia_scale: float = 1.0

    def plant(self, vehicle: Vehicle, wind, state, ground_z_ned_m: float) -> RotorPyPlant:
        """Its plant at 1 kHz, flown with the vehicle file `vehicle`, started in state."""
        return RotorPyPlant(
            self.name,
            vehicle,
            wind,
            state=state,
            mass_scale=self.mass_scale,
            inertia_scale=self.inertia_scale,
            ground_z_ned_m=ground_z_ned_m,
        )


class RotorPyPlant:
    """One RotorPy multirotor on simulated time; commands are rotor thrusts (N) in mixer order."""

    def __init__(
        self,
        name: str,
        vehicle: Vehicle,
        wind=None,
        physics_dt_s: float = 0.001,
        state=None,
        mass_scale: float = 1.0,
        inertia_scale: float = 1.0,
        ground_z_ned_m: float = 0.0,
    ):
        if physics_dt_s <= 0:
            raise ValueError(f"physics_dt_s must be > 0, got {physics_dt_s}")
        self.name = name
        self.vehicle = vehicle
        self.params = params = rotorpy_params(name, mass_scale, inertia_scale)
        self.order = rotor_order(vehicle, params)
        self.wind = wind
        self.physics_dt_s = physics_dt_s
        self.t_s = 0.0
        self.ground_z_ned_m = ground_z_ned_m
        from rotorpy.vehicles.multirotor import Multirotor

        self.multirotor = Multirotor(params, control_abstraction="cmd_motor_thrusts")
        self._w_min, self._w_max = params["rotor_speed_min"], params["rotor_speed_max"]
        self._k_thrust = params["k_eta"]
        x = [0.0] * 12 if state is None else [float(v) for v in state]
        self.on_ground = x[2] >= ground_z_ned_m
        hover_radps = math.sqrt(self.multirotor.mass * self.multirotor.g / 4 / self._k_thrust)
        speed = self._w_min if self.on_ground else hover_radps
        self._state = {"wind": np.zeros(3), "rotor_speeds": np.full(4, speed)}
        self._set_state(x)
        # as the built-in plant: rotors still on the ground, held at hover speed in the air
        self._control = {"cmd_motor_thrusts": np.full(4, self._k_thrust * speed**2)}

    # --- the Plant interface -------------------------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        """The 12-state vector of `mavquad.core.dynamics`."""
        return np.array(self.x)

    @property
    def rotor_speed_radps(self) -> list[float]:
        return [float(self._state["rotor_speeds"][j]) for j in self.order]

    @property
    def rotor_speed_command_radps(self) -> list[float]:
        thrust = np.maximum(self._control["cmd_motor_thrusts"], 0.0)
        speeds = np.clip(np.sqrt(thrust / self._k_thrust), self._w_min, self._w_max)
        return [float(speeds[j]) for j in self.order]

    def command_rotor_thrusts(self, thrusts_n) -> None:
        """Set each rotor's thrust demand (mixer order); RotorPy saturates the speeds."""
        command = np.zeros(4)
        for i, j in enumerate(self.order):
            command[j] = float(thrusts_n[i])
        self._control = {"cmd_motor_thrusts": command}

    def stop_rotors(self) -> None:
        """Command every rotor to standstill."""
        self._control = {"cmd_motor_thrusts": np.zeros(4)}

    def wrench(self, rotor_speed_radps=None) -> list[float]:
        """Body FRD wrench (T, τx, τy, τz) the rotors make at the given (default: current) speeds,
        from RotorPy's own allocation matrix (thrust and torques about FLU axes)."""
        w = self.rotor_speed_radps if rotor_speed_radps is None else rotor_speed_radps
        forces = np.zeros(4)
        for i, j in enumerate(self.order):
            forces[j] = self._k_thrust * float(w[i]) ** 2
        thrust, *torque_flu = self.multirotor.f_to_TM @ forces
        return [float(thrust), *(float(v) for v in FLIP @ torque_flu)]

    def wind_ned(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0) if self.wind is None else self.wind.velocity_ned(self.t_s)

    def advance(self, duration_s: float) -> None:
        """Integrate forward by duration_s in whole physics steps (rounded to the nearest)."""
        steps = max(1, round(duration_s / self.physics_dt_s))
        for _ in range(steps):
            self._state["wind"] = FLIP @ np.asarray(self.wind_ned(), dtype=float)
            self._state = self.multirotor.step(self._state, self._control, self.physics_dt_s)
            self.t_s += self.physics_dt_s
            self.x = self._mavquad_state()
            self._ground_contact()

    # --- what differs from the vehicle file ----------------------------------------------------

    def differences(self) -> list[str]:
        """One line per parameter in which RotorPy's vehicle and the vehicle file differ."""
        p, v = self.params, self.vehicle
        inertia = (p["Ixx"], p["Iyy"], p["Izz"])
        arm_m = float(np.mean([np.linalg.norm(r) for r in p["rotor_pos"].values()]))
        pairs = [
            ("mass, kg", p["mass"], v.mass_kg),
            ("inertia Jxx Jyy Jzz, kg m^2", inertia, v.inertia_kg_m2),
            ("arm length, m", arm_m, v.arm_length_m),
            ("k_thrust, N/(rad/s)^2", p["k_eta"], v.k_thrust),
            ("k_torque, N m/(rad/s)^2", p["k_m"], v.k_torque),
            (
                "motor speed min max, rad/s",
                (self._w_min, self._w_max),
                (v.motor_speed_min_radps, v.motor_speed_max_radps),
            ),
            ("motor time constant, s", p["tau_m"], v.motor_time_constant_s),
        ]
        lines = [
            f"{what}: RotorPy {_fmt(plant)}, file {_fmt(model)}"
            for what, plant, model in pairs
            if not np.allclose(plant, model, rtol=1e-3, atol=0.0)
        ]
        drag = tuple(p.get(k, 0.0) for k in ("c_Dx", "c_Dy", "c_Dz"))
        lines.append(
            f"drag, N/(m/s)^2: RotorPy per body axis {_fmt(drag)}, file "
            f"{_fmt(v.drag_factor_kg_per_m)} on every axis"
        )
        aero = {k: p.get(k, 0.0) for k in ("k_d", "k_z", "k_h", "k_flap")}
        lines.append(
            "RotorPy only: rotor drag, induced inflow, translational lift, flapping "
            f"({', '.join(f'{k} {_fmt(c)}' for k, c in aero.items())}); gravity 9.81 m/s^2"
        )
        jxx, jyy, jzz = inertia
        if jxx + jyy < jzz or jyy + jzz < jxx or jzz + jxx < jyy:
            lines.append(
                f"RotorPy's inertia {_fmt(inertia)} breaks the triangle inequality "
                "(Jxx + Jyy >= Jzz): no rigid body has it, so no mavquad vehicle file can "
                "hold it; the plant flies it anyway"
            )
        return lines

    # --- frames and ground ---------------------------------------------------------------------

    def _mavquad_state(self) -> list[float]:
        """RotorPy's state (NWU world, FLU body) as the 12-state (NED, ZYX Euler, FRD rates)."""
        s = self._state
        rotation = FLIP @ Rotation.from_quat(s["q"]).as_matrix() @ FLIP
        return [
            *(float(v) for v in FLIP @ s["x"]),
            *euler_from_rotation(rotation),
            *(float(v) for v in FLIP @ s["v"]),
            *(float(v) for v in FLIP @ s["w"]),
        ]

    def _set_state(self, x) -> None:
        """Write a 12-state into RotorPy's state (rotor speeds and wind are kept)."""
        self.x = list(x)
        rotation = FLIP @ rotation_body_to_ned(x[3], x[4], x[5]) @ FLIP
        self._state |= {
            "x": FLIP @ np.array(x[0:3]),
            "v": FLIP @ np.array(x[6:9]),
            "q": Rotation.from_matrix(rotation).as_quat(),
            "w": FLIP @ np.array(x[9:12]),
        }

    def _ground_contact(self) -> None:
        rested = resting_on_ground(self.x, self.ground_z_ned_m)
        self.on_ground = rested is not None
        if rested is not None:
            self._set_state(rested)


def _fmt(value) -> str:
    return " ".join(f"{v:.4g}" for v in np.atleast_1d(value))
