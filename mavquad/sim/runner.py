"""The in-process closed loop: the plant and its sensors driving the one control tick.

The tick (`mavquad.tick.ControlTick`: estimate, reference window, controller, guard) is the
object `mavquad fly` runs; here its measurements and time come from the simulated plant.  Each
control period: measure the plant, run the tick, command the rotors, and let the physics run for
one control period at its own step.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from mavquad.analysis.flightlog import LOG_COLUMNS
from mavquad.control.common import Controller
from mavquad.control.config import ControllerConfig
from mavquad.core.vehicle import Vehicle
from mavquad.sim.physics import Plant
from mavquad.tick import build_tick, log_row


@dataclass
class FlightResult:
    """A flight's time series (see LOG_COLUMNS), its wall-clock cost, the CPU time of each
    tick (not the plant's; ms, the host's stalls not counted), and the guard's trip."""

    log: dict[str, np.ndarray]
    wall_s: float
    tick_cpu_ms: np.ndarray
    trip: str | None = None  # the guard's first reason; the log ends at that tick


def fly(
    vehicle: Vehicle,
    plant: Plant,
    config: ControllerConfig,
    trajectory,
    duration_s: float,
    sensors=None,
    measurement_delay_ticks: int = 0,
    compensate_delay: bool = True,
    controller: Controller | None = None,
) -> FlightResult:
    """Fly `trajectory` for duration_s against `plant` with the tick of `config` (its
    controller, or `controller`; guarded unless config.guard is None); returns the log.

    measurement_delay_ticks: telemetry reaches the controller that many periods late; with
    compensate_delay the estimate is predicted forward over it (`DelayCompensator`).  With a
    guard the flight stops at its first trip.
    """
    dt_s = config.dt_s
    ticks = int(round(duration_s / dt_s))
    tick = build_tick(
        vehicle,
        trajectory,
        config,
        plant.state,
        span_s=ticks * dt_s,
        initial_wrench=plant.wrench(),
        controller=controller,
    )
    tick.plan.start_tick = 0
    rows = np.zeros((ticks, len(LOG_COLUMNS)))
    tick_cpu_ms = np.zeros(ticks)
    thrust_max = vehicle.motor_thrust_max_n
    in_flight = deque()  # measurements on their way to the controller
    assumed_delay = measurement_delay_ticks if compensate_delay else 0
    trip = None
    started = time.perf_counter()
    for k in range(ticks):
        truth = plant.state
        in_flight.append(truth if sensors is None else sensors.measure(truth))
        measurement = in_flight.popleft() if len(in_flight) > measurement_delay_ticks else None
        cpu_s = time.thread_time()
        result = tick(measurement, k - assumed_delay, k)
        tick_cpu_ms[k] = 1e3 * (time.thread_time() - cpu_s)
        out = result.output
        if out is None:
            trip, rows, tick_cpu_ms = result.trip, rows[:k], tick_cpu_ms[:k]
            break
        plant.command_rotor_thrusts(out.rotor_thrusts_n)
        rows[k] = log_row(k * dt_s, truth, result.ref_state, out, result.force_ned, thrust_max)
        plant.advance(dt_s)
        if result.trip is not None:
            trip, rows, tick_cpu_ms = result.trip, rows[: k + 1], tick_cpu_ms[: k + 1]
            break
    wall_s = time.perf_counter() - started
    log = {name: rows[:, i] for i, name in enumerate(LOG_COLUMNS)}
    return FlightResult(log, wall_s, tick_cpu_ms, trip)
