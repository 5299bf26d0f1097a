"""Wind models for the SITL plant: each exposes ``velocity_ned(t) -> (n, e, d)`` in m/s.

The interface mirrors RotorPy's wind template: a model is any object with a
``velocity_ned(t: float) -> tuple[float, float, float]`` method, called with a
non-decreasing simulated time ``t`` in seconds. Hot paths use plain floats and
``math`` because the physics calls them at 1 kHz in pure Python.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import scipy.linalg

FT_TO_M = 0.3048
_ZERO = (0.0, 0.0, 0.0)
_NOISE_BLOCK = 1024  # white-noise samples drawn per rng call, to keep the rng off the hot path
_TIME_EPS_S = 1e-9  # tolerance so accumulated float time k*dt still lands on sample k


class WindModel(Protocol):
    """Structural type of a wind model, so the physics can accept any plug-in."""

    def velocity_ned(self, t: float) -> tuple[float, float, float]:
        """Return the wind velocity in NED, m/s, at simulated time t, s."""
        ...


def _finite(name: str, value: Any) -> float:
    """Return value as a float, rejecting non-numbers and non-finite values."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _non_negative(name: str, value: Any) -> float:
    """Return value as a finite float that is >= 0."""
    x = _finite(name, value)
    if x < 0.0:
        raise ValueError(f"{name} must be >= 0, got {x!r}")
    return x


def _positive(name: str, value: Any) -> float:
    """Return value as a finite float that is > 0."""
    x = _finite(name, value)
    if x <= 0.0:
        raise ValueError(f"{name} must be > 0, got {x!r}")
    return x


def _vec3(name: str, value: Any) -> tuple[float, float, float]:
    """Return value as a 3-tuple of finite floats."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise ValueError(f"{name} must be a sequence of 3 numbers, got {value!r}")
    if len(value) != 3:
        raise ValueError(f"{name} must have 3 elements, got {len(value)}")
    x, y, z = (_finite(f"{name}[{i}]", v) for i, v in enumerate(value))
    return (x, y, z)


def _seed(name: str, value: Any) -> int:
    """Return value as a non-negative int seed for numpy.random.default_rng."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


class NoWind:
    """Still air, the default when no wind is configured."""

    def velocity_ned(self, t: float) -> tuple[float, float, float]:
        """Return zero wind."""
        return _ZERO


class ConstantWind:
    """Steady uniform wind, the mean-wind part of a composite.

    With rise_s > 0 it builds up from calm along a half cosine over that time (a wind that
    arrives, instead of a step no real airframe meets), then stays constant.
    """

    def __init__(self, velocity_ned: Sequence[float], rise_s: float = 0.0) -> None:
        self._v = _vec3("velocity_ned", velocity_ned)
        if not (math.isfinite(rise_s) and rise_s >= 0):
            raise ValueError(f"rise_s must be >= 0, got {rise_s}")
        self._rise_s = rise_s

    def velocity_ned(self, t: float) -> tuple[float, float, float]:
        """Return the wind vector at time t, m/s NED."""
        if t >= self._rise_s:
            return self._v
        k = 0.5 * (1.0 - math.cos(math.pi * max(t, 0.0) / self._rise_s))
        return (k * self._v[0], k * self._v[1], k * self._v[2])


class DiscreteGust:
    """MIL-F-8785C "1-cosine" discrete gust: v = A/2 (1 - cos(2 pi (t - start)/duration))."""

    def __init__(self, start_s: float, duration_s: float, amplitude_ned: Sequence[float]) -> None:
        self._start = _finite("start_s", start_s)
        self._duration = _positive("duration_s", duration_s)
        self._end = self._start + self._duration
        self._half_amp = tuple(0.5 * a for a in _vec3("amplitude_ned", amplitude_ned))
        self._omega = 2.0 * math.pi / self._duration

    def velocity_ned(self, t: float) -> tuple[float, float, float]:
        """Return the gust velocity, m/s NED: peak A at mid-window, 0 outside the window."""
        if t < self._start or t >= self._end:
            return _ZERO
        s = 1.0 - math.cos(self._omega * (t - self._start))
        an, ae, ad = self._half_amp
        return (an * s, ae * s, ad * s)


class CompositeWind:
    """Sum of wind components, e.g. ConstantWind + DrydenTurbulence + DiscreteGust."""

    def __init__(self, *models: WindModel) -> None:
        self.models = models
        self._fns = tuple(m.velocity_ned for m in models)

    def velocity_ned(self, t: float) -> tuple[float, float, float]:
        """Return the component-wise sum of all models' winds, m/s NED."""
        n = e = d = 0.0
        for fn in self._fns:
            a, b, c = fn(t)
            n += a
            e += b
            d += c
        return (n, e, d)


def _discretize(
    a: np.ndarray, b: np.ndarray, period_s: float, intensity: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretization of x' = A x + B n, E[n(t) n(s)] = intensity delta(t - s).

    Returns (Phi, chol(Qd), chol(P)): Phi = e^{A T}, Qd = intensity * int_0^T e^{A tau} B B^T
    e^{A^T tau} dtau, P the stationary covariance (A P + P A^T + Q = 0). Sampling
    x_{k+1} = Phi x_k + chol(Qd) z_k with z_k ~ N(0, I) reproduces the continuous process
    exactly at the sample instants, so the discrete output variance equals the continuous one
    for any sample period. Van Loan's method is applied on a sub-step h with |A h| <= 1 (its
    e^{-A h} block overflows for h >> the time constant) and doubled up with
    Qd(2h) = Qd(h) + Phi(h) Qd(h) Phi(h)^T.
    """
    n = a.shape[0]
    q = intensity * (b @ b.T)
    doublings = max(0, math.ceil(math.log2(np.linalg.norm(a, 1) * period_s)))
    h = period_s / 2**doublings
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a
    m[:n, n:] = q
    m[n:, n:] = a.T
    e = scipy.linalg.expm(m * h)
    phi = e[n:, n:].T
    qd = phi @ e[:n, n:]
    for _ in range(doublings):
        qd = qd + phi @ qd @ phi.T
        phi = phi @ phi
    qd = 0.5 * (qd + qd.T)
    p = scipy.linalg.solve_continuous_lyapunov(a, -q)
    p = 0.5 * (p + p.T)
    return phi, np.linalg.cholesky(qd), np.linalg.cholesky(p)


class _FirstOrderFilter:
    """Sampled Dryden longitudinal filter H(s) = K / (1 + tau s) in plain floats."""

    def __init__(
        self, gain: float, tau_s: float, period_s: float, intensity: float, x0_noise: float
    ) -> None:
        a = np.array([[-1.0 / tau_s]])
        b = np.array([[1.0]])
        phi, lq, lp = _discretize(a, b, period_s, intensity)
        self._phi = float(phi[0, 0])
        self._lq = float(lq[0, 0])
        self._c = gain / tau_s
        self._x = float(lp[0, 0]) * x0_noise

    def step(self, z0: float) -> float:
        """Advance one sample with unit normal z0 and return the output, m/s."""
        self._x = self._phi * self._x + self._lq * z0
        return self._c * self._x

    def output(self) -> float:
        """Return the current output, m/s."""
        return self._c * self._x


class _SecondOrderFilter:
    """Sampled Dryden lateral/vertical filter K (1 + sqrt3 tau s) / (1 + tau s)^2 in floats."""

    def __init__(
        self,
        gain: float,
        tau_s: float,
        period_s: float,
        intensity: float,
        x0_noise: tuple[float, float],
    ) -> None:
        # Controllable canonical form of K (sqrt3 tau s + 1) / tau^2 / (s^2 + 2 s/tau + 1/tau^2).
        a = np.array([[0.0, 1.0], [-1.0 / tau_s**2, -2.0 / tau_s]])
        b = np.array([[0.0], [1.0]])
        phi, lq, lp = _discretize(a, b, period_s, intensity)
        self._p11, self._p12, self._p21, self._p22 = (float(v) for v in phi.ravel())
        self._l11, self._l21, self._l22 = float(lq[0, 0]), float(lq[1, 0]), float(lq[1, 1])
        self._c1 = gain / tau_s**2
        self._c2 = gain * math.sqrt(3.0) / tau_s
        x0 = lp @ np.asarray(x0_noise)
        self._x1, self._x2 = float(x0[0]), float(x0[1])

    def step(self, z0: float, z1: float) -> float:
        """Advance one sample with unit normals z0, z1 and return the output, m/s."""
        x1, x2 = self._x1, self._x2
        self._x1 = self._p11 * x1 + self._p12 * x2 + self._l11 * z0
        self._x2 = self._p21 * x1 + self._p22 * x2 + self._l21 * z0 + self._l22 * z1
        return self._c1 * self._x1 + self._c2 * self._x2

    def output(self) -> float:
        """Return the current output, m/s."""
        return self._c1 * self._x1 + self._c2 * self._x2


class DrydenTurbulence:
    """Dryden turbulence, MIL-F-8785C / MIL-HDBK-1797 low-altitude model (h < 1000 ft).

    Intensities: sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4,
    with h in feet clamped to the model's 10..1000 ft range. ``mean_wind_speed_mps`` is taken
    as W20, the wind speed at the 20 ft reference height (no profile correction is applied).
    Scales: L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 (feet, converted to metres).

    Taylor's frozen-turbulence hypothesis turns the spatial spectra into time spectra using
    the airspeed V; a multirotor holding station sees V = mean wind speed, floored at
    1 m/s so that the time constants L/V stay finite in calm air.

    Forming filters (unit white noise in the spec's one-sided rad/s PSD convention, i.e. a
    continuous white noise of intensity pi, which makes the output variance exactly sigma^2):
    H_u = sigma_u sqrt(2 L_u/(pi V)) / (1 + L_u/V s) and
    H_v = sigma_v sqrt(L_v/(pi V)) (1 + sqrt3 L_v/V s) / (1 + L_v/V s)^2, same for w.
    Each is discretized exactly (see ``_discretize``), started from its stationary
    distribution, advanced every ``sample_period_s`` and held in between.

    Axes: u along ``direction_rad``, the heading (rad, clockwise from north) the mean wind
    blows toward; v horizontal crosswind, 90 deg clockwise (to the right) of u; w down. The
    output excludes the mean wind: compose with ConstantWind for mean plus turbulence.
    ``sigma_uvw_mps`` replaces the spec intensities; ``sigma_scale`` multiplies whichever
    intensities are used.
    """

    def __init__(
        self,
        mean_wind_speed_mps: float,
        altitude_m: float = 10.0,
        *,
        direction_rad: float = 0.0,
        sigma_scale: float = 1.0,
        sigma_uvw_mps: Sequence[float] | None = None,
        seed: int = 0,
        sample_period_s: float = 0.01,
    ) -> None:
        w20 = _non_negative("mean_wind_speed_mps", mean_wind_speed_mps)
        altitude = _positive("altitude_m", altitude_m)
        heading = _finite("direction_rad", direction_rad)
        scale = _non_negative("sigma_scale", sigma_scale)
        self._period = _positive("sample_period_s", sample_period_s)
        rng = np.random.default_rng(_seed("seed", seed))

        h_ft = min(max(altitude / FT_TO_M, 10.0), 1000.0)
        k = 0.177 + 0.000823 * h_ft
        self.length_scales_m = (h_ft / k**1.2 * FT_TO_M,) * 2 + (h_ft * FT_TO_M,)
        if sigma_uvw_mps is None:
            sigma_w = 0.1 * w20
            sigma_u = sigma_w / k**0.4
            base = (sigma_u, sigma_u, sigma_w)
        else:
            base = tuple(
                _non_negative(f"sigma_uvw_mps[{i}]", s)
                for i, s in enumerate(_vec3("sigma_uvw_mps", sigma_uvw_mps))
            )
        self.sigma_uvw_mps = tuple(scale * s for s in base)
        self.airspeed_mps = max(w20, 1.0)

        (lu, lv, lw), (su, sv, sw), v = self.length_scales_m, self.sigma_uvw_mps, self.airspeed_mps
        x0 = rng.standard_normal(5).tolist()
        self._u = _FirstOrderFilter(
            su * math.sqrt(2.0 * lu / (math.pi * v)), lu / v, self._period, math.pi, x0[0]
        )
        self._v = _SecondOrderFilter(
            sv * math.sqrt(lv / (math.pi * v)), lv / v, self._period, math.pi, (x0[1], x0[2])
        )
        self._w = _SecondOrderFilter(
            sw * math.sqrt(lw / (math.pi * v)), lw / v, self._period, math.pi, (x0[3], x0[4])
        )
        self._cos, self._sin = math.cos(heading), math.sin(heading)
        self._rng = rng
        self._noise: list[list[float]] = []
        self._noise_i = 0
        self._k = 0
        self._next_t = self._period - _TIME_EPS_S
        self._out = self._rotate(self._u.output(), self._v.output(), self._w.output())

    def _rotate(self, u: float, v: float, w: float) -> tuple[float, float, float]:
        """Rotate (u along-wind, v crosswind-right, w down) into NED."""
        c, s = self._cos, self._sin
        return (c * u - s * v, s * u + c * v, w)

    def _step(self) -> None:
        """Advance all three filters by one sample period."""
        if self._noise_i == len(self._noise):
            self._noise = self._rng.standard_normal((_NOISE_BLOCK, 5)).tolist()
            self._noise_i = 0
        z0, z1, z2, z3, z4 = self._noise[self._noise_i]
        self._noise_i += 1
        self._k += 1
        self._next_t = (self._k + 1) * self._period - _TIME_EPS_S
        self._out = self._rotate(self._u.step(z0), self._v.step(z1, z2), self._w.step(z3, z4))

    def velocity_ned(self, t: float) -> tuple[float, float, float]:
        """Return the turbulence velocity, m/s NED, held from the latest sample at or before t."""
        while t >= self._next_t:
            self._step()
        return self._out


_DRYDEN_KEYS = frozenset(
    {
        "mean_wind_speed_mps",
        "altitude_m",
        "direction_rad",
        "sigma_scale",
        "sigma_uvw_mps",
        "seed",
        "sample_period_s",
    }
)
_GUST_KEYS = frozenset({"start_s", "duration_s", "amplitude_ned"})
_TOP_KEYS = frozenset({"constant_ned", "gust", "dryden"})


def _check_keys(
    section: str, mapping: Any, allowed: frozenset[str], required: frozenset[str] = frozenset()
) -> None:
    """Raise ValueError naming the first unknown or missing key of a config section."""
    if not isinstance(mapping, Mapping):
        raise ValueError(f"{section} must be a mapping, got {type(mapping).__name__}")
    for key in mapping:
        if key not in allowed:
            raise ValueError(f"{section}: unknown key {key!r} (allowed: {sorted(allowed)})")
    missing = sorted(required - mapping.keys())
    if missing:
        raise ValueError(f"{section}: missing key {missing[0]!r}")


def wind_from_config(mapping: Mapping[str, Any]) -> WindModel:
    """Build a wind model from a plain dict (e.g. a parsed TOML table); empty -> NoWind.

    Keys (all optional): ``constant_ned`` [n, e, d] m/s; ``gust`` {start_s, duration_s,
    amplitude_ned}; ``dryden`` {mean_wind_speed_mps, altitude_m, direction_rad, sigma_scale,
    sigma_uvw_mps, seed, sample_period_s}. Dryden's ``mean_wind_speed_mps`` and
    ``direction_rad`` default to the horizontal speed and heading of ``constant_ned`` so
    the turbulence is shaped by the configured mean wind. Bad input raises ValueError.
    """
    _check_keys("wind config", mapping, _TOP_KEYS)
    models: list[WindModel] = []
    mean = (0.0, 0.0, 0.0)
    if "constant_ned" in mapping:
        mean = _vec3("wind config: constant_ned", mapping["constant_ned"])
        models.append(ConstantWind(mean))
    if "dryden" in mapping:
        section = mapping["dryden"]
        _check_keys("wind config: dryden", section, _DRYDEN_KEYS)
        kwargs = {
            "mean_wind_speed_mps": math.hypot(mean[0], mean[1]),
            "direction_rad": math.atan2(mean[1], mean[0]),
        } | dict(section)
        try:
            models.append(DrydenTurbulence(**kwargs))
        except ValueError as err:
            raise ValueError(f"wind config: dryden.{err}") from err
    if "gust" in mapping:
        section = mapping["gust"]
        _check_keys("wind config: gust", section, _GUST_KEYS, required=_GUST_KEYS)
        try:
            models.append(DiscreteGust(**section))
        except ValueError as err:
            raise ValueError(f"wind config: gust.{err}") from err
    if not models:
        return NoWind()
    return models[0] if len(models) == 1 else CompositeWind(*models)
