"""One campaign flight: the spec and the drawn parameters become an experiment `Run` (the same
tick as `mavquad experiment`), flown in process with the guard on (or, with --over-mavlink, a
`mavquad-sitl` + `mavquad fly` pair: `over_mavlink`), summed up as one flat row.

Telemetry delay is the runner's measurement delay (compensated by the estimator, as `mavquad
fly` does); loss drops telemetry samples at random, the tick predicting through the gaps.
Commands are never lost or late in process: that needs the MAVLink link.
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import replace
from functools import cache

import numpy as np

from mavquad.analysis.campaign.draws import draw_parameters, loss_generator, stream_seed
from mavquad.analysis.campaign.over_mavlink import fly_pair
from mavquad.analysis.campaign.spec import QUANTITIES, Spec
from mavquad.analysis.experiments import Run, experiment_runs, fly_run
from mavquad.control.config import ControllerConfig
from mavquad.core.vehicle import Vehicle, load_vehicle
from mavquad.planning.heading import Turned
from mavquad.planning.trajectories import Segment, Sequence
from mavquad.sim.rotorpy_plant import RotorPyBody
from mavquad.sim.sensors import SensorNoise
from mavquad.sim.wind import CompositeWind, ConstantWind, DrydenTurbulence

# each trajectory is the one of that experiment's first run, with its ground and step axes
TEMPLATES = {"hover": "noise", "helix": "helix", "step": "step", "line": "line"}
DRYDEN_ALTITUDE_M = 2.0  # as the wind experiment
STEP_AXES = ("x", "y", "z")
STEP_METRICS = ("rise_s", "settle_s", "overshoot_pct")
STRING_COLUMNS = ("controller", "status", "reason", "traceback")
INT_COLUMNS = ("index", "seed", "fallback_ticks", "saturation_ticks")
METRIC_COLUMNS = (
    "rmse_m",
    "max_error_m",
    "max_tilt_deg",
    "steady_state_error_m",
    "fallback_ticks",
    "saturation_ticks",
    "solve_p99_ms",
    "flown_s",
    "wall_s",
)
TIMING_COLUMNS = ("solve_p99_ms", "wall_s")  # the only columns that differ between machines


class FlightTimeout(RuntimeError):
    """The flight ran past its wall-clock limit."""


class Telemetry:
    """What reaches the controller each tick: the truth with sensor noise, or nothing when the
    sample is lost; it also stops a flight that runs past its wall-clock deadline."""

    def __init__(self, noise: SensorNoise | None, loss_fraction: float, rng, wall_limit_s: float):
        self.noise, self.loss_fraction, self.rng = noise, loss_fraction, rng
        self.wall_limit_s = wall_limit_s
        self.deadline = time.perf_counter() + wall_limit_s

    def measure(self, truth):
        if time.perf_counter() > self.deadline:
            raise FlightTimeout(f"past its wall-clock limit of {self.wall_limit_s:g} s")
        sample = truth if self.noise is None else self.noise.measure(truth)
        lost = self.loss_fraction > 0 and self.rng.random() < self.loss_fraction
        return None if lost else sample


def columns(spec: Spec) -> list[str]:
    """The row's columns, in order: who, outcome, every quantity, then the metrics."""
    step = [f"step_{a}_{m}" for a in STEP_AXES for m in STEP_METRICS]
    metrics = [*METRIC_COLUMNS, *(step if spec.trajectory == "step" else [])]
    return ["index", "seed", "controller", "status", "reason", *QUANTITIES, *metrics, "traceback"]


@cache
def _vehicle(name: str) -> Vehicle:
    return load_vehicle(name)


@cache
def _template(vehicle_name: str, trajectory: str) -> Run:
    return experiment_runs(TEMPLATES[trajectory], _vehicle(vehicle_name), 0, ControllerConfig())[0]


def _wind(p: dict, turbulence_seed: int):
    """Steady wind arriving over wind_rise_s, plus Dryden turbulence of intensity W20."""
    speed, toward = p["wind_speed_mps"], math.radians(p["wind_direction_deg"])
    steady = ConstantWind(
        (speed * math.cos(toward), speed * math.sin(toward), 0.0), rise_s=p["wind_rise_s"]
    )
    if p["turbulence_w20_mps"] == 0:
        return steady
    airspeed = max(speed, 1.0)  # Dryden's own floor; the intensity follows W20 alone
    gusts = DrydenTurbulence(
        airspeed,
        DRYDEN_ALTITUDE_M,
        direction_rad=toward,
        sigma_scale=p["turbulence_w20_mps"] / airspeed,
        seed=turbulence_seed,
    )
    return CompositeWind(steady, gusts)


def _plant_vehicle(vehicle: Vehicle, p: dict) -> Vehicle | None:
    """The plant's vehicle when it differs from the controller's model; None when it does not."""
    if (p["mass_scale"], p["inertia_scale"], p["motor_tau_scale"]) == (1.0, 1.0, 1.0):
        return None
    scaled = vehicle.scaled(p["mass_scale"], p["inertia_scale"])
    tau_s = vehicle.motor_time_constant_s * p["motor_tau_scale"]
    return replace(scaled, motor_time_constant_s=tau_s)


def build_run(spec: Spec, index: int, controller: str, p: dict) -> Run:
    """The experiment run of flight `index` with `controller` under drawn parameters p."""
    vehicle = _vehicle(spec.vehicle)
    template = _template(spec.vehicle, spec.trajectory)
    noisy = "noise_position_m" in spec.draws or "noise_attitude_deg" in spec.draws
    # the noise experiment's filter is told the paper's noise, never the draw
    base = _template(spec.vehicle, "hover").config if spec.filter == "noise" else ControllerConfig()
    config = replace(base, controller=controller, horizon=spec.horizon)
    sensors = None
    if noisy:
        sensors = SensorNoise(
            sigma_position_m=p["noise_position_m"],
            sigma_attitude_rad=math.radians(p["noise_attitude_deg"]),
            seed=stream_seed(spec.seed, index, "sensors"),
        )
    trajectory, options = template.trajectory, dict(template.metrics_options)
    heading = math.radians(p["heading_deg"])
    if heading:
        start = trajectory.sample(np.zeros(1)).pos[0]
        trajectory = Sequence(
            start, [Segment(Turned(trajectory, heading), spec.duration_s)], heading
        )
        options["heading_rad"] = heading
    offsets = zip(
        (0, 1, 2, 5), ("offset_north_m", "offset_east_m", "offset_down_m", None), strict=True
    )
    initial = tuple((i, heading if q is None else p[q]) for i, q in offsets)
    rotorpy = None
    if spec.plant == "rotorpy":
        rotorpy = RotorPyBody(spec.rotorpy_vehicle, p["mass_scale"], p["inertia_scale"])
    return Run(
        f"{controller}_{index}",
        config,
        trajectory,
        spec.duration_s,
        plant_vehicle=None if rotorpy else _plant_vehicle(vehicle, p),
        rotorpy=rotorpy,
        wind=_wind(p, stream_seed(spec.seed, index, "turbulence")),
        sensors=Telemetry(
            sensors, p["loss_fraction"], loss_generator(spec.seed, index), spec.wall_limit_s
        ),
        ground_z_ned_m=template.ground_z_ned_m,
        metrics_options={**options, "rmse_after_s": spec.rmse_after_s},
        initial_offset=tuple((i, v) for i, v in initial if v),
        measurement_delay_ticks=round(p["delay_ticks"]),
        guarded=True,
    )


def _metrics_row(spec: Spec, log: dict, metrics: dict) -> dict:
    """The flat metric columns of a flown run."""
    t = log["t"]
    row = {
        "rmse_m": metrics["rmse_m"],
        "max_error_m": metrics["max_error_m"],
        "max_tilt_deg": metrics["max_tilt_deg"],
        "steady_state_error_m": metrics["steady_state_error_m"],
        "fallback_ticks": metrics["fallback_ticks"],
        "saturation_ticks": metrics["motor_saturation_ticks"],
        "solve_p99_ms": metrics["solve_ms"]["p99"],
        "flown_s": float(t[-1]) if t.size else 0.0,
        "wall_s": metrics["wall_s"],
    }
    for axis, step in metrics.get("step", {}).items():
        row |= {f"step_{axis}_{m}": step[m] for m in STEP_METRICS}
    return row


def fly_one(spec: Spec, index: int, controller: str) -> tuple[dict, dict | None]:
    """Fly flight `index` with one controller; returns (row, log). A guard trip or the
    wall-clock limit makes it failed, an exception an error with its traceback."""
    p = draw_parameters(spec, index)
    row = dict.fromkeys(columns(spec)) | p
    row |= {"index": index, "seed": spec.seed, "controller": controller, "status": "ok"}
    try:
        if spec.over_mavlink:  # its status comes from the pair's exit and summary
            outcome, log, metrics = fly_pair(spec, index, controller, p)
            return (row | outcome | (_metrics_row(spec, log, metrics) if metrics else {})), log
        run = build_run(spec, index, controller, p)
        log, metrics = fly_run(_vehicle(spec.vehicle), run)
    except FlightTimeout as exc:
        return row | {"status": "failed", "reason": str(exc)}, None
    except Exception as exc:  # a flight that raises is recorded, and the campaign goes on
        reason = f"{type(exc).__name__}: {exc}"
        return row | {
            "status": "error",
            "reason": reason,
            "traceback": traceback.format_exc(),
        }, None
    row |= _metrics_row(spec, log, metrics)
    if metrics["guard_trip"] is not None:
        row |= {"status": "failed", "reason": f"guard: {metrics['guard_trip']}"}
    return row, log


def fly_index(spec: Spec, index: int) -> list[dict]:
    """Flight `index` flown by every controller of the spec, on the same draws: its rows."""
    return [fly_one(spec, index, controller)[0] for controller in spec.controllers]
