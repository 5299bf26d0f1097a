"""The in-process closed loop: plant, sensors, estimator, controller and reference, one file.

This is the one place `mavquad` composes `sitl` on purpose (for experiments without sockets).
Each control tick: measure the plant, estimate, look up the reference preview, solve, command
the rotors, and let the physics run for one control period at its own step.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from mavquad.analysis.flightlog import LOG_COLUMNS
from mavquad.core.vehicle import Vehicle
from mavquad.estimation.delay import DelayCompensator
from mavquad.planning.flatness import flat_reference
from mavquad.sim.physics import Plant


@dataclass
class FlightResult:
    """A flight's time series (see LOG_COLUMNS) and its wall-clock cost."""

    log: dict[str, np.ndarray]
    wall_s: float


def fly(
    vehicle: Vehicle,
    plant: Plant,
    controller,
    estimator,
    trajectory,
    duration_s: float,
    control_dt_s: float = 0.01,
    sensors=None,
    yaw_return_s: float | None = 2.0,
    measurement_delay_ticks: int = 0,
    compensate_delay: bool = True,
) -> FlightResult:
    """Fly `trajectory` for duration_s with `controller` against `plant`; returns the log.

    measurement_delay_ticks: telemetry reaches the controller that many periods late; with
    compensate_delay the estimate is predicted forward over it (`DelayCompensator`).
    """
    ticks = int(round(duration_s / control_dt_s))
    horizon = getattr(controller, "horizon", 0)
    t_grid = np.arange(ticks + horizon + 1) * control_dt_s
    reference = flat_reference(vehicle, trajectory, t_grid, yaw_return_s)
    rows = np.zeros((ticks, len(LOG_COLUMNS)))
    thrust_max = vehicle.motor_thrust_max_n
    in_flight = deque()  # measurements on their way to the controller
    compensator = DelayCompensator(estimator, 0, plant.wrench())
    assumed_delay = measurement_delay_ticks if compensate_delay else 0
    started = time.perf_counter()
    for k in range(ticks):
        truth = plant.state
        in_flight.append(truth if sensors is None else sensors.measure(truth))
        measurement = in_flight.popleft() if len(in_flight) > measurement_delay_ticks else None
        x_hat, force_hat = compensator.update(measurement, k - assumed_delay, k)
        ref_state, ref_wrench, ref_rate = reference.window(k, horizon + 1, force_hat)
        out = controller.command(x_hat, ref_state, ref_wrench, ref_rate)
        plant.command_rotor_thrusts(out.rotor_thrusts_n)
        compensator.sent(k, out.wrench)
        rows[k] = (
            k * control_dt_s,
            *truth,
            *ref_state[0, :3],
            ref_state[0, 5],
            *(out.rotor_thrusts_n / thrust_max),
            *out.wrench,
            *force_hat,
            out.solve_ms,
            out.fallback,
            out.saturated,
        )
        plant.advance(control_dt_s)
    wall_s = time.perf_counter() - started
    return FlightResult({name: rows[:, i] for i, name in enumerate(LOG_COLUMNS)}, wall_s)
