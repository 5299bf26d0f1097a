"""The plant: rigid body, rotors with first-order lag and saturation, drag, wind and ground.

Integrated with classical RK4 at a fixed physics step (1 kHz by default), independent of how
often the controller commands it.  The rigid-body equations are
`mavquad.core.dynamics.derivative` (the same ones the controller linearizes); this module adds
what the controller does not model exactly: rotor speed dynamics, ω² thrust and drag torque,
quadratic air drag on airspeed, wind and ground contact.  The rotor speeds' first-order lag
toward a command held over the step is solved exactly (it is linear), so RK4 integrates the
rigid body alone, under the rotors' wrench at the start, middle and end of the step."""

from __future__ import annotations

import math

import numpy as np

from mavquad.core.dynamics import NX, derivative, rk4_step
from mavquad.core.mixer import mixer_matrix
from mavquad.core.vehicle import Vehicle


class Plant:
    """One simulated quadcopter; commands are rotor thrusts (N), the clock is simulated time."""

    def __init__(
        self,
        vehicle: Vehicle,
        wind=None,
        physics_dt_s: float = 0.001,
        state=None,
        ground_z_ned_m: float = 0.0,
    ):
        if physics_dt_s <= 0:
            raise ValueError(f"physics_dt_s must be > 0, got {physics_dt_s}")
        # the share of a rotor's speed error left halfway through a step and at its end
        tau_m = vehicle.motor_time_constant_s
        self._lag_left = (math.exp(-0.5 * physics_dt_s / tau_m), math.exp(-physics_dt_s / tau_m))
        self.vehicle = vehicle
        self.wind = wind
        self.physics_dt_s = physics_dt_s
        self.t_s = 0.0
        self.ground_z_ned_m = ground_z_ned_m
        self.x = [0.0] * NX if state is None else [float(v) for v in state]
        self._mass = vehicle.mass_kg
        self._inertia = vehicle.inertia_kg_m2
        self._drag = vehicle.drag_factor_kg_per_m
        self._k_thrust = vehicle.k_thrust
        self._w_min = vehicle.motor_speed_min_radps
        self._w_max = vehicle.motor_speed_max_radps
        self._mix = tuple(tuple(float(v) for v in row) for row in mixer_matrix(vehicle))
        hover = math.sqrt(vehicle.weight_n / 4.0 / vehicle.k_thrust)
        on_ground = self.x[2] >= ground_z_ned_m
        self.rotor_speed_radps = [self._w_min if on_ground else hover] * 4
        self.rotor_speed_command_radps = list(self.rotor_speed_radps)
        self.on_ground = on_ground

    @property
    def state(self) -> np.ndarray:
        """The 12-state vector of `mavquad.core.dynamics`."""
        return np.array(self.x)

    def command_rotor_thrusts(self, thrusts_n) -> None:
        """Set each rotor's thrust demand; speeds saturate at the motor limits."""
        k, lo, hi = self._k_thrust, self._w_min, self._w_max
        self.rotor_speed_command_radps = [
            min(hi, max(lo, math.sqrt(max(0.0, float(f)) / k))) for f in thrusts_n
        ]

    def stop_rotors(self) -> None:
        """Command every rotor to standstill: disarmed, below the idle speed of armed motors."""
        self.rotor_speed_command_radps = [0.0] * 4

    def wrench(self, rotor_speed_radps=None) -> list[float]:
        """Body wrench (T, τx, τy, τz) the rotors make at the given (default: current) speeds."""
        w0, w1, w2, w3 = self.rotor_speed_radps if rotor_speed_radps is None else rotor_speed_radps
        k = self._k_thrust
        f0, f1, f2, f3 = k * w0 * w0, k * w1 * w1, k * w2 * w2, k * w3 * w3
        return [r0 * f0 + r1 * f1 + r2 * f2 + r3 * f3 for r0, r1, r2, r3 in self._mix]

    def wind_ned(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0) if self.wind is None else self.wind.velocity_ned(self.t_s)

    def advance(self, duration_s: float) -> None:
        """Integrate forward by duration_s in whole physics steps (rounded to the nearest)."""
        steps = max(1, round(duration_s / self.physics_dt_s))
        for _ in range(steps):
            self._step()

    def _step(self) -> None:
        """One physics step: the rotors' exact lag, RK4 on the rigid body under their wrench
        (at the step's start, middle and end) and quadratic drag on its airspeed."""
        wind_x, wind_y, wind_z = self.wind_ned()
        start, command = self.rotor_speed_radps, self.rotor_speed_command_radps
        left_half, left_end = self._lag_left
        half = [c + (w - c) * left_half for w, c in zip(start, command, strict=True)]
        end = [c + (w - c) * left_end for w, c in zip(start, command, strict=True)]
        wrenches = {0.0: self.wrench(start), 0.5: self.wrench(half), 1.0: self.wrench(end)}
        drag, mass, inertia = self._drag, self._mass, self._inertia

        def rates(x, share):
            air_x, air_y, air_z = x[6] - wind_x, x[7] - wind_y, x[8] - wind_z
            c = -drag * math.sqrt(air_x * air_x + air_y * air_y + air_z * air_z)
            return derivative(x, wrenches[share], (c * air_x, c * air_y, c * air_z), mass, inertia)

        self.x = rk4_step(rates, self.x, self.physics_dt_s)
        self.rotor_speed_radps = end
        self.t_s += self.physics_dt_s
        self._ground_contact()

    def _ground_contact(self) -> None:
        rested = resting_on_ground(self.x, self.ground_z_ned_m)
        self.on_ground = rested is not None
        if rested is not None:
            self.x = rested


def resting_on_ground(x, ground_z_ned_m: float) -> list | None:
    """The 12-state x as the ground leaves it: level at ground height, not sinking, with no
    horizontal motion or rotation (only yaw and a climb are kept); None when x is in the air
    (above the ground, or on it and climbing). Every plant of the SITL uses this one rule."""
    if x[2] < ground_z_ned_m or (x[2] == ground_z_ned_m and x[8] < 0.0):
        return None
    return [x[0], x[1], ground_z_ned_m, 0.0, 0.0, x[5], 0.0, 0.0, min(0.0, x[8]), 0.0, 0.0, 0.0]
