"""Flight time series as CSV: one header line of column names, one row per control tick.

Columns (LOG_COLUMNS): t (s); x, y, z (m, NED, z down: altitude is -z);
roll, pitch, yaw (rad, ZYX Euler, body FRD vs NED); vx, vy, vz (m/s, NED); p, q, r (rad/s,
body FRD); x_ref, y_ref, z_ref (m, NED), yaw_ref (rad); m1..m4 (rotor thrust commands,
share of each rotor's maximum thrust, 0..1); thrust_n (N), tau_x, tau_y, tau_z (N·m): the
commanded wrench; force_x_hat.. (N, NED): the estimated external force; solve_ms (ms);
fallback, saturated (0/1); daemons add tick_late_ms.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from mavquad.core.dynamics import STATE_NAMES

LOG_COLUMNS = (
    ("t", *STATE_NAMES, "x_ref", "y_ref", "z_ref", "yaw_ref", "m1", "m2", "m3", "m4")
    + ("thrust_n", "tau_x", "tau_y", "tau_z", "force_x_hat", "force_y_hat", "force_z_hat")
    + ("solve_ms", "fallback", "saturated")
)


def reference_below_ground(log: dict, ground_z_ned: float | None) -> np.ndarray:
    """Ticks whose position reference lies below the ground (z_ref deeper than ground_z_ned,
    NED): a landing's reference ends under the ground to press the vehicle onto it, and the
    error there is the ground's, not the controller's.  All False without a ground or z_ref."""
    if ground_z_ned is None or "z_ref" not in log:
        return np.zeros(len(log.get("t", ())), dtype=bool)
    return np.asarray(log["z_ref"], dtype=float) > ground_z_ned


class Phase(NamedTuple):
    """A named span of a flight (take-off, the pattern, landing ...; s, on the log's clock)."""

    name: str
    start_s: float
    end_s: float


def write_csv(path: str | Path, log: dict[str, np.ndarray]) -> Path:
    """Write a log to CSV with a header; returns the path."""
    path = Path(path)
    names = list(log)
    table = np.column_stack([np.asarray(log[n], dtype=float) for n in names])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
    return path


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a CSV written by write_csv (or a daemon) back into columns."""
    path = Path(path)
    with path.open() as f:
        names = f.readline().strip().split(",")
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if table.size == 0:
        return {n: np.zeros(0) for n in names}
    return {n: table[:, i] for i, n in enumerate(names)}
