"""The Kalman filter finds a constant external force; delay compensation restores tracking."""

from dataclasses import replace

import numpy as np
import pytest

from mavquad.analysis.metrics import flight_metrics
from mavquad.control.config import ControllerConfig
from mavquad.core.dynamics import hover_wrench
from mavquad.core.vehicle import load_vehicle
from mavquad.estimation.delay import DelayCompensator
from mavquad.estimation.kalman import NoiseLevels
from mavquad.planning.trajectories import Helix, Hover
from mavquad.sim.physics import Plant
from mavquad.sim.runner import fly
from mavquad.sim.wind import ConstantWind

VEHICLE = load_vehicle()
CONFIG = ControllerConfig()
HOVER = hover_wrench(VEHICLE)


def _fly(trajectory, seconds, config=CONFIG, **options):
    x0 = np.zeros(12)
    x0[:3] = trajectory.start_ned
    plant = Plant(VEHICLE, options.pop("wind", None), state=x0)
    result = fly(VEHICLE, plant, config, trajectory, seconds, **options)
    assert result.trip is None, result.trip  # in process the guard flies too: a trip cuts the log
    return result


def test_force_estimate_converges_to_the_drag():
    wind_mps = 8.0
    result = _fly(Hover([0, 0, -2.0]), 10.0, wind=ConstantWind((wind_mps, 0, 0), rise_s=1.0))
    drag_n = VEHICLE.drag_factor_kg_per_m * wind_mps**2
    assert result.log["force_x_hat"][-1] == pytest.approx(drag_n, rel=0.02)
    assert abs(result.log["force_y_hat"][-1]) < 0.02 * drag_n


def test_delay_compensation_restores_tracking():
    helix = Helix([0, 0, -1.0])
    metrics = {}
    for label, delay, compensate in (("clean", 0, True), ("late", 3, False), ("fixed", 3, True)):
        log = _fly(helix, 16.0, measurement_delay_ticks=delay, compensate_delay=compensate).log
        metrics[label] = flight_metrics(log, rmse_after_s=8.0)["rmse_m"]
    assert metrics["late"] > 5 * metrics["clean"]
    assert metrics["fixed"] < 2 * metrics["clean"]


def test_a_late_measurement_is_fused_at_its_own_tick():
    """One measurement, fused at the tick it was taken at whether it came at once or three
    ticks late, gives the same estimate now; one older than the estimator's state is dropped."""
    start = np.zeros(12)
    start[:3] = (0.0, 0.0, -1.0)
    measured = start.copy()
    measured[0] = 0.05  # 5 cm from where the estimator starts
    measured[6] = 1.0  # and moving north at 1 m/s
    estimates = []
    for arrives_at in (1, 4):
        compensator = DelayCompensator(CONFIG.build_estimator(VEHICLE, start), 0, HOVER)
        for k in range(1, 5):
            x, _ = compensator.update(measured if k == arrives_at else None, 1, k)
            compensator.sent(k, HOVER)
        estimates.append(x)
    np.testing.assert_allclose(estimates[0], estimates[1], atol=1e-9)
    fused, _ = compensator.estimator.estimate()  # at tick 1, where the measurement was taken
    assert fused[0] > 0.005 and fused[6] > 0.1  # the measurement moved it
    # predicted on from tick 1 to tick 4: at least its estimated speed over two of those ticks
    # (more, as the force estimate the 5 cm innovation raised also pushes it north)
    assert estimates[0][0] - fused[0] > 2 * CONFIG.dt_s * fused[6]
    compensator.update(measured, 0, 5)
    assert compensator.dropped == 1


def test_commands_are_kept_by_the_tick_they_were_sent_at():
    compensator = DelayCompensator(CONFIG.build_estimator(VEHICLE, np.zeros(12)), 0, HOVER)
    a, b, c = HOVER * 1.1, HOVER * 1.2, HOVER * 1.3
    compensator.sent(0, a)
    compensator.sent(0, b)  # again at tick 0: replaces a
    compensator.sent(3, c)  # ticks 1 and 2 skipped: b held
    held = [compensator._acting(tick, 0) for tick in range(5)]
    for got, want in zip(held, (b, b, b, c, c), strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(compensator._acting(-1, 0), HOVER)  # before any: the initial


def test_a_round_trip_longer_than_the_horizon_cap_still_fuses_every_measurement():
    """Round trip 8 ticks, prediction capped at 5: measurements are still fused at their tick
    (the estimator never runs past the newest one), only the prediction falls short."""
    speed_mps, dt = 1.0, CONFIG.dt_s

    def moving(tick: int) -> np.ndarray:  # flying north at speed_mps, level, at hover thrust
        state = np.zeros(12)
        state[0], state[6] = speed_mps * tick * dt, speed_mps
        return state

    compensator = DelayCompensator(CONFIG.build_estimator(VEHICLE, moving(-5)), -5, HOVER, 5)
    for k in range(30):
        x, _ = compensator.update(moving(k - 4), k - 4, k, uplink_ticks=4)
        compensator.sent(k, HOVER)
    assert compensator.dropped == 0 and compensator.tick == 25
    # asked for tick 29 + 4 = 33, predicted 5 ticks past the newest measurement (25) only
    assert x[0] == pytest.approx(speed_mps * 30 * dt, abs=0.3 * speed_mps * dt)


@pytest.mark.parametrize("walk", [0.0, 0.02])
def test_a_biased_velocity_is_told_from_the_motion_by_its_bias_state(walk):
    """A vehicle at rest whose measured velocity reads -30 mm/s in y (as ArduPilot's EKF in
    hover): with a bias state the filter holds it still where it is (the bias takes the
    -30 mm/s: -29.9 after 3 s, vy 0.09 mm/s); without one it believes the velocity, and the
    position drifts off against its own measurement (-1.3 mm after 3 s, vy -29.8 mm/s)."""
    noise = NoiseLevels(velocity_bias_walk_mps_per_sqrt_s=walk)
    estimator = replace(CONFIG, noise=noise).build_estimator(VEHICLE, np.zeros(12))
    measured = np.zeros(12)
    measured[7] = -0.03
    for _ in range(300):
        state, _ = estimator.update(measured, HOVER)
    if walk:
        assert abs(state[7]) < 1e-3 and abs(state[1]) < 1e-4
        assert estimator.z[-3:] == pytest.approx([0.0, -0.03, 0.0], abs=1e-3)
    else:
        assert state[7] < -0.01 and state[1] < -1e-3
