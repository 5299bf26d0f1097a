"""The offboard control loop: drives the one control tick (`mavquad.tick.ControlTick`) on
MAVLink samples and sends its command.

The tick is the in-process runner's (`mavquad.sim.runner.fly`); what differs is where samples and
time come from.
Real time: tick k is due at t0 + k / rate on time.monotonic(); t0 follows the telemetry's phase
(by a fraction of a millisecond a tick) and its period, as measured from the samples' arrivals
and time stamps, so that samples arrive when ticks are due, also from a vehicle that streams
a little slower or faster than asked (PX4: 49 Hz for 50): the loop then ticks at the
vehicle's rate, its plan and model in ticks.
A tick runs the moment its sample arrives (so a setpoint answers a sample one solve old, not up
to a period), or a little after it was due if none came; before it runs, the event loop reads
what else already waits on the link (`Telemetry.drain`, for up to a period of CPU time), so
that it answers the newest sample:
asyncio reads one datagram per iteration and wakes the tick at the first sample complete, so
after the event loop was held up the tick would answer a backlog's oldest, one per tick, and at
250 Hz, where a tick on a sample 40 ticks old costs more than a period to predict, never catch
up (2 of 3 flights lost to the estimate's "jumps"). A tick that runs a period past its window's
end skips the ticks it missed (the estimator predicts through them) and counts them as missed
deadlines; so does a tick whose setpoint leaves after the next tick was due. Lockstep
(PROTOCOL.md): one tick per telemetry sample, at the vehicle's time, which the setpoint echoes.
A sample right after the vehicle's estimator reset (`Sample.reset`), or one that jumped farther
than the guard's jump limit from our estimate, restarts the estimator there (its step is no
motion to fuse) and, in flight, moves the plan by the step, so that the vehicle itself stays
where it is; too many such steps trip the guard.

Until `start` the loop sends the output's idle command (level, no thrust), runs no controller
and logs nothing: a controller run on the ground, against an estimate that wanders there, asked
a PX4 for 5 rad/s of roll at 0.8 thrust, which it flew for the moment it was armed before the
plan started, and tipped.  A vehicle taken over in the air (`airborne`) gets the safe command
instead (hover thrust, level): zero thrust there drops it (issue 14: ArduPilot hit the ground
at 9 m/s), and no setpoint before `start` ever asks for less than hovering needs.
`start` initializes the estimator at the latest measurement and starts the plan's clock.
While telemetry is stale in flight the output's safe command goes out instead; when samples
return the estimator is re-initialized at the first of them.

Delay compensation: each sample is placed at the tick it was taken at (lockstep: its
time_boot_ms; real time: its time_boot_ms on our clock, `Telemetry.fastest_arrival_s`, less half
the round trip `delay_s`, the link taken as symmetric), however late it came in; the estimator
(wrapped in `mavquad.estimation.delay.DelayCompensator`) runs at that tick, and its estimate is
predicted with the commands sent since to the tick this tick's setpoint acts at,
`uplink_ticks` (half the round trip) ahead.  The reference is looked up at that tick too, or
the vehicle would fly the plan that much late.  The supervisor sets `delay_s` (TIMESYNC or an
override); in lockstep it is 0, the vehicle waits for the setpoint.  The log pairs each sample
with the reference at the tick it was taken at, so a delay does not show up as an error.

The guard (`mavquad.guard`) checks every tick once the plan has started; at its first trip the
loop stops commanding and ends, with the reason in `trip`, and that tick's command is not sent
(a non-finite one must never reach the vehicle): the supervisor hands the vehicle to the
autopilot.  `resume` runs a stopped loop again for the supervisor's own landing when the
autopilot will not land it: the safe command until `release` (the offboard mode is ours
again), then the controller on a new plan from a fresh estimate.
"""

from __future__ import annotations

import asyncio
import math
import signal
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from itertools import islice

import numpy as np

from mavquad.analysis.flightlog import LOG_COLUMNS
from mavquad.control.common import ControlOutput
from mavquad.control.config import ControllerConfig
from mavquad.core.dynamics import hover_wrench
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import Vehicle
from mavquad.estimation.hover_thrust import HoverThrustLearner
from mavquad.mavlink.telemetry import STALE_S, Sample, Telemetry
from mavquad.offboard.outputs import Output
from mavquad.offboard.recorder import CsvRecorder
from mavquad.offboard.status import end_status_line
from mavquad.tick import TICK_STAGES, Plan, build_tick, log_row

# appended to LOG_COLUMNS: how late the tick started (real time: against its phase-locked time,
# negative when its sample came early; lockstep: after its sample arrived); the
# CPU time it took to send its setpoint (not wall time, so the host's stalls do not count);
# time from the telemetry sample's arrival to that setpoint (NaN on ticks without a new
# sample); 1 on ticks that sent the safe command; the wall time of each stage of the tick; the
# factor the normalized thrust went out with (the hover thrust learned, 1 before)
LOG_EXTRA = (
    "tick_late_ms",
    "work_ms",
    "latency_ms",
    "safe",
    *(f"{stage}_ms" for stage in TICK_STAGES),
    "thrust_scale",
)
FLIGHT_COLUMNS = LOG_COLUMNS + LOG_EXTRA
OPEN_EARLY = 0.5  # real time: a tick takes samples from this share of a period before it is due
WAIT_LATE = 0.3  # and waits for one until this share after; then it runs on the last
MAX_JUMPS, JUMP_WINDOW_S = 5, 10.0  # estimator steps followed before the guard trips
PHASE_GAIN = 0.05  # share of the phase error corrected per tick (a ~20-tick time constant)
# The loop's period is the vehicle's sample period on our clock, measured: a lock of the phase
# alone lags a vehicle whose samples come at another rate than ours by that rate's difference
# over PHASE_GAIN (PX4 1.15 streams at 48.6-49.3 Hz when asked for 50: 6 ms and more, past the
# tick's window, so that a third of its ticks ran on the sample before). Learned from the
# wrapped phase error instead (a second-order lock), it slipped toward its 5 % limit under
# 20 % loss: mavquad-sitl sends its position half a period after its attitude, so a lost
# partner makes a sample arrive half a period off, where the wrapped error flips sign
# (tests/test_phase_lock.py); ticks 9.5 ms apart flew the helix 5 % fast, 13 mm off, not 0.5.
PERIOD_SPAN = 200  # samples whose arrivals measure the vehicle's period (2 s at 100 Hz)
# The measure runs from the least late of the span's first PERIOD_ENVELOPE samples to the least
# late of its last ones: from its very ends, one held up by d (a host's stall, a queue) moved
# it by d over the span's periods (up to 2 % after a 60 ms stall, tests/test_phase_lock.py)
PERIOD_ENVELOPE = 20
PERIOD_MIN_SPAN = 20  # periods a measure needs
PERIOD_GAIN = 0.05  # share of each new measure taken into the loop's period
MAX_RATE_OFFSET = 0.05  # of a period: the most the loop's period follows the vehicle's
MAX_GAP_PERIODS = 10  # samples further apart (a pause, a restart) start a new measure
HALFWAY = 0.25  # a gap this close to halfway between two period counts is not told apart


def warn(text: str) -> None:
    end_status_line()
    print(f"mavquad: {text}", file=sys.stderr, flush=True)


@dataclass
class LoopStats:
    """Counters over the ticks since `start` (the flight's ticks)."""

    ticks: int = 0  # run
    skipped_ticks: int = 0  # due but never run (the vehicle held the last setpoint)
    missed_deadlines: int = 0  # skipped ticks and setpoints sent after the next tick was due
    safe_ticks: int = 0
    stale_episodes: int = 0
    started_s: float | None = None  # time.monotonic() of `start`
    ended_s: float | None = None

    @property
    def on_time_share(self) -> float | None:
        """Of the ticks due so far (run or skipped), the share that met its deadline."""
        due = self.ticks + self.skipped_ticks
        return 1.0 - self.missed_deadlines / due if due else None


class ControlLoop:
    """Runs the controller against the vehicle until `stop`; `start`/`replan` steer it."""

    def __init__(
        self,
        telemetry: Telemetry,
        output: Output,
        vehicle: Vehicle,
        config: ControllerConfig,
        trajectory,
        lockstep: bool = False,
        recorder: CsvRecorder | None = None,
    ):
        self.telemetry, self.output, self.vehicle, self.config = telemetry, output, vehicle, config
        self.lockstep, self.recorder = lockstep, recorder
        self.period_s = config.dt_s
        self.hover = hover_wrench(vehicle)
        rotors = Mixer.for_vehicle(vehicle).rotor_thrusts(self.hover)
        self._hover_output = ControlOutput(self.hover, rotors, False)  # logged on safe ticks
        self.stats = LoopStats()
        self.sent = 0  # setpoints sent, before and after `start`
        self.delay_s = 0.0  # round-trip delay to compensate (real time), set by the supervisor
        self.start_delay_s: float | None = None  # delay_s when the plan started (`start`)
        self._t0 = time.monotonic()  # real time: when tick 0 was due (phase-locked)
        self._drift_s = 0.0  # real time: the vehicle's sample period less ours (locked to it)
        self._locked_seq = 0  # the last sample the lock was corrected by
        self._locked: Sample | None = None  # that sample (its arrival and time stamp)
        self._periods = 0  # the vehicle's periods counted between the samples locked to
        self._halfway_carry = 0.0  # what the gaps halfway between two counts were rounded by
        # (arrival_s, _periods) of the latest PERIOD_SPAN of them, since a pause
        self._arrivals: deque[tuple[float, int]] = deque(maxlen=PERIOD_SPAN)
        self._boot0_ms = telemetry.sample.time_boot_ms  # lockstep: the vehicle's time at tick 0
        self.tick = build_tick(
            vehicle,
            trajectory,
            config,
            telemetry.sample.state,
            self._taken_at(telemetry.sample),
            max_predict_ticks=math.ceil(STALE_S / self.period_s),  # staler is not flown on
        )
        self.estimator = self.tick.estimator
        self.guard, self.tick.guard = self.tick.guard, None  # guarded from `start`
        self.ref_state = self.plan.reference.state[0]
        self.trip: str | None = None  # the guard's reason, once it tripped
        self.vehicle_skipped_ticks = 0  # lockstep: ticks the vehicle ran without our setpoint
        self._estimate_ned = telemetry.sample.state[:3].copy()  # the latest tick's, NED
        self._jumps_s: list[float] = []  # flight times of the estimator's recent steps
        self._force = np.zeros(3)
        self._k = -1
        self._first_tick = 0  # of the flight, set by `start`
        self._seq = 0
        self._sample_k = -1  # the tick the latest sample was taken at
        self._stale_since: float | None = None
        self.recovered_s: float | None = None  # arrival of the first sample after a stale episode
        self._stopped = False
        self.airborne = False  # before `start`: hold in the air (safe command), not idle
        self._poisoned = False  # fault injection: the reference is NaN from the next tick
        self._resumed = False  # `release`d, its first tick not run yet
        self._holding = False  # `resume`d, not `release`d: the safe command, no controller
        self.hover_learner: HoverThrustLearner | None = None  # learning in a hover window
        # the hover thrust scale learned (`learn_hover_thrust`): None before its window ended,
        # NaN if it had too few steady ticks
        self.learned_scale: float | None = None
        # called with learned_scale within the tick it is learned at (before the next is sent)
        self.on_hover_learned: Callable[[float], None] | None = None

    # --- steering, from the supervisor ------------------------------------------------------

    def start(self) -> None:
        """Start the plan's clock at the next tick, from a fresh estimate of the latest sample."""
        self._restart_estimator(self.telemetry.sample)
        self.plan.start_tick = self._first_tick = self._next_tick()
        self.tick.guard = self.guard
        self.stats.started_s = time.monotonic()
        self.start_delay_s = self.delay_s

    def learn_hover_thrust(self, window_s: tuple[float, float]) -> None:
        """Learn the hover thrust over window_s of the plan's time (a hover in it), and send
        every thrust with what was learned from the window's end on (`learned_scale`)."""
        self.hover_learner = HoverThrustLearner(self.vehicle.mass_kg, window_s, self.period_s)

    def replan(self, trajectory) -> None:
        """Fly trajectory from the next tick on (its t = 0), e.g. a landing from here."""
        self.hover_learner = None  # its window was on the plan replaced
        plan = self.tick.plan_for(trajectory)
        plan.start_tick = self._next_tick()
        self.tick.plan = plan

    def reshape(self, trajectory) -> None:
        """Fly trajectory in place of the plan, on the plan's own clock and offset: the same
        mission with a part ahead of now planned anew."""
        plan = self.tick.plan_for(trajectory)
        plan.start_tick, plan.offset_ned = self.plan.start_tick, self.plan.offset_ned
        self.tick.plan = plan

    def _next_tick(self) -> int:
        """The next tick the loop runs: the one after the last, or in real time the first whose
        window is still open (building a plan holds the event loop for 20-40 ms: a clock that
        started before would skip its first ticks)."""
        if self.lockstep:
            return self._k + 1
        return max(self._k + 1, self._closing_tick(time.monotonic()))

    def _closing_tick(self, now_s: float) -> int:
        """Real time: the latest tick whose window (up to WAIT_LATE past its due time) has
        closed by now_s; those before it can no longer run."""
        return int((now_s - self._t0) / self.period_s - WAIT_LATE)

    def resume(self) -> None:
        """After `stop`: send the safe command again (`run` must be awaited again; in
        lockstep it also moves the vehicle's time on) until `release`.  The controller does
        not run meanwhile: the vehicle does not fly our commands until it is in our mode, and
        an estimator that predicts it does drifts off (1 m a tick, measured)."""
        self._stopped, self.trip = False, None
        self.stats.ended_s = None
        self.airborne = self._holding = True

    def release(self, trajectory) -> None:
        """After `resume`: fly trajectory; from the next tick, a fresh estimate and the plan's
        clock start."""
        self.tick.plan = self.tick.plan_for(trajectory)
        self._holding, self._resumed = False, True

    def poison_reference(self) -> None:
        """Fault injection (`--inject-fault nan-command`): from the next tick the reference is
        NaN, and so is the command the controller makes of it."""
        self._poisoned = True

    def stop(self) -> None:
        self._stopped = True
        if self.stats.started_s is not None and self.stats.ended_s is None:
            self.stats.ended_s = time.monotonic()

    @property
    def plan(self) -> Plan:
        return self.tick.plan

    @property
    def delay_ticks(self) -> int:
        """The compensated round trip in control periods (0 in lockstep)."""
        return 0 if self.lockstep else round(self.delay_s / self.period_s)

    @property
    def uplink_ticks(self) -> int:
        """Periods a setpoint travels before it acts: half the compensated round trip."""
        return self.delay_ticks // 2

    @property
    def flying(self) -> bool:
        return self.stats.started_s is not None

    @property
    def plan_time_s(self) -> float:
        """Time on the current plan's clock (0 before it starts)."""
        return self.plan.index(self._k) * self.period_s

    @property
    def flight_time_s(self) -> float:
        """Time since `start`, on the loop's clock (the vehicle's, in lockstep)."""
        return (self._k - self._first_tick) * self.period_s

    @property
    def force_ned(self) -> np.ndarray:
        """The external-force estimate of the latest tick (N, NED)."""
        return self._force

    @property
    def position(self) -> np.ndarray:
        """The latest measured NED position."""
        return self.telemetry.sample.state[:3]

    def _restart_estimator(self, sample: Sample) -> None:
        """Start the estimate at sample, which counts as used (not fused again)."""
        self.estimator.restart(sample.state, min(self._taken_at(sample), self._k))
        self._seq = sample.seq
        self._estimate_ned = sample.state[:3].copy()

    def _boot_ticks(self, sample: Sample) -> float:
        """Lockstep: periods of the vehicle's time since tick 0 (a whole number if in step)."""
        return (sample.time_boot_ms - self._boot0_ms) / (self.period_s * 1e3)

    def _taken_at(self, sample: Sample) -> int:
        """The tick sample was taken at (see the module docstring)."""
        if self.lockstep:
            return round(self._boot_ticks(sample))
        taken_s = self.telemetry.fastest_arrival_s(sample) - self.delay_s / 2
        return round((taken_s - self._t0) / self.period_s)

    # --- the loop ---------------------------------------------------------------------------

    async def run(self) -> None:
        """Tick until `stop`: on the loop's own clock, or on the vehicle's in lockstep."""
        if self.lockstep:
            await self._run_lockstep()
        else:
            await self._run_realtime()

    async def _run_realtime(self) -> None:
        """Tick k answers the first sample to come in its window, due - OPEN_EARLY to due +
        WAIT_LATE periods, the moment it comes; without one it runs at the window's end.  due
        follows the samples' arrival (a phase lock), so a setpoint leaves one solve after the
        sample it answers."""
        period, telemetry = self.period_s, self.telemetry
        early_s, late_s = OPEN_EARLY * period, WAIT_LATE * period
        k = max(0, math.ceil((time.monotonic() - self._t0) / period))
        while not self._stopped:
            due = self._t0 + k * period
            opens_s = due - early_s
            await asyncio.sleep(max(0.0, opens_s - time.monotonic()))
            # one that came before the window is the last tick's, answered or just missed: this
            # tick waits for its own, or a missed sample would hold every later tick a period
            if telemetry.sample.arrival_s < opens_s:
                await telemetry.wait_sample(max(0.0, due + late_s - time.monotonic()))
            await telemetry.drain(period)  # the newest sample, not the oldest of a backlog
            now = time.monotonic()
            behind = self._closing_tick(now) - k
            if behind > 0 and telemetry.stale(now):
                # what held the event loop up (building a plan under load) held up the samples
                # that came meanwhile: take the first in, or this tick would fly blind
                await telemetry.wait_sample(late_s)
                await telemetry.drain(period)
                now = time.monotonic()
                behind = self._closing_tick(now) - k
            if self._stopped:
                return
            if behind > 0:  # ticks never run (the vehicle held the last setpoint)
                if self.flying and self._k < self._first_tick <= k + behind:
                    # none of the flight's ran yet (the event loop was held up under load):
                    # its clock starts at the first that does, or the plan would start late
                    self.plan.start_tick = self._first_tick = k + behind
                elif self.flying:  # those of the flight
                    skipped = k + behind - max(k, self._first_tick)
                    self.stats.skipped_ticks += skipped
                    self.stats.missed_deadlines += skipped
                k += behind
                due = self._t0 + k * period
            self._k = k
            self._tick(now, now - due, round(k * period * 1e6))
            if self.flying and time.monotonic() > due + period:
                self.stats.missed_deadlines += 1
            k += 1
            self._follow_samples(due, now)

    @property
    def tick_period_s(self) -> float:
        """Real time: the period the loop ticks at, the vehicle's sample period as locked."""
        return self.period_s + self._drift_s

    def _follow_samples(self, due: float, now: float) -> None:
        """Move the loop's phase toward the samples' and its period to theirs: each new sample
        corrects the phase by its arrival's distance from the tick's due time (modulo one
        period), and the period toward the time across the span (its least late samples at
        either end) over the vehicle's periods between them (each gap counted by the time
        stamps); the period learned stays while telemetry is stale."""
        self._t0 += self._drift_s
        sample = self.telemetry.sample
        if self.telemetry.stale(now) or sample.seq == self._locked_seq:
            return
        self._locked_seq, period = sample.seq, self.period_s
        self._measure_period(sample)
        error_s = (sample.arrival_s - due + period / 2) % period - period / 2
        self._t0 += PHASE_GAIN * error_s

    def _measure_period(self, sample: Sample) -> None:
        """Take sample into the period's measure (`_follow_samples`)."""
        period = self.period_s
        if self._locked is not None:
            exact = (sample.time_boot_ms - self._locked.time_boot_ms) / (period * 1e3)
            if -MAX_GAP_PERIODS <= exact <= 0:  # out of order: the later one stays
                return
            periods = self._periods_between(exact)
            if periods == 0:  # the same period's sample
                return
            if periods > MAX_GAP_PERIODS or periods < 0:  # a pause, a restart: measure anew
                self._arrivals.clear()
            self._periods += max(0, periods)
        self._locked = sample
        self._arrivals.append((sample.arrival_s, self._periods))
        (first_s, first_periods), (last_s, last_periods) = self._least_late_ends()
        span = last_periods - first_periods
        if span >= PERIOD_MIN_SPAN:
            measured_s = (last_s - first_s) / span - period
            limit = MAX_RATE_OFFSET * period
            drift_s = self._drift_s + PERIOD_GAIN * (measured_s - self._drift_s)
            self._drift_s = min(limit, max(-limit, drift_s))

    def _least_late_ends(self) -> tuple[tuple[float, int], tuple[float, int]]:
        """The (arrival_s, periods) of the least late sample among the span's first
        PERIOD_ENVELOPE and among its last, lateness judged against the loop's period."""
        period, arrivals = self.tick_period_s, self._arrivals
        ends = min(PERIOD_ENVELOPE, len(arrivals))

        def lateness(arrival: tuple[float, int]) -> float:
            return arrival[0] - period * arrival[1]

        first = min(islice(arrivals, ends), key=lateness)
        return first, min(islice(reversed(arrivals), ends), key=lateness)

    def _periods_between(self, exact: float) -> int:
        """A gap of `exact` of the vehicle's sample periods by the time stamps, counted.  A gap
        halfway between two counts (mavquad-sitl's two streams 5 ms apart: a sample stamped by
        either) is rounded up and down in turn, or every such gap would count half a period
        too many (round half to even: 1.5 and 2.5 both 2) and the loop tick 2-4 % fast."""
        if abs(exact % 1.0 - 0.5) >= HALFWAY:
            return round(exact)
        periods = round(exact + self._halfway_carry)
        self._halfway_carry += exact - periods
        return periods

    async def _run_lockstep(self) -> None:
        period_ms = self.period_s * 1e3
        mismatch_warned = False
        while not self._stopped:
            sample = await self.telemetry.wait_sample(STALE_S)
            now = time.monotonic()
            if sample is None:  # the vehicle's clock stands still: nothing to log
                last = self.telemetry.sample
                self._blind(last.time_boot_ms * 1000)
                continue
            ticks = self._boot_ticks(sample)
            k = round(ticks)
            if abs(ticks - k) > 0.25 and not mismatch_warned:
                mismatch_warned = True
                warn(f"the vehicle's ticks are not {period_ms:g} ms apart: give it this --rate-hz")
            if k <= self._k:
                continue  # a sample of a tick already answered
            if self._k >= 0:  # a vehicle in lockstep skips none: it waits for each setpoint
                self.vehicle_skipped_ticks += max(0, k - self._k - 1)
            self._k = k  # ticks the vehicle skipped are no deadlines missed: it waits for us
            self._tick(now, now - sample.arrival_s, sample.time_boot_ms * 1000)

    def _tick(self, now: float, late_s: float, time_us: int) -> None:
        """Estimate, look up the reference window, solve, send the setpoint stamped time_us."""
        cpu_s = time.thread_time()
        sample = self.telemetry.sample
        if not self.flying or self._holding:
            self._idle(time_us)
            return
        if self.telemetry.stale(now):
            self._blind(time_us)
            self._log(sample, None, cpu_s, late_s, math.nan)
            return
        if self._stale_since is not None:
            gap_s = sample.arrival_s - self._stale_since
            warn(f"telemetry back after a {gap_s:.2f} s gap: estimator re-initialized")
            self._restart_estimator(sample)
            self._stale_since, self.recovered_s = None, sample.arrival_s
        if self._resumed:  # the estimate and the plan start again here, now
            self._resumed = False
            self._restart_estimator(sample)
            self.plan.start_tick = self._k
        if sample.seq != self._seq:
            self._follow_estimator_steps(sample)
        fresh = sample.seq != self._seq
        self._seq = sample.seq
        self._sample_k = min(self._taken_at(sample), self._k)  # not after now, whatever delay_s
        if self._poisoned:
            self.plan.offset_ned = np.full(3, math.nan)
        result = self.tick(
            sample.state if fresh else None, self._sample_k, self._k, self.uplink_ticks
        )
        self._force, self.ref_state, out = result.force_ned, result.ref_state, result.output
        self._estimate_ned = result.state[:3]
        if out is not None and out.info.get("status") == "interrupted":
            # OSQP's Ctrl-C listener swallowed a SIGINT that arrived during the solve: pass it
            signal.raise_signal(signal.SIGINT)
        if out is not None and result.trip is None:  # a tripped command is never sent
            self.output.send(out, time_us)
            self.sent += 1
            if self.hover_learner is not None:
                self._learn_hover(out, result.state)
        latency_s = time.monotonic() - sample.arrival_s if fresh else math.nan
        self._log(sample, out, cpu_s, late_s, latency_s, result.stages_ms)
        if result.trip is not None:
            self.trip = result.trip
            warn(f"guard: {result.trip}: handing the vehicle to the autopilot")
            self.stop()

    def _learn_hover(self, out: ControlOutput, state: np.ndarray) -> None:
        """One tick for the hover learner; at its window's end, send with what it learned."""
        learner, plan_time_s = self.hover_learner, self.plan_time_s
        learner.add(plan_time_s, float(out.wrench[0]), state[3], state[4], state[8])
        if not learner.over(plan_time_s):
            return
        self.hover_learner = None
        scale = learner.scale(self.output.thrust_scale)
        self.learned_scale = math.nan if scale is None else scale
        if scale is not None:
            self.estimator.rescale_thrust(scale / self.output.thrust_scale)
            self.output.thrust_scale = scale
        if self.on_hover_learned is not None:
            self.on_hover_learned(self.learned_scale)

    def _follow_estimator_steps(self, sample: Sample) -> None:
        """The vehicle's estimator reset (its reset counter), or its position jumped farther
        from ours than the guard's jump limit: the estimate stepped, the vehicle did not move.
        Our estimator restarts at the sample and the plan moves with the step; more than
        MAX_JUMPS of them within JUMP_WINDOW_S is an estimator not to fly on: the guard trips."""
        step = sample.state[:3] - self._estimate_ned
        jumped = self.guard is not None and np.linalg.norm(step) > self.guard.limits.jump_m
        if not (sample.reset or jumped):
            return
        self._restart_estimator(sample)
        self.plan.offset_ned = self.plan.offset_ned + step
        kind = "reset" if sample.reset else "jumped"
        size_m = float(np.linalg.norm(step))
        warn(f"the vehicle's estimate {kind} by {size_m:.2f} m: the plan moves with it")
        now_s = self.flight_time_s
        self._jumps_s = [t for t in self._jumps_s if now_s - t < JUMP_WINDOW_S] + [now_s]
        if self.guard is not None and len(self._jumps_s) > MAX_JUMPS:
            self.trip = (
                f"the vehicle's estimate stepped {len(self._jumps_s)} times in {JUMP_WINDOW_S:g} s"
            )
            warn(f"guard: {self.trip}: handing the vehicle to the autopilot")
            self.stop()

    def _idle(self, time_us: int) -> None:
        """Before `start`: send the idle command on the ground, the safe one (hover thrust,
        level) in the air.  To the estimator's model it is a hover either way: on the ground
        the ground carries the weight (predicted as no thrust, a sample taken before `start`
        would seem to have fallen since)."""
        yaw_rad = float(self.telemetry.sample.state[5])
        if self.airborne:
            self.output.send_safe(yaw_rad, time_us)
        else:
            self.output.send_idle(yaw_rad, time_us)
        self.sent += 1
        self.estimator.sent(self._k, self.hover)

    def _blind(self, time_us: int) -> None:
        """Stale telemetry: send the safe command (before `start` the idle one); warn once per
        episode."""
        if not self.flying:
            self._idle(time_us)
            return
        if self._stale_since is None:
            self._stale_since = self.telemetry.sample.arrival_s  # the last sample seen
            self.stats.stale_episodes += 1
            warn(f"telemetry stale (> {STALE_S:g} s): sending hover thrust, level")
        self.ref_state = self.plan.state_at(self._k + self.uplink_ticks)
        self.output.send_safe(float(self.telemetry.sample.state[5]), time_us)
        self.sent += 1
        self.estimator.sent(self._k, self.hover)

    def _log(
        self, sample, out: ControlOutput | None, cpu_s: float, late_s, latency_s, stages_ms=None
    ):
        work_s = time.thread_time() - cpu_s
        stats = self.stats
        stats.ticks += 1
        stats.safe_ticks += out is None
        if self.recorder is None:
            return
        ref = self.plan.state_at(self._sample_k)
        self.recorder.append(
            (
                *log_row(
                    self.flight_time_s,
                    sample.state,
                    ref,
                    self._hover_output if out is None else out,
                    self._force,
                    self.vehicle.motor_thrust_max_n,
                ),
                late_s * 1e3,
                work_s * 1e3,
                latency_s * 1e3,
                out is None,
                *(stages_ms or (math.nan,) * len(TICK_STAGES)),
                self.output.thrust_scale,
            )
        )
