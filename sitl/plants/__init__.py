"""The SITL's plant backends: mavquad's built-in physics (the default) or RotorPy's Multirotor.

Both take rotor thrusts in the mixer order of the SITL's vehicle file, report the 12-state of
`mavquad.core.dynamics` and hold the vehicle on the ground, so the server, the profiles and
lockstep never know which one runs.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from mavquad.core.vehicle import Vehicle
from mavquad.sim.physics import Plant
from mavquad.sim.rotorpy_plant import ROTORPY_VEHICLES, RotorPyPlant, rotorpy_params

if TYPE_CHECKING:
    from sitl.config import SitlConfig

PHYSICS = ("builtin", "rotorpy")
MISMATCH_RTOL = 0.05  # mass or inertia further than this from RotorPy's: another vehicle


def vehicle_file(config: SitlConfig) -> str:
    """The vehicle file of the SITL's own loops: the one given, else the plant's own."""
    if config.vehicle:
        return config.vehicle
    return ROTORPY_VEHICLES[config.rotorpy_vehicle] if config.physics == "rotorpy" else "default"


def build_plant(config: SitlConfig, vehicle: Vehicle, wind, state) -> Plant | RotorPyPlant:
    """The configured backend, started in state, its mass and inertia scaled as configured."""
    mass_scale, inertia_scale = config.plant_mass_scale, config.plant_inertia_scale
    if config.physics == "builtin":
        scaled = (mass_scale, inertia_scale) != (1.0, 1.0)
        body = vehicle.scaled(mass_scale, inertia_scale) if scaled else vehicle
        return Plant(body, wind, config.physics_dt_s, state)
    log = logging.getLogger("sitl")
    disagreement = rotorpy_disagreement(
        config.rotorpy_vehicle, vehicle, rotorpy_params(config.rotorpy_vehicle)
    )
    if disagreement:
        log.warning("%s", disagreement)
    plant = RotorPyPlant(
        config.rotorpy_vehicle, vehicle, wind, config.physics_dt_s, state, mass_scale, inertia_scale
    )
    log.info("plant: RotorPy %s; the vehicle file %s differs from it in:", plant.name, vehicle.name)
    for line in plant.differences():
        log.info("  %s", line)
    return plant


def rotorpy_disagreement(name: str, vehicle: Vehicle, params: dict) -> str | None:
    """One line when the vehicle file and RotorPy's vehicle `name` (its unscaled params) are
    not the same vehicle, None when they are; ValueError when the file is the one derived from
    another RotorPy vehicle (`--vehicle crazyflie` with the default hummingbird plant: the
    controller would fly a 30 g model of a 500 g vehicle, which nobody means).

    The same vehicle: mass and each moment of inertia within MISMATCH_RTOL.  A deliberate
    mismatch (--plant-mass-scale, --plant-inertia-scale) is not compared: it scales the plant
    the user picked, which is what the comparison is against.
    """
    derived = {file: plant for plant, file in ROTORPY_VEHICLES.items()}
    if vehicle.name in derived and derived[vehicle.name] != name:
        raise ValueError(
            f"--vehicle {vehicle.name} is RotorPy's {derived[vehicle.name]}, but the plant is "
            f"RotorPy's {name} (--rotorpy-vehicle, default hummingbird): pass "
            f"--rotorpy-vehicle {derived[vehicle.name]}, or --vehicle {ROTORPY_VEHICLES[name]}"
        )
    if vehicle.name == ROTORPY_VEHICLES[name]:  # its own file (the crazyflie's is measured:
        return None  # RotorPy's inertia breaks the triangle inequality, rotorpy_plant says)
    plant_inertia = (params["Ixx"], params["Iyy"], params["Izz"])
    inertias = zip(plant_inertia, vehicle.inertia_kg_m2, strict=True)
    pairs = [(params["mass"], vehicle.mass_kg), *inertias]
    if all(abs(model - plant) <= MISMATCH_RTOL * abs(plant) for plant, model in pairs):
        return None
    return (
        f"the vehicle file {vehicle.name!r} is not RotorPy's {name}: mass {vehicle.mass_kg:.4g} "
        f"kg (RotorPy {params['mass']:.4g}), inertia "
        f"{' '.join(f'{j:.3g}' for j in vehicle.inertia_kg_m2)} kg m^2 (RotorPy "
        f"{' '.join(f'{j:.3g}' for j in plant_inertia)}); its own file is --vehicle "
        f"{ROTORPY_VEHICLES[name]}"
    )
