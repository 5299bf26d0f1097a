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

if TYPE_CHECKING:
    from sitl.config import SitlConfig
    from sitl.plants.rotorpy_plant import RotorPyPlant

PHYSICS = ("builtin", "rotorpy")
# RotorPy's vehicles (rotorpy/vehicles/<name>_params.py) -> the mavquad vehicle file derived
# from each, which the SITL's own loops and the controller fly it with
ROTORPY_VEHICLES = {
    "hummingbird": "rotorpy_hummingbird",
    "px4_sihsim_quadx": "rotorpy_px4_sihsim_quadx",
    "crazyflie": "crazyflie",
}
ROTORPY_MISSING = "--physics rotorpy needs the rotorpy package: pip install -e '.[rotorpy]'"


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
    try:
        from sitl.plants.rotorpy_plant import RotorPyPlant
    except ImportError as exc:
        raise ValueError(f"{ROTORPY_MISSING} ({exc})") from None
    plant = RotorPyPlant(
        config.rotorpy_vehicle, vehicle, wind, config.physics_dt_s, state, mass_scale, inertia_scale
    )
    log = logging.getLogger("sitl")
    log.info("plant: RotorPy %s; the vehicle file %s differs from it in:", plant.name, vehicle.name)
    for line in plant.differences():
        log.info("  %s", line)
    return plant
