"""Flight-quality metrics computed from a logged flight time series.

A log is a mapping of equal-length 1-D numpy columns (see the column list in the
project docs: ``t``, ``x``..``z`` NED metres, ``*_ref``, ``roll``/``pitch``/``yaw`` rad,
``m1``..``m4`` normalised thrust, ``solve_ms``, ``fallback``, ``saturated`` ...).
Any column may be absent; the metrics that need it are then ``None``.

Conventions:

* Positions stay in NED. Step metrics for ``z`` are computed on the NED value itself
  (a climb of 1 m is a step from 0 to -1); the step math is sign-agnostic, so rise,
  settle and overshoot equal the ones of the altitude ``-z``.
* ``control_energy`` is the integral of the summed squared normalised motor commands,
  ``∫ Σ m_i² dt``, in units of (normalised thrust)²·s: four motors held at 0.5 for 10 s
  give 10.0. It compares effort between controllers on the same vehicle, not joules.
* Every returned value is a plain Python ``float``/``int``/``bool``/``None`` so results
  can be written straight to JSON.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from mavquad.analysis.flightlog import reference_below_ground
from mavquad.core.frames import tilt_rad, turn_xy_pairs

Log = Mapping[str, np.ndarray]

POS_AXES = ("x", "y", "z")
MOTORS = ("m1", "m2", "m3", "m4")
SETTLE_BAND = 0.02


def _opt_float(value: float | None) -> float | None:
    """Convert a numpy scalar to a plain float, keeping None (for JSON output)."""
    return None if value is None else float(value)


def _has(log: Log, *names: str) -> bool:
    """Tell whether every named column is present in the log."""
    return all(name in log for name in names)


def _crossing_time(t: np.ndarray, s: np.ndarray, level: float) -> float | None:
    """First time s reaches level from below, linearly interpolated; None if never."""
    above = np.nonzero(s >= level)[0]
    if above.size == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(t[0])
    frac = (level - s[i - 1]) / (s[i] - s[i - 1])
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def _settle_time(t: np.ndarray, s: np.ndarray) -> float | None:
    """Time from t[0] after which s stays within the 2 % band around 1; None if never."""
    outside = np.nonzero(np.abs(s - 1.0) > SETTLE_BAND)[0]
    if outside.size == 0:
        return 0.0
    k = int(outside[-1])
    if k == s.size - 1:
        return None
    edge = 1.0 + SETTLE_BAND if s[k] > 1.0 else 1.0 - SETTLE_BAND
    frac = (edge - s[k]) / (s[k + 1] - s[k])
    return float(t[k] + frac * (t[k + 1] - t[k]) - t[0])


def _no_step() -> dict:
    """Step metrics for a step that cannot be measured (zero size or missing data)."""
    return {"rise_s": None, "settle_s": None, "overshoot_pct": None}


def step_response(t: np.ndarray, y: np.ndarray, y0: float, y_final: float) -> dict:
    """Rise (10-90 %), 2 % settle time and overshoot of a step y0 -> y_final, any sign."""
    step = float(y_final) - float(y0)
    if step == 0.0 or np.size(t) == 0:
        return _no_step()
    t = np.asarray(t, dtype=float)
    s = (np.asarray(y, dtype=float) - y0) / step
    t10 = _crossing_time(t, s, 0.1)
    t90 = _crossing_time(t, s, 0.9)
    rise = None if t10 is None or t90 is None else t90 - t10
    return {
        "rise_s": rise,
        "settle_s": _settle_time(t, s),
        "overshoot_pct": float(max(0.0, (np.max(s) - 1.0) * 100.0)),
    }


def _error_vectors(log: Log) -> np.ndarray | None:
    """Position minus reference as an (N, 3) NED array; None without position/reference."""
    if not _has(log, *POS_AXES, *(f"{a}_ref" for a in POS_AXES)):
        return None
    return np.column_stack([np.asarray(log[a]) - np.asarray(log[f"{a}_ref"]) for a in POS_AXES])


def _tracking_errors(log: Log, after_s: float, ground_z_ned: float | None) -> dict:
    """3-D and per-axis RMS and max position error over t >= after_s, the ticks whose reference
    lies below the ground at ground_z_ned left out (`reference_below_ground`)."""
    err = _error_vectors(log)
    if err is not None:
        err = err[(np.asarray(log["t"]) >= after_s) & ~reference_below_ground(log, ground_z_ned)]
    if err is None or err.size == 0:
        return {"rmse_m": None, "rmse_axis_m": dict.fromkeys(POS_AXES), "max_error_m": None}
    norm = np.linalg.norm(err, axis=1)
    return {
        "rmse_m": float(np.sqrt(np.mean(norm**2))),
        "rmse_axis_m": {a: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, a in enumerate(POS_AXES)},
        "max_error_m": float(np.max(norm)),
    }


def _max_tilt_deg(log: Log) -> float | None:
    """Largest angle between body z and world z, acos(cos roll cos pitch), in degrees."""
    if not _has(log, "roll", "pitch") or np.size(log["roll"]) == 0:
        return None
    return float(np.degrees(np.max(tilt_rad(np.asarray(log["roll"]), np.asarray(log["pitch"])))))


def _tick_count(log: Log, name: str) -> int | None:
    """Number of ticks on which a 0/1 flag column is set; None if the column is absent."""
    return int(np.count_nonzero(np.asarray(log[name]))) if name in log else None


FULL_THRUST_SHARE = 0.999  # a rotor command this close to its maximum is at its limit


def _full_thrust_ticks(log: Log) -> int | None:
    """Ticks on which some rotor was commanded at its full thrust (m1..m4 shares); a plan on
    the limit counts, as a command clipped to it does."""
    if not all(f"m{i}" in log for i in range(1, 5)):
        return None
    shares = np.column_stack([np.asarray(log[f"m{i}"]) for i in range(1, 5)])
    return int(np.count_nonzero(np.any(shares >= FULL_THRUST_SHARE, axis=1)))


def percentile_stats(values, percentiles=(50, 99)) -> dict:
    """{"p50": …, "p99": …, "max": …} of the finite values (None for each if there are none)."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    keys = [f"p{q:g}" for q in percentiles]
    if values.size == 0:
        return dict.fromkeys([*keys, "max"])
    stats = {key: float(np.percentile(values, q)) for key, q in zip(keys, percentiles, strict=True)}
    return {**stats, "max": float(np.max(values))}


def _solve_stats(log: Log) -> dict:
    """Median, 99th percentile and max controller compute time (ms), ignoring NaN ticks."""
    return percentile_stats(log.get("solve_ms", []))


def _control_energy(log: Log) -> float | None:
    """Trapezoidal integral of the summed squared normalised motor commands over time."""
    if not _has(log, *MOTORS):
        return None
    power = np.sum([np.asarray(log[m], dtype=float) ** 2 for m in MOTORS], axis=0)
    return float(np.trapezoid(power, np.asarray(log["t"], dtype=float)))


def _axis_step(log: Log, axis: str) -> dict:
    """Step metrics of one axis against its reference, timed from the reference's first move."""
    ref_name = f"{axis}_ref"
    if not _has(log, axis, ref_name) or np.size(log[ref_name]) == 0:
        return _no_step()
    ref = np.asarray(log[ref_name], dtype=float)
    moved = np.nonzero(ref != ref[0])[0]
    start = int(moved[0]) if moved.size else 0
    t = np.asarray(log["t"], dtype=float)[start:]
    return step_response(t, np.asarray(log[axis], dtype=float)[start:], ref[0], ref[-1])


def _tilt_exceeded(max_tilt_deg: float | None, limit_deg: float | None) -> bool | None:
    """Whether the flight tilted beyond the vehicle limit; None if either is unknown."""
    if max_tilt_deg is None or limit_deg is None:
        return None
    return bool(max_tilt_deg > limit_deg)


def flight_metrics(
    log: Log,
    vehicle_tilt_limit_deg: float | None = None,
    step_axes: Sequence[str] | None = None,
    rmse_after_s: float = 0.0,
    heading_rad: float = 0.0,
    ground_z_ned: float | None = None,
) -> dict:
    """Summarise tracking, attitude, actuator and compute metrics of one flight log.

    Position axes are those of the heading frame of heading_rad (x along it, y to its right;
    north and east at 0).  Tracking errors use samples with t >= rmse_after_s, and with
    ground_z_ned (the ground's z, NED) not those whose reference lies below the ground.  With
    step_axes (e.g. ("x", "y", "z")) a ``step`` entry holds step_response per axis, from the
    first to the last reference value, timed from the first tick whose reference differs from
    the initial one (t[0] if none does); ``z`` stays NED, see the module docstring.
    """
    if heading_rad:
        log = dict(log)
        for x, y in (("x", "y"), ("x_ref", "y_ref")):
            turned = turn_xy_pairs(np.column_stack([log[x], log[y]]), (0,), -heading_rad)
            log[x], log[y] = turned[:, 0], turned[:, 1]
    t = np.asarray(log["t"], dtype=float)
    max_tilt = _max_tilt_deg(log)
    metrics = {
        **_tracking_errors(log, rmse_after_s, ground_z_ned),
        "max_tilt_deg": max_tilt,
        "tilt_limit_deg": _opt_float(vehicle_tilt_limit_deg),
        "tilt_limit_exceeded": _tilt_exceeded(max_tilt, vehicle_tilt_limit_deg),
        "motor_saturation_ticks": _tick_count(log, "saturated"),  # commands the mixer clipped
        "full_thrust_ticks": _full_thrust_ticks(log),  # commanded at full thrust, clipped or not
        "fallback_ticks": _tick_count(log, "fallback"),
        "solve_ms": _solve_stats(log),
        "control_energy": _control_energy(log),
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
    }
    if step_axes is not None:
        metrics["step"] = {axis: _axis_step(log, axis) for axis in step_axes}
    return metrics


def steady_state_error_m(log: Log, last_s: float) -> float | None:
    """Mean 3-D position error magnitude over the final last_s seconds (e.g. under wind)."""
    err = _error_vectors(log)
    t = np.asarray(log["t"], dtype=float)
    if err is None or t.size == 0:
        return None
    mask = t >= t[-1] - last_s
    return float(np.mean(np.linalg.norm(err[mask], axis=1)))
