"""One control tick, the same object for the in-process runner and for `mavquad fly`, built in
one place from the settings (`build_tick`).

estimate -> reference window -> controller (in the reference's heading frame) -> guard.  Where
measurements and time come from is the caller's: `mavquad.sim.runner` on simulated time,
`mavquad.offboard.loop` on MAVLink samples.  Ticks count control periods on the caller's clock;
a measurement is placed at the tick it was taken at, and the command acts uplink_ticks later
(`mavquad.estimation.delay.DelayCompensator`).

Heading invariance: the controllers' hover model is linearized at yaw 0, so the estimate and the
reference window are turned into the heading frame of the reference's first sample before the
controller sees them (`mavquad.core.frames.to_heading_frame`), and the predicted state back.  One
QP, built once, then serves any heading and a reference whose yaw turns.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np

from mavquad.control.common import Controller, ControlOutput
from mavquad.control.config import ControllerConfig
from mavquad.core.dynamics import hover_wrench
from mavquad.core.frames import from_heading_frame, to_heading_frame
from mavquad.core.vehicle import Vehicle
from mavquad.estimation.delay import DelayCompensator
from mavquad.guard import Guard
from mavquad.planning.flatness import Reference, flat_reference

TICK_STAGES = ("estimate", "reference", "control", "guard")


@dataclass
class Plan:
    """A trajectory, its flat reference on the tick grid, and the tick its clock starts at."""

    trajectory: object
    reference: Reference
    start_tick: int | None = None  # None: not started, hold the first sample
    # where the vehicle's estimator has moved the world since the plan was made (its resets
    # and jumps): the plan moves with it, so that the vehicle itself does not
    offset_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def index(self, k: int) -> int:
        """The reference sample of tick k."""
        return 0 if self.start_tick is None else max(0, k - self.start_tick)

    def state_at(self, k: int) -> np.ndarray:
        """The reference state (12,) of tick k."""
        state = self.reference.state_at(self.index(k)).copy()
        state[:3] += self.offset_ned
        return state

    def window(self, k: int, offsets_ticks: np.ndarray, force_ned):
        """The reference window (state, wrench, wrench rate) at ticks k + offsets_ticks."""
        state, wrench, rate = self.reference.window(self.index(k), offsets_ticks, force_ned)
        if np.any(self.offset_ned):
            state = state.copy()
            state[:, :3] += self.offset_ned
        return state, wrench, rate


@dataclass
class TickResult:
    """What one tick decided: the command, the estimate and reference it answered, the guard."""

    output: ControlOutput | None  # None when the estimate was not fit to control on
    state: np.ndarray  # the estimate at the tick the command acts at (model state, NED)
    force_ned: np.ndarray  # the external-force estimate
    ref_state: np.ndarray  # the reference (12,) at that tick
    trip: str | None  # why the guard tripped on this tick, or None
    # wall time of each stage (TICK_STAGES), ms; NaN on a tick that stopped at the estimate
    stages_ms: tuple[float, ...] = (math.nan,) * 4


def command_in_heading_frame(controller, state, ref_state, ref_wrench, ref_wrench_rate):
    """controller.command with state and reference in the heading frame of ref_state[0]."""
    heading = float(ref_state[0, 5])
    out = controller.command(
        to_heading_frame(state, heading),
        to_heading_frame(ref_state, heading),
        ref_wrench,
        ref_wrench_rate,
    )
    if out.predicted_state is not None:
        out.predicted_state = from_heading_frame(out.predicted_state, heading)
    return out


def log_row(t_s: float, state, ref_state, output: ControlOutput, force_ned, thrust_max_n: float):
    """One row of `mavquad.analysis.flightlog.LOG_COLUMNS`: the state flown, the reference it
    answered, the command and its solve, the force estimate."""
    return (
        t_s,
        *state,
        *ref_state[:3],
        ref_state[5],
        *(output.rotor_thrusts_n / thrust_max_n),
        *output.wrench,
        *force_ned,
        output.solve_ms,
        output.fallback,
        output.saturated,
    )


class ControlTick:
    """estimate -> reference window -> controller -> guard, for one tick at a time."""

    def __init__(
        self,
        vehicle: Vehicle,
        config: ControllerConfig,
        controller: Controller,
        estimator: DelayCompensator,
        guard: Guard | None,
    ):
        self.vehicle, self.config = vehicle, config
        self.controller, self.estimator, self.guard = controller, estimator, guard
        self.preview_ticks = controller.preview_ticks  # the ticks ahead the reference is read
        self.plan: Plan | None = None

    def plan_for(self, trajectory, span_s: float | None = None) -> Plan:
        """trajectory's flat reference on the tick grid over span_s (None: the trajectory's
        duration), and far enough past it for the controller's window on its last tick."""
        dt_s = self.config.dt_s
        span_s = trajectory.duration_s if span_s is None else span_s
        ticks = math.ceil(span_s / dt_s - 1e-9) + self.controller.horizon + 1
        grid = np.arange(ticks) * dt_s
        reference = flat_reference(self.vehicle, trajectory, grid, self.config.yaw_return_s)
        return Plan(trajectory, reference)

    def __call__(
        self, measurement, measured_tick: int, now_tick: int, uplink_ticks: int = 0
    ) -> TickResult:
        """The command for now_tick, after a measurement of measured_tick (None: none new)."""
        started = time.perf_counter()
        state, force = self.estimator.update(measurement, measured_tick, now_tick, uplink_ticks)
        acting = now_tick + uplink_ticks
        guard = self.guard
        if guard is not None:
            filtered = self.estimator.estimator
            jump_m = filtered.position_innovation_m if measurement is not None else 0.0
            if trip := guard.check_estimate(state, force, jump_m):
                return TickResult(None, state, force, self.plan.state_at(acting), trip)
        estimated = time.perf_counter()
        ref_state, ref_wrench, ref_rate = self.plan.window(acting, self.preview_ticks, force)
        looked_up = time.perf_counter()
        out = command_in_heading_frame(self.controller, state, ref_state, ref_wrench, ref_rate)
        self.estimator.sent(now_tick, out.wrench)
        solved = time.perf_counter()
        trip = guard.check_flight(state, ref_state[0], out) if guard is not None else None
        stages_ms = tuple(
            1e3 * (b - a)
            for a, b in pairwise((started, estimated, looked_up, solved, time.perf_counter()))
        )
        return TickResult(out, state, force, ref_state[0], trip, stages_ms)


def build_tick(
    vehicle: Vehicle,
    trajectory,
    config: ControllerConfig,
    initial_state: np.ndarray,
    first_tick: int = 0,
    *,
    span_s: float | None = None,
    initial_wrench=None,
    max_predict_ticks: int = 25,
    controller: Controller | None = None,
) -> ControlTick:
    """The tick both drivers run, assembled from the settings: config's controller (or
    `controller`), its estimator started at initial_state measured at first_tick behind the
    delay compensation (predicting at most max_predict_ticks; initial_wrench: the command
    before the first, the hover by default), the guard of config.guard (None: unguarded), and
    the plan of trajectory over span_s, not started."""
    if controller is None:
        controller = config.build_controller(vehicle)
    estimator = DelayCompensator(
        config.build_estimator(vehicle, initial_state),
        first_tick,
        hover_wrench(vehicle) if initial_wrench is None else initial_wrench,
        max_predict_ticks,
    )
    guard = None
    if config.guard is not None:
        guard = Guard(config.guard, math.radians(config.tilt_max_deg), config.dt_s)
    tick = ControlTick(vehicle, config, controller, estimator, guard)
    tick.plan = tick.plan_for(trajectory, span_s)
    return tick
