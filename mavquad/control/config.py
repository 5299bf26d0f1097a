"""Every controller-side default in one place, the builders that turn them into objects, and
the controller-settings file (`load_controller_config`, examples/controller.toml)."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from mavquad.control.common import Weights
from mavquad.control.horizon import HorizonGrid
from mavquad.control.lqr import LQRController, OpenLoopController
from mavquad.control.mpc import BACKENDS, MPCController
from mavquad.core.dynamics import hover_wrench
from mavquad.core.linear import discrete_model
from mavquad.core.vehicle import Vehicle
from mavquad.estimation.kalman import (
    MEASURED_ALL,
    KalmanEstimator,
    NoiseLevels,
    PassThroughEstimator,
)
from mavquad.guard import GuardLimits
from mavquad.planning.feasibility import Limits

CONTROLLERS = ("mpc", "lqr")
# The MPC that plans the whole move, the default: DAQP on 2 + 18 x 0.1 s (tools/bench_mpc.py:
# within 0.1 % of the exact QP at a third of OSQP's median tick; tools/step_table.py: the raw
# step within every limit). The MPC before it: solver "osqp", horizon_step_s None (0.2 s ahead).
PLANNED_MOVE = {"solver": "daqp", "horizon_step_s": 0.1}


@dataclass(frozen=True)
class ControllerConfig:
    """How the offboard side controls: rate, model, controller, estimator."""

    controller: str = "mpc"
    rate_hz: float = 100.0
    # the MPC's grid (`mavquad.control.horizon`): `horizon` stages, the first
    # `horizon_fine_stages` one period each, the others `horizon_step_s` (rounded to whole
    # periods; None: one period, a uniform grid)
    horizon: int = 20
    horizon_step_s: float | None = PLANNED_MOVE["horizon_step_s"]
    horizon_fine_stages: int = 2
    # the MPC's QP backend: "daqp", "osqp" or "piqp" (`control.mpc`)
    solver: str = PLANNED_MOVE["solver"]
    solver_max_iter: int | None = None  # None: the backend's DEFAULT_MAX_ITER
    tilt_max_deg: float = 45.0
    floor_altitude_m: float = 0.0
    motor_lag_in_model: bool = True
    weights: Weights = field(default_factory=Weights)
    estimator: str = "kalman"  # "kalman" (offset-free) or "none" (the paper's plain MPC)
    noise: NoiseLevels = field(default_factory=NoiseLevels)
    measured: tuple[int, ...] = MEASURED_ALL
    yaw_return_s: float | None = 2.0
    guard: GuardLimits | None = field(default_factory=GuardLimits)  # None: unguarded
    # the solver's wall-clock limit per solve; past it the tick falls back.  Unbounded by
    # default: in process and in lockstep no deadline waits; `mavquad fly` in real time gives it
    # None, a share of the period (`mavquad.control.mpc.SOLVE_SHARE_OF_PERIOD`)
    solve_time_limit_s: float | None = math.inf

    def __post_init__(self):
        if self.controller not in (*CONTROLLERS, "openloop"):
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.estimator not in ("kalman", "none"):
            raise ValueError(f"estimator must be 'kalman' or 'none', got {self.estimator!r}")
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if not 0 < self.tilt_max_deg < 90:
            raise ValueError(f"tilt_max_deg must be in (0, 90), got {self.tilt_max_deg}")
        if self.solver not in BACKENDS:
            raise ValueError(f"solver must be one of {tuple(BACKENDS)}, got {self.solver!r}")
        if self.horizon_step_s is not None and not self.horizon_step_s >= self.dt_s / 2:
            raise ValueError(
                f"horizon_step_s must be at least one period ({self.dt_s} s) or None, "
                f"got {self.horizon_step_s}"
            )
        if self.horizon_fine_stages < 1:
            raise ValueError(f"horizon_fine_stages must be >= 1, got {self.horizon_fine_stages}")
        if self.solver_max_iter is not None and self.solver_max_iter < 1:
            raise ValueError(f"solver_max_iter must be >= 1 or None, got {self.solver_max_iter}")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def plan_limits(self) -> Limits:
        """What a plan may ask of the vehicle under this controller's tilt limit."""
        return Limits.below_tilt_limit(self.tilt_max_deg)

    @property
    def grid(self) -> HorizonGrid:
        """The MPC's prediction grid."""
        coarse_ticks = 1 if self.horizon_step_s is None else round(self.horizon_step_s / self.dt_s)
        return HorizonGrid.graded(self.horizon, self.horizon_fine_stages, coarse_ticks)

    def build_controller(self, vehicle: Vehicle):
        model = discrete_model(vehicle, self.dt_s, self.motor_lag_in_model)
        if self.controller == "mpc":
            return MPCController(
                vehicle,
                model,
                self.weights,
                self.grid,
                math.radians(self.tilt_max_deg),
                self.floor_altitude_m,
                max_iter=self.solver_max_iter,
                solve_time_limit_s=self.solve_time_limit_s,
                solver=self.solver,
            )
        if self.controller == "lqr":
            return LQRController(vehicle, model, self.weights)
        return OpenLoopController(vehicle)

    def build_estimator(self, vehicle: Vehicle, initial_state: np.ndarray):
        model = discrete_model(vehicle, self.dt_s, self.motor_lag_in_model)
        if self.estimator == "none":
            estimator = PassThroughEstimator(vehicle, model, initial_state, hover_wrench(vehicle))
        else:
            estimator = KalmanEstimator(
                vehicle, model, self.noise, self.measured, initial_state, hover_wrench(vehicle)
            )
        return estimator


class ControllerConfigError(ValueError):
    """A controller-settings file that cannot be flown: one line per mistake."""


# The file's tables, each a frozen dataclass of plain numbers; "guard = false" flies unguarded
_TABLES = {"weights": Weights, "noise": NoiseLevels, "guard": GuardLimits}
# Top-level keys and what each takes; the rest of ControllerConfig is not the file's
_KINDS = {
    "controller": "a name",
    "rate_hz": "a number",
    "horizon": "an integer",
    "horizon_step_s": "a number or none",
    "horizon_fine_stages": "an integer",
    "solver": "a name",
    "solver_max_iter": "an integer or none",
    "tilt_max_deg": "a number",
    "floor_altitude_m": "a number",
    "motor_lag_in_model": "a boolean",
    "estimator": "a name",
    "yaw_return_s": "a number or none",
    "solve_time_limit_s": "a number or none",
}
_CHOICES = {"controller": CONTROLLERS, "solver": tuple(BACKENDS), "estimator": ("kalman", "none")}


def _fits(value, kind: str) -> bool:
    """Whether a TOML value is of `kind` ("none" stands for Python's None)."""
    if kind.endswith(" or none") and value == "none":
        return True
    kind = kind.removesuffix(" or none").split()[-1]
    if kind == "boolean":
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if kind == "integer":
        return isinstance(value, int)
    if kind == "number":
        return isinstance(value, int | float) and not math.isnan(value)
    return isinstance(value, str)


def load_controller_config(path: str | Path, base: ControllerConfig | None = None):
    """The ControllerConfig a settings file describes: `base` (default: the defaults) with
    the file's keys over it. Every key is checked before any is used; all mistakes are
    reported together, one line each, naming the file and the key (ControllerConfigError)."""
    where = f"controller settings {path}"
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ControllerConfigError(f"{where}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ControllerConfigError(f"{where}: not TOML: {exc}") from None
    mistakes, settings = [], {}
    for key, value in data.items():
        if key in _TABLES:
            table = _table(where, key, value, mistakes)
            if table is not None or value is False:
                settings[key] = table
        elif key not in _KINDS:
            known = ", ".join([*_KINDS, *_TABLES])
            mistakes.append(f"{where}: unknown key {key!r} (known: {known})")
        elif not _fits(value, _KINDS[key]):
            mistakes.append(f"{where}: {key} must be {_KINDS[key]}, got {value!r}")
        elif key in _CHOICES and value not in _CHOICES[key]:
            mistakes.append(f"{where}: {key} must be one of {_CHOICES[key]}, got {value!r}")
        else:
            settings[key] = None if value == "none" else value
    if not mistakes:
        try:
            return replace(base or ControllerConfig(), **settings)
        except ValueError as exc:
            mistakes.append(f"{where}: {exc}")
    raise ControllerConfigError("\n".join(mistakes))


def _table(where: str, key: str, value, mistakes: list[str]):
    """One [table] of the file as its dataclass, or None with its mistakes noted."""
    cls = _TABLES[key]
    if key == "guard" and value is False:
        return None
    if not isinstance(value, dict):
        mistakes.append(f"{where}: {key} must be a table [{key}], got {value!r}")
        return None
    names = [f.name for f in fields(cls)]
    found = len(mistakes)
    for name, entry in value.items():
        if name not in names:
            mistakes.append(f"{where}: unknown key {key}.{name} (known: {', '.join(names)})")
        elif not _fits(entry, "number"):
            mistakes.append(f"{where}: {key}.{name} must be a number, got {entry!r}")
    if len(mistakes) > found:
        return None
    try:
        return cls(**value)
    except ValueError as exc:
        mistakes.append(f"{where}: [{key}] {exc}")
        return None
