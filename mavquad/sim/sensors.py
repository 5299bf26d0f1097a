"""Sensor noise for the SITL plant: Gaussian errors on the 12-element state the vehicle reports.

State layout: [x, y, z, roll, pitch, yaw, vx, vy, vz, p, q, r] — NED position m, ZYX Euler
angles rad, NED velocity m/s, body FRD rates rad/s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from mavquad.core.frames import wrap_angle

STATE_SIZE = 12
YAW_INDEX = 5
_KEYS = ("sigma_position_m", "sigma_velocity_mps", "sigma_attitude_rad", "sigma_rate_radps")


def _sigma(name: str, value: Any) -> float:
    """Return value as a float standard deviation, rejecting non-numbers, NaN/inf and < 0."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return float(value)


class SensorNoise:
    """Independent Gaussian noise per state component, seeded so a run is reproducible."""

    def __init__(
        self,
        sigma_position_m: float = 0.0,
        sigma_velocity_mps: float = 0.0,
        sigma_attitude_rad: float = 0.0,
        sigma_rate_radps: float = 0.0,
        seed: int = 0,
    ) -> None:
        sp, sv, sa, sr = (
            _sigma(k, v)
            for k, v in zip(
                _KEYS,
                (sigma_position_m, sigma_velocity_mps, sigma_attitude_rad, sigma_rate_radps),
                strict=True,
            )
        )
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.sigmas = np.repeat([sp, sa, sv, sr], 3)
        self._rng = np.random.default_rng(int(seed))

    @classmethod
    def from_config(cls, mapping: Mapping[str, Any]) -> SensorNoise:
        """Build from a plain dict with any of the constructor's keyword names; empty -> exact."""
        if not isinstance(mapping, Mapping):
            raise ValueError(f"sensor config must be a mapping, got {type(mapping).__name__}")
        allowed = (*_KEYS, "seed")
        for key in mapping:
            if key not in allowed:
                raise ValueError(f"sensor config: unknown key {key!r} (allowed: {list(allowed)})")
        try:
            return cls(**mapping)
        except ValueError as err:
            raise ValueError(f"sensor config: {err}") from err

    def measure(self, state: Any) -> np.ndarray:
        """Return a noisy copy of the 12-element state, yaw wrapped to (-pi, pi]."""
        x = np.asarray(state, dtype=float)
        if x.shape != (STATE_SIZE,):
            raise ValueError(f"state must have shape ({STATE_SIZE},), got {x.shape}")
        y = x + self.sigmas * self._rng.standard_normal(STATE_SIZE)
        y[YAW_INDEX] = wrap_angle(float(y[YAW_INDEX]))
        return y
