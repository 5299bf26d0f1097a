"""The paper's experiments, in process (open loop, step, line, helix, noise, wind, mismatch),
and the start headings.

Each experiment is a list of runs (a label, a controller configuration and a plant set-up);
`run_experiment` flies them, writes metrics.json, one CSV per run and paper-style plots into
its folder, and returns the metrics.  Positions from the paper (z up) enter through
`frames.paper_to_ned`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from mavquad.analysis.flightlog import write_csv
from mavquad.analysis.metrics import flight_metrics, steady_state_error_m
from mavquad.analysis.plots import plot_flight, plot_openloop, plot_side_by_side
from mavquad.control.config import ControllerConfig
from mavquad.core.frames import paper_to_ned
from mavquad.core.linear import continuous_model
from mavquad.core.vehicle import Vehicle
from mavquad.estimation.kalman import MEASURED_POSE, NoiseLevels
from mavquad.planning.flatness import flat_reference
from mavquad.planning.heading import NoseAlongPath, Spinning, Turned
from mavquad.planning.paper import STEP_TARGET_PAPER, step_trajectory
from mavquad.planning.trajectories import (
    HELIX_PERIOD_S,
    Helix,
    Hover,
    Segment,
    Sequence,
    SetpointStep,
    SmoothMove,
)
from mavquad.sim.physics import Plant
from mavquad.sim.rotorpy_plant import RotorPyBody
from mavquad.sim.runner import fly
from mavquad.sim.sensors import SensorNoise
from mavquad.sim.wind import CompositeWind, ConstantWind, DrydenTurbulence

NAMES = ("openloop", "step", "line", "helix", "noise", "wind", "mismatch", "heading")
HEADINGS_DEG = (0.0, 45.0, 90.0, 180.0, -135.0)  # start headings of the heading experiment
WIND_50_KMH_MPS = 50 / 3.6
WIND_RISE_S = 3.0
LIGHT_W20_MPS = 15 * 0.514444  # MIL-F-8785C light turbulence: 15 knots at 20 ft
DRYDEN_WIDE_TILT_DEG = 55.0
RAW_STEP_AT_S = 0.5


@dataclass
class Run:
    """One flight of an experiment."""

    label: str
    config: ControllerConfig
    trajectory: object
    duration_s: float
    plant_vehicle: Vehicle | None = None  # None: the controller's own vehicle
    wind: object = None
    sensors: SensorNoise | None = None
    ground_z_ned_m: float = 0.0
    metrics_options: dict = field(default_factory=dict)
    initial_offset: tuple = ()  # added to the 12-state at the start (state index, value) pairs
    measurement_delay_ticks: int = 0  # telemetry latency, compensated by the estimator
    guarded: bool = False  # fly with the guard (config.guard); metrics["guard_trip"] says why
    title: str = ""  # what figures call it ("MPC, raw step"); the label is the key in tables
    rotorpy: RotorPyBody | None = None  # fly RotorPy's multirotor instead of the built-in plant

    @property
    def name(self) -> str:
        return self.title or self.label


def _both(config: ControllerConfig, **run) -> list[Run]:
    """The same run with MPC and with LQR."""
    return [Run(c, replace(config, controller=c), title=c.upper(), **run) for c in ("mpc", "lqr")]


def experiment_runs(name: str, vehicle: Vehicle, seed: int, base: ControllerConfig) -> list[Run]:
    """The runs that make up one experiment."""
    helix = Helix(paper_to_ned((0.0, 0.0, 1.0)), 1.0, HELIX_PERIOD_S, 0.1)
    hover = Hover(paper_to_ned((0.0, 0.0, 2.0)))
    after_first_period = {"rmse_after_s": HELIX_PERIOD_S}
    if name == "openloop":
        # the hover wrench fed forward from a half-degree roll error: nothing pulls it back
        feed_forward = replace(base, controller="openloop", estimator="none")
        tilted = ((3, math.radians(0.5)),)
        return [Run("openloop", feed_forward, hover, 4.0, initial_offset=tilted, title="open loop")]
    if name == "step":
        # the paper starts at rest at its origin in the air: the ground is 5 m below
        options = {"step_axes": ("x", "y", "z")}
        shaped = _both(
            base,
            trajectory=step_trajectory(vehicle, base.plan_limits, base.yaw_return_s),
            duration_s=5.0,
            ground_z_ned_m=5.0,
            metrics_options=options,
        )
        raw = SetpointStep(np.zeros(3), paper_to_ned(STEP_TARGET_PAPER), RAW_STEP_AT_S)
        unshaped = [
            Run(
                f"{c}_raw",
                replace(base, controller=c),
                raw,
                5.0 + RAW_STEP_AT_S,
                ground_z_ned_m=5.0,
                metrics_options=options,
                title=f"{c.upper()}, raw step",
            )
            for c in ("mpc", "lqr")
        ]
        return shaped + unshaped
    if name == "line":
        line = SmoothMove(paper_to_ned((0, 1, 3)), paper_to_ned((2, 2, 5)), 4.0, t_start_s=1.0)
        return _both(base, trajectory=line, duration_s=8.0)
    if name == "helix":
        return _both(
            base,
            trajectory=helix,
            duration_s=3 * HELIX_PERIOD_S,
            metrics_options=after_first_period,
        )
    if name == "noise":
        # the filter is told the sensors' noise, and estimates the force more slowly to match
        sensed = NoiseLevels(
            position_m=0.02, attitude_rad=math.radians(0.5), force_walk_n_per_sqrt_s=0.1
        )
        noisy = replace(base, noise=sensed, measured=MEASURED_POSE)
        return [
            Run(
                c,
                replace(noisy, controller=c),
                hover,
                20.0,
                # a new generator per run: MPC and LQR see the same noise sequence
                sensors=SensorNoise(
                    sigma_position_m=0.02, sigma_attitude_rad=math.radians(0.5), seed=seed
                ),
                metrics_options={"rmse_after_s": 2.0},
                title=c.upper(),
            )
            for c in ("mpc", "lqr")
        ]
    if name == "wind":
        # the wind arrives over WIND_RISE_S, then blows steadily; turbulence of MIL-F-8785C's
        # "light" intensity (W20 = 15 kt) on top of it in the last runs
        steady = ConstantWind((WIND_50_KMH_MPS, 0.0, 0.0), rise_s=WIND_RISE_S)

        def turbulent():
            """Steady wind plus a fresh turbulence generator (it keeps state: one per run)."""
            light = DrydenTurbulence(
                WIND_50_KMH_MPS, 2.0, sigma_scale=LIGHT_W20_MPS / WIND_50_KMH_MPS, seed=seed
            )
            return CompositeWind(steady, light)

        # holding against 50 km/h takes 41.5 deg of tilt: with a 45 deg limit the gusts win
        wide = replace(base, tilt_max_deg=DRYDEN_WIDE_TILT_DEG)
        runs = [
            ("mpc", "MPC", "mpc", "kalman", base, steady),
            ("mpc_plain", "MPC without the force estimate", "mpc", "none", base, steady),
            ("lqr", "LQR", "lqr", "kalman", base, steady),
            ("mpc_dryden", "MPC, Dryden gusts", "mpc", "kalman", base, turbulent()),
            (
                "mpc_dryden_tilt55",
                f"MPC, Dryden gusts, {DRYDEN_WIDE_TILT_DEG:g}° tilt limit",
                "mpc",
                "kalman",
                wide,
                turbulent(),
            ),
        ]
        return [
            Run(
                label,
                replace(config, controller=c, estimator=e),
                hover,
                20.0,
                wind=wind,
                metrics_options={"rmse_after_s": 10.0},
                title=title,
            )
            for label, title, c, e, config, wind in runs
        ]
    if name == "mismatch":
        heavy = vehicle.scaled(mass_scale=1.2, inertia_scale=1.3)
        step = step_trajectory(vehicle, base.plan_limits, base.yaw_return_s)
        return [
            *(
                Run(
                    f"{c}_step",
                    replace(base, controller=c),
                    step,
                    5.0,
                    plant_vehicle=heavy,
                    ground_z_ned_m=5.0,
                    metrics_options={"step_axes": ("x", "y", "z")},
                    title=f"{c.upper()}, step",
                )
                for c in ("mpc", "lqr")
            ),
            *(
                Run(
                    f"{c}_helix",
                    replace(base, controller=c),
                    helix,
                    3 * HELIX_PERIOD_S,
                    plant_vehicle=heavy,
                    metrics_options=after_first_period,
                    title=f"{c.upper()}, helix",
                )
                for c in ("mpc", "lqr")
            ),
        ]
    if name == "heading":
        return heading_runs(vehicle, base, HEADINGS_DEG)
    raise ValueError(f"unknown experiment {name!r}: choose from {', '.join(NAMES)} or all")


def heading_runs(vehicle: Vehicle, base: ControllerConfig, headings_deg) -> list[Run]:
    """The shaped step (MPC and LQR) and the helix (MPC) armed at each heading, each pattern
    turned with it and measured in its heading frame; and, facing north, references whose yaw
    moves: the helix flown nose first, a hover turning 360 deg in 8 s."""
    helix = Helix(paper_to_ned((0.0, 0.0, 1.0)), 1.0, HELIX_PERIOD_S, 0.1)
    step = step_trajectory(vehicle, base.plan_limits, base.yaw_return_s)
    runs = []
    for deg in headings_deg:
        heading = math.radians(deg)
        for label, pattern, duration_s, controllers, options in (
            ("step", step, 5.0, ("mpc", "lqr"), {"step_axes": ("x", "y", "z")}),
            ("helix", helix, 3 * HELIX_PERIOD_S, ("mpc",), {"rmse_after_s": HELIX_PERIOD_S}),
        ):
            start = pattern.sample(np.zeros(1)).pos[0]
            turned = Sequence(start, [Segment(Turned(pattern, heading), duration_s)], heading)
            runs += [
                Run(
                    f"{c}_{label}_{deg:g}",
                    replace(base, controller=c),
                    turned,
                    duration_s,
                    ground_z_ned_m=5.0,
                    metrics_options={**options, "heading_rad": heading},
                    initial_offset=((5, heading),),
                    title=f"{c.upper()}, {label} at {deg:g}°",
                )
                for c in controllers
            ]
    spin = Spinning(Hover(paper_to_ned((0.0, 0.0, 1.0))), HELIX_PERIOD_S)
    for label, title, trajectory in (
        ("helix_nose", "MPC, helix nose first", NoseAlongPath(helix)),
        ("hover_spin", "MPC, hover turning", spin),
    ):
        first_yaw = flat_reference(vehicle, trajectory, np.arange(0.0, 1.0, base.dt_s)).state[0, 5]
        runs.append(
            Run(
                f"mpc_{label}",
                base,
                trajectory,
                3 * HELIX_PERIOD_S,
                ground_z_ned_m=5.0,
                metrics_options={"rmse_after_s": HELIX_PERIOD_S},
                initial_offset=((5, first_yaw),),
                title=title,
            )
        )
    return runs


STEADY_LAST_S = 5.0  # the steady-state error: the mean error over a flight's last seconds


def fly_run(vehicle: Vehicle, run: Run, controller=None):
    """Fly one run in process (with `controller` instead of the configured one, if given);
    returns (log, metrics)."""
    start = run.trajectory.sample(np.zeros(1)).pos[0]  # at rest where the reference starts
    initial = np.zeros(12)
    initial[:3] = start
    for index, value in run.initial_offset:
        initial[index] += value
    if run.rotorpy is not None:
        plant = run.rotorpy.plant(vehicle, run.wind, initial, run.ground_z_ned_m)
    else:
        body = run.plant_vehicle or vehicle
        plant = Plant(body, run.wind, state=initial, ground_z_ned_m=run.ground_z_ned_m)
    cfg = run.config if run.guarded else replace(run.config, guard=None)
    result = fly(
        vehicle,
        plant,
        cfg,
        run.trajectory,
        run.duration_s,
        run.sensors,
        run.measurement_delay_ticks,
        controller=controller,
    )
    metrics = flight_metrics(result.log, cfg.tilt_max_deg, **run.metrics_options)
    metrics["steady_state_error_m"] = steady_state_error_m(result.log, STEADY_LAST_S)
    metrics["wall_s"] = result.wall_s
    metrics["real_time_factor"] = run.duration_s / result.wall_s
    if run.guarded:
        metrics["guard_trip"] = result.trip
    return result.log, metrics


def openloop_eigenvalues(vehicle: Vehicle) -> dict:
    """Eigenvalues of the hover model: all at the origin (twelve integrators), so unstable."""
    a, _, _ = continuous_model(vehicle, motor_lag=False)
    eig = np.linalg.eigvals(a)
    return {
        "real": [float(v) for v in eig.real],
        "imag": [float(v) for v in eig.imag],
        "jordan_chains": "x, v and angle, rate pairs: double integrators, t and t^3 growth",
    }


def run_experiment(
    name: str,
    out_dir: Path,
    vehicle: Vehicle,
    seed: int = 0,
    controllers=("mpc", "lqr"),
    base: ControllerConfig | None = None,
) -> dict:
    """Fly an experiment's runs, write its files into out_dir/name, return its metrics."""
    base = base or ControllerConfig()
    folder = Path(out_dir) / name
    folder.mkdir(parents=True, exist_ok=True)
    runs = [
        r
        for r in experiment_runs(name, vehicle, seed, base)
        if r.config.controller in controllers or r.config.controller == "openloop"
    ]
    logs, metrics = {}, {}
    for run in runs:
        logs[run.label], metrics[run.label] = fly_run(vehicle, run)
        write_csv(folder / f"{run.label}.csv", logs[run.label])
    result = {"experiment": name, "vehicle": vehicle.name, "seed": seed, "runs": metrics}
    titled = {run.name: logs[run.label] for run in runs}
    if name == "openloop":
        result["eigenvalues"] = openloop_eigenvalues(vehicle)
        plot_openloop(logs["openloop"], folder)
    elif name == "step":  # the shaped step overlaid; the raw one side by side, limits drawn
        raw = [run for run in runs if isinstance(run.trajectory, SetpointStep)]
        shaped = {n: log for n, log in titled.items() if n not in {r.name for r in raw}}
        plot_flight(shaped, folder, title=f"shaped step ({vehicle.name})")
        if raw:
            plot_side_by_side(
                {run.name: logs[run.label] for run in raw},
                folder / "raw_step.png",
                raw[0].config.tilt_max_deg,
                vehicle.motor_thrust_min_n / vehicle.motor_thrust_max_n,
                title=f"the paper's raw step: the set-point jumps ({vehicle.name})",
            )
    else:
        plot_flight(titled, folder, title=f"{name} ({vehicle.name})")
    (folder / "metrics.json").write_text(json.dumps(result, indent=2))
    return result
