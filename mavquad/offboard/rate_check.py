"""Whether this machine can run the controller's tick at the loop rate, found before take-off.

A real-time loop whose tick takes too much of its period misses deadlines, and one that misses
enough of them loses the vehicle (issue 15: at 250 Hz the built-in SITL was flown into the
guard).  So `mavquad fly` first times the tick it is about to fly, in process on the vehicle
file's own model: TIMED_TICKS ticks of the paper's raw 1 m set-point step from a hover, whose
first ticks bind the tilt and rotor limits (an active-set solver's dearest), after WARMUP_TICKS
of hover (unguarded: the step starts 1.7 m off, past the guard's limit).  It counts each
tick's CPU time (the host's stalls are not the tick's), and refuses
a rate whose p99 is above TICK_SHARE_MAX of the period, or whose solves fall back on the
time limit, naming the rate the tick would fit.  Lockstep has no deadline and is not checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from mavquad.control.config import ControllerConfig
from mavquad.core.frames import paper_to_ned
from mavquad.core.vehicle import Vehicle
from mavquad.planning.paper import STEP_TARGET_PAPER
from mavquad.planning.trajectories import SetpointStep
from mavquad.sim.physics import Plant
from mavquad.sim.runner import fly

WARMUP_TICKS = 20  # of hover before the step; not counted
TIMED_TICKS = 300
# The tick's share of the period: the rest is the MAVLink receive, send and log (0.2-0.3 ms a
# tick), the phase lock's wait and the host.  Measured (tools/bench_loop.py, the README's loop
# table): a tick whose CPU p99 took 5-20 % of the period flew every rate to 300 Hz; the misses
# there are the host's, which no share of the tick's own time predicts (one tight enough to
# refuse 150 Hz, 6 %, would refuse 100 Hz under the load of two test workers).  Half the
# period is what the tick may take and still leave the loop its own half.
TICK_SHARE_MAX = 0.5
FALLBACK_SHARE_MAX = 0.01  # of the timed ticks, solves fallen back to the LQR (past their time
# limit, or short of the rotor limits) a rate may cost


class RateError(ValueError):
    """A loop rate this machine cannot run the controller's tick at."""


@dataclass(frozen=True)
class TickCost:
    """The tick timed at a rate: its CPU time p50 and p99 (ms), and its fallbacks to the LQR."""

    rate_hz: float
    p50_ms: float
    p99_ms: float
    fallbacks: int
    ticks: int

    @property
    def fitting_rate_hz(self) -> float:
        """The highest rate whose period this tick's p99 fits TICK_SHARE_MAX of."""
        return TICK_SHARE_MAX * 1e3 / self.p99_ms

    @property
    def fits(self) -> bool:
        return (
            self.p99_ms <= TICK_SHARE_MAX * 1e3 / self.rate_hz
            and self.fallbacks <= FALLBACK_SHARE_MAX * self.ticks
        )


def time_tick(vehicle: Vehicle, config: ControllerConfig) -> TickCost:
    """The tick of `config` timed on this machine over the raw step (see the module text)."""
    dt_s = config.dt_s
    config = replace(config, guard=None)  # the raw step's 1.7 m error is past its limit
    step = SetpointStep(np.zeros(3), paper_to_ned(STEP_TARGET_PAPER), WARMUP_TICKS * dt_s)
    plant = Plant(vehicle, state=np.zeros(12), ground_z_ned_m=5.0)  # the ground well below
    result = fly(vehicle, plant, config, step, (WARMUP_TICKS + TIMED_TICKS) * dt_s)
    cpu_ms = result.tick_cpu_ms[WARMUP_TICKS:]
    fallbacks = int(np.sum(result.log["fallback"][WARMUP_TICKS:]))
    p50, p99 = np.percentile(cpu_ms, [50, 99])
    return TickCost(config.rate_hz, float(p50), float(p99), fallbacks, len(cpu_ms))


def check_rate(vehicle: Vehicle, config: ControllerConfig) -> TickCost:
    """The tick's cost at config.rate_hz; RateError (one line) if this machine cannot hold it."""
    cost = time_tick(vehicle, config)
    if cost.fits:
        return cost
    period_ms = 1e3 / config.rate_hz
    if cost.fallbacks > FALLBACK_SHARE_MAX * cost.ticks:
        why = f"{cost.fallbacks} of {cost.ticks} solves fell back to the LQR"
    else:
        why = (
            f"a tick takes {cost.p99_ms:.2f} ms of CPU (p99 of {cost.ticks} timed here), over "
            f"{TICK_SHARE_MAX:.0%} of the {period_ms:.2g} ms period"
        )
    fitting = 10 * math.floor(cost.fitting_rate_hz / 10)
    fix = f"--rate-hz {fitting} or less, " if fitting >= 10 else ""
    raise RateError(
        f"--rate-hz {config.rate_hz:g} cannot be held here with the {config.controller}: "
        f"{why}; fly {fix}--lockstep (no deadlines), or --no-rate-check to fly it anyway"
    )
