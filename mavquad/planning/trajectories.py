"""Reference trajectories: position and its first three derivatives, and yaw, over time (NED).

Every trajectory answers `sample(t)` for an array of times with a `TrajectorySample`; the
flatness module turns that into attitude, rate, thrust and torque references.  Built-ins:
hover, smooth moves (the step, the line), helix, figure-eight, waypoints, and a `Sequence` of
such segments flown one after another.  `mission` wraps a pattern in a take-off and a landing
relative to where the vehicle arms (`missions` builds the patterns by name).  Positions given
"in the paper's frame" go through `frames.paper_to_ned`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SMOOTHSTEP7_PEAK_RATIO = 35 / 16  # peak speed of a smoothstep7 move over its mean speed


class PlanError(ValueError):
    """A plan refused before take-off (unreadable, below the ground, beyond the vehicle); its
    message is one line naming the plan, what is wrong and, where there is one, the fix."""


@dataclass
class TrajectorySample:
    """Arrays over K times: pos, vel, acc, jerk (K, 3) in NED; yaw, yaw_rate (K,)."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray


def chain_rule(f1, f2, f3, w1, w2, w3):
    """First three time derivatives of f(φ(t)) from f's (f1..f3) and φ's (w1..w3), Faà di
    Bruno: (f1 w1, f2 w1² + f1 w2, f3 w1³ + 3 f2 w1 w2 + f1 w3)."""
    return f1 * w1, f2 * w1**2 + f1 * w2, f3 * w1**3 + 3 * f2 * w1 * w2 + f1 * w3


def _still(t: np.ndarray, pos: np.ndarray, yaw: float = 0.0) -> TrajectorySample:
    k = len(t)
    zeros = np.zeros((k, 3))
    return TrajectorySample(
        np.tile(pos, (k, 1)), zeros, zeros.copy(), zeros.copy(), np.full(k, yaw), np.zeros(k)
    )


def smoothstep7(tau: np.ndarray) -> tuple[np.ndarray, ...]:
    """s(τ) = 35τ⁴ - 84τ⁵ + 70τ⁶ - 20τ⁷ and its first three derivatives, τ clipped to [0, 1].

    The lowest-order polynomial that starts and ends with zero velocity, acceleration and jerk,
    so the attitude and rate references it implies are continuous.
    """
    tau = np.clip(tau, 0.0, 1.0)
    s = tau**4 * (35 - 84 * tau + 70 * tau**2 - 20 * tau**3)
    ds = 140 * tau**3 * (1 - tau) ** 3
    dds = 420 * tau**2 * (1 - tau) ** 2 * (1 - 2 * tau)
    ddds = 840 * tau * (1 - tau) * (5 * tau**2 - 5 * tau + 1)
    return s, ds, dds, ddds


class SCurveProfile:
    """Rest-to-rest profile on τ ∈ [0, 1] with acceleration plateaus: a smoothed bang-bang.

    The acceleration rises to +A, switches to -A around the middle and returns to 0, each
    transition a `smoothstep7` over `transition` (a share of the duration, ≤ 0.25), so jerk
    and snap stay continuous.  Closer to time-optimal than one polynomial: for the same peak
    acceleration it arrives sooner.  Position and velocity are integrated once on a fine table.
    """

    def __init__(self, transition: float = 0.2, table_points: int = 20001):
        if not 0.0 < transition <= 0.25:
            raise ValueError(f"transition must be in (0, 0.25], got {transition}")
        self.transition = transition
        tau = np.linspace(0.0, 1.0, table_points)
        acc, _ = self._acceleration(tau)
        step = np.diff(tau)
        vel = np.concatenate([[0.0], np.cumsum(0.5 * (acc[1:] + acc[:-1]) * step)])
        pos = np.concatenate([[0.0], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * step)])
        self._scale = 1.0 / pos[-1]
        self._tau, self._vel, self._pos = tau, vel * self._scale, pos * self._scale

    def _acceleration(self, tau):
        r = self.transition
        up, d_up = smoothstep7(tau / r)[:2]
        mid, d_mid = smoothstep7((tau - 0.5 + r) / (2 * r))[:2]
        down, d_down = smoothstep7((tau - 1.0 + r) / r)[:2]
        return up - 2 * mid + down, d_up / r - d_mid / r + d_down / r

    def __call__(self, tau) -> tuple[np.ndarray, ...]:
        tau = np.clip(tau, 0.0, 1.0)
        acc, jerk = self._acceleration(tau)
        return (
            np.interp(tau, self._tau, self._pos),
            np.interp(tau, self._tau, self._vel),
            acc * self._scale,
            jerk * self._scale,
        )


def rest_to_rest_duration_s(distance_m: float, peak_speed_mps: float) -> float:
    """Duration of a `smoothstep7` move over distance_m whose peak speed is peak_speed_mps."""
    return SMOOTHSTEP7_PEAK_RATIO * distance_m / peak_speed_mps


def ramped_phase(t: np.ndarray, omega: float, ramp_s: float) -> tuple[np.ndarray, ...]:
    """Phase whose speed ramps from 0 to omega as omega s(t/ramp), with its 3 derivatives."""
    s, ds, dds, _ = smoothstep7(t / ramp_s)
    tau = np.clip(t / ramp_s, 0, 1)
    integral = tau**5 * (7 - 14 * tau + 10 * tau**2 - 2.5 * tau**3)  # ∫₀^τ s
    phase = np.where(t < ramp_s, omega * ramp_s * integral, omega * (ramp_s * 0.5 + (t - ramp_s)))
    return phase, omega * s, omega * ds / ramp_s, omega * dds / ramp_s**2


class Hover:
    """Hold one NED position and heading."""

    def __init__(self, position_ned, yaw: float = 0.0):
        self.position_ned = np.asarray(position_ned, dtype=float)
        self.yaw = yaw

    @property
    def start_ned(self) -> np.ndarray:
        return self.position_ned

    def sample(self, t) -> TrajectorySample:
        return _still(np.asarray(t, dtype=float), self.position_ned, self.yaw)


class SetpointStep:
    """The paper's own step: the set-point jumps from `start` to `end` at `at_s`, with no
    feed-forward, so the controller alone decides how to get there (and what to violate)."""

    def __init__(self, start_ned, end_ned, at_s: float):
        self.start_ned = np.asarray(start_ned, dtype=float)
        self.end_ned = np.asarray(end_ned, dtype=float)
        self.at_s = at_s

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        sample = Hover(self.start_ned).sample(t)
        sample.pos[t >= self.at_s] = self.end_ned
        return sample


class SmoothMove:
    """Rest at `start`, move to `end` along a straight line in `duration_s`, rest there.

    `profile` maps τ ∈ [0, 1] to (s, ds/dτ, d²s/dτ², d³s/dτ³), s from 0 to 1: `smoothstep7`
    or an `SCurveProfile`.  With the duration chosen from the vehicle's limits
    (`mavquad.planning.flatness.fastest_feasible_duration`) it is a step shaped to be flyable;
    slower,
    it is the paper's line experiment.
    """

    def __init__(
        self, start_ned, end_ned, duration_s: float, t_start_s: float = 0.0, profile=smoothstep7
    ):
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        self.start_ned = np.asarray(start_ned, dtype=float)
        self.end_ned = np.asarray(end_ned, dtype=float)
        self.duration_s = duration_s
        self.t_start_s = t_start_s
        self.profile = profile

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        s, ds, dds, ddds = self.profile((t - self.t_start_s) / self.duration_s)
        delta = self.end_ned - self.start_ned
        d = self.duration_s
        k = len(t)
        return TrajectorySample(
            self.start_ned + np.outer(s, delta),
            np.outer(ds / d, delta),
            np.outer(dds / d**2, delta),
            np.outer(ddds / d**3, delta),
            np.zeros(k),
            np.zeros(k),
        )


class Helix:
    """Circle of `radius_m` about `center_ned` with `period_s`, climbing at `climb_rate_mps`.

    Starts at rest on the circle at (center + radius north); the angular speed ramps up with
    `smoothstep7` over `ramp_s` so the reference itself is flyable from rest.
    """

    def __init__(self, center_ned, radius_m=1.0, period_s=8.0, climb_rate_mps=0.1, ramp_s=None):
        self.center_ned = np.asarray(center_ned, dtype=float)
        self.radius_m = radius_m
        self.omega = 2 * math.pi / period_s
        self.climb_rate_mps = climb_rate_mps
        self.ramp_s = period_s / 2 if ramp_s is None else ramp_s

    @property
    def start_ned(self) -> np.ndarray:
        return self.center_ned + np.array([self.radius_m, 0.0, 0.0])

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        phase, w1, w2, w3 = ramped_phase(np.maximum(t, 0.0), self.omega, self.ramp_s)
        r = self.radius_m
        c, s = np.cos(phase), np.sin(phase)
        k = len(t)
        pos = np.column_stack([r * c, r * s, -self.climb_rate_mps * np.maximum(t, 0.0)])
        xv, xa, xj = chain_rule(-r * s, -r * c, r * s, w1, w2, w3)  # of r cos φ
        yv, ya, yj = chain_rule(r * c, -r * s, -r * c, w1, w2, w3)  # of r sin φ
        zeros = np.zeros(k)
        vel = np.column_stack([xv, yv, np.full(k, -self.climb_rate_mps)])
        acc = np.column_stack([xa, ya, zeros])
        jerk = np.column_stack([xj, yj, zeros])
        vel[t < 0, 2] = 0.0
        return TrajectorySample(pos + self.center_ned, vel, acc, jerk, np.zeros(k), np.zeros(k))


class FigureEight:
    """Lemniscate of Gerono in the horizontal plane: x = a sin φ, y = a sin φ cos φ."""

    def __init__(self, center_ned, size_m=1.5, period_s=10.0, ramp_s=None):
        self.omega = 2 * math.pi / period_s
        self.ramp_s = period_s / 2 if ramp_s is None else ramp_s
        self.center_ned = np.asarray(center_ned, dtype=float)
        self.size_m = size_m

    @property
    def start_ned(self) -> np.ndarray:
        return self.center_ned

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        phase, w1, w2, w3 = ramped_phase(np.maximum(t, 0.0), self.omega, self.ramp_s)
        a = self.size_m
        s1, c1 = np.sin(phase), np.cos(phase)
        s2, c2 = np.sin(2 * phase), np.cos(2 * phase)
        k = len(t)

        # x = a sin φ ; y = (a/2) sin 2φ
        xv, xa, xj = chain_rule(a * c1, -a * s1, -a * c1, w1, w2, w3)
        yv, ya, yj = chain_rule(a * c2, -2 * a * s2, -4 * a * c2, w1, w2, w3)
        zeros = np.zeros(k)
        return TrajectorySample(
            self.center_ned + np.column_stack([a * s1, 0.5 * a * s2, zeros]),
            np.column_stack([xv, yv, zeros]),
            np.column_stack([xa, ya, zeros]),
            np.column_stack([xj, yj, zeros]),
            zeros,
            zeros.copy(),
        )


class Waypoints:
    """Rest-to-rest smooth moves through a list of NED points at a peak speed, resting dwell_s
    at each (read from a file by `mavquad.planning.waypoints`)."""

    def __init__(self, points_ned, speed_mps: float = 1.0, dwell_s: float = 1.0):
        points = np.asarray(points_ned, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise ValueError("waypoints need at least two points of three coordinates")
        if speed_mps <= 0 or dwell_s < 0:
            raise ValueError("waypoint speed must be > 0 and dwell >= 0")
        self.points = points
        self.speed_mps = speed_mps
        self.segments = []
        t = dwell_s
        for a, b in zip(points[:-1], points[1:], strict=True):
            duration = max(0.5, rest_to_rest_duration_s(float(np.linalg.norm(b - a)), speed_mps))
            self.segments.append(SmoothMove(a, b, duration, t))
            t += duration + dwell_s
        self.duration_s = t

    @property
    def start_ned(self) -> np.ndarray:
        return self.points[0]

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        out = _still(t, self.points[0])
        for seg in self.segments:
            active = t >= seg.t_start_s
            part = seg.sample(t[active])
            for name in ("pos", "vel", "acc", "jerk"):
                getattr(out, name)[active] = getattr(part, name)
        return out


def eased_time(t, duration_s: float, ease_s: float) -> tuple[np.ndarray, ...]:
    """A segment clock σ(t) on [0, duration_s] that starts and ends at rest, with 3 derivatives.

    σ' ramps from 0 to 1 over ease_s (`ramped_phase`), stays 1, and ramps back to 0 over the
    last ease_s, so any trajectory flown on σ starts and ends with zero velocity, acceleration
    and jerk; σ runs from 0 to duration_s - ease_s.
    """
    t = np.clip(np.asarray(t, dtype=float), 0.0, duration_s)
    head = ramped_phase(t, 1.0, ease_s)
    tail = ramped_phase(duration_s - t, 1.0, ease_s)
    late = t > 0.5 * duration_s
    return (
        np.where(late, duration_s - ease_s - tail[0], head[0]),
        np.where(late, tail[1], head[1]),
        np.where(late, -tail[2], head[2]),
        np.where(late, tail[3], head[3]),
    )


@dataclass(frozen=True)
class Segment:
    """One part of a `Sequence`: `trajectory` flown from its own t = 0 for duration_s.

    ease_s > 0 flies it on `eased_time`, so one that does not start or end at rest (a helix,
    a figure-eight) joins its neighbours smoothly; 0 flies it as it is.
    """

    trajectory: object
    duration_s: float
    ease_s: float = 0.0
    name: str = ""

    def __post_init__(self):
        if not self.duration_s > 0 or not 0 <= 2 * self.ease_s <= self.duration_s:
            raise ValueError(
                f"segment {self.name!r}: need duration_s > 0 and 0 <= ease_s <= duration_s / 2"
            )

    def sample(self, t) -> TrajectorySample:
        """The trajectory at segment time t (eased), by the chain rule through σ(t)."""
        t = np.asarray(t, dtype=float)
        if self.ease_s == 0:
            return self.trajectory.sample(t)
        sigma, d1, d2, d3 = eased_time(t, self.duration_s, self.ease_s)
        s = self.trajectory.sample(sigma)
        vel, acc, jerk = chain_rule(s.vel, s.acc, s.jerk, d1[:, None], d2[:, None], d3[:, None])
        return TrajectorySample(s.pos, vel, acc, jerk, s.yaw, s.yaw_rate * d1)


class Sequence:
    """Segments flown one after another, each shifted in position to start where the last ended.

    At rest at `start_ned` before the first segment and at the last one's end after it;
    `yaw_rad` is added to every segment's heading.
    """

    def __init__(self, start_ned, segments, yaw_rad: float = 0.0):
        if not segments:
            raise ValueError("a sequence needs at least one segment")
        self.start_ned = np.asarray(start_ned, dtype=float)
        self.segments = tuple(segments)
        self.yaw_rad = yaw_rad
        starts, offsets = [], []
        t, here = 0.0, self.start_ned
        for seg in self.segments:
            ends = seg.sample(np.array([0.0, seg.duration_s]))
            starts.append(t)
            offsets.append(here - ends.pos[0])
            t += seg.duration_s
            here = ends.pos[1] + offsets[-1]
        self.start_s = tuple(starts)
        self._offsets = offsets
        self.duration_s = t
        self.end_ned = here
        self._end_yaw = float(ends.yaw[1]) + yaw_rad

    def span_s(self, name: str) -> tuple[float, float]:
        """(start, end) time of the first segment called name."""
        for seg, t0 in zip(self.segments, self.start_s, strict=True):
            if seg.name == name:
                return t0, t0 + seg.duration_s
        raise KeyError(name)

    def sample(self, t) -> TrajectorySample:
        t = np.asarray(t, dtype=float)
        out = _still(t, self.start_ned, self.yaw_rad)
        for seg, t0, offset in zip(self.segments, self.start_s, self._offsets, strict=True):
            active = (t >= t0) & (t < t0 + seg.duration_s)
            part = seg.sample(t[active] - t0)
            out.pos[active] = part.pos + offset
            for name in ("vel", "acc", "jerk", "yaw_rate"):
                getattr(out, name)[active] = getattr(part, name)
            out.yaw[active] = part.yaw + self.yaw_rad
        after = t >= self.duration_s
        out.pos[after], out.yaw[after] = self.end_ned, self._end_yaw
        return out


TAKEOFF_ALTITUDE_M = 1.0  # default height of the take-off above home, where a pattern starts
TAKEOFF_SPEED_MPS = 1.0  # peak climb speed of the take-off
SETTLE_S = 2.0  # hover after the take-off, before the pattern: where the hover thrust is learned
LANDING_SPEED_MPS = 0.75  # peak descent speed of the landing
LANDING_BELOW_M = 0.15  # the landing ends this far below the take-off point, to touch down
HELIX_RADIUS_M = 1.0
HELIX_PERIOD_S = 8.0
HELIX_CLIMB_MPS = 0.1
FIGURE8_PERIOD_S = 10.0


def landing_segment(from_ned, ground_z_ned: float) -> Segment:
    """A smooth vertical descent from from_ned to LANDING_BELOW_M below ground_z_ned."""
    start = np.asarray(from_ned, dtype=float)
    end = np.array([start[0], start[1], ground_z_ned + LANDING_BELOW_M])
    drop_m = max(0.0, end[2] - start[2])
    duration = max(0.5, rest_to_rest_duration_s(drop_m, LANDING_SPEED_MPS))
    return Segment(SmoothMove(start, end, duration), duration, name="landing")


def mission(
    pattern: list[Segment], home_ned, yaw_rad: float, takeoff_altitude_m: float
) -> Sequence:
    """Take off takeoff_altitude_m above home_ned, hover SETTLE_S ("settle"), fly the pattern
    from there, land below it."""
    home = np.asarray(home_ned, dtype=float)
    hover_point = home - np.array([0.0, 0.0, takeoff_altitude_m])
    climb_s = rest_to_rest_duration_s(takeoff_altitude_m, TAKEOFF_SPEED_MPS)
    takeoff = Segment(SmoothMove(home, hover_point, climb_s), climb_s, name="takeoff")
    settle = Segment(Hover(hover_point), SETTLE_S, name="settle")
    flown = Sequence(hover_point, pattern)
    segments = [takeoff, settle, *pattern, landing_segment(flown.end_ned, home[2])]
    return Sequence(home, segments, yaw_rad)
