"""The model: analytic hover Jacobians against finite differences, exact discretization, the
open-loop instability of the paper's Fig. 6, and Riccati solutions."""

import numpy as np
import pytest
from scipy.linalg import expm

from mavquad.control.lqr import dlqr, lqr
from mavquad.core.dynamics import NX, derivative, force_input_matrix, hover_jacobians, hover_wrench
from mavquad.core.linear import continuous_model, discrete_model, discretize
from mavquad.core.vehicle import load_vehicle


@pytest.fixture(params=["default", "crazyflie"])
def vehicle(request):
    return load_vehicle(request.param)


def _numeric_jacobians(vehicle, yaw, h=1e-6):
    x0 = np.zeros(NX)
    x0[5] = yaw
    u0 = hover_wrench(vehicle)

    def f(x, u, d=(0.0, 0.0, 0.0)):
        return np.array(derivative(x, u, d, vehicle.mass_kg, vehicle.inertia_kg_m2))

    a = np.column_stack([(f(x0 + h * e, u0) - f(x0 - h * e, u0)) / (2 * h) for e in np.eye(NX)])
    b = np.column_stack([(f(x0, u0 + h * e) - f(x0, u0 - h * e)) / (2 * h) for e in np.eye(4)])
    e = np.column_stack([(f(x0, u0, h * e) - f(x0, u0, -h * e)) / (2 * h) for e in np.eye(3)])
    return a, b, e


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_hover_jacobians_match_finite_differences(vehicle, yaw):
    a, b = hover_jacobians(vehicle, yaw)
    a_num, b_num, e_num = _numeric_jacobians(vehicle, yaw)
    np.testing.assert_allclose(a, a_num, atol=1e-6)
    np.testing.assert_allclose(b, b_num, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(force_input_matrix(vehicle), e_num, rtol=1e-6, atol=1e-9)


def test_hover_is_an_equilibrium(vehicle):
    rates = derivative(
        np.zeros(NX), hover_wrench(vehicle), np.zeros(3), vehicle.mass_kg, vehicle.inertia_kg_m2
    )
    np.testing.assert_allclose(rates, 0.0, atol=1e-12)


def test_zero_order_hold_is_exact():
    """One discrete step equals integrating the continuous model with the input held."""
    vehicle = load_vehicle()
    a, b, _ = continuous_model(vehicle, motor_lag=True)
    ad, bd = discretize(a, b, 0.01)
    x0 = np.random.default_rng(1).normal(size=a.shape[0])
    u = np.array([1.0, 0.01, -0.02, 0.003])
    # the affine solution by an augmented exponential, on a 100x finer grid composed
    fine_a, fine_b = discretize(a, b, 0.0001)
    x = x0.copy()
    for _ in range(100):
        x = fine_a @ x + fine_b @ u
    np.testing.assert_allclose(ad @ x0 + bd @ u, x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ad, expm(a * 0.01), rtol=1e-12)


def test_open_loop_hover_is_unstable(vehicle):
    """Fig. 6: every eigenvalue at the origin, with Jordan chains, so deviations grow."""
    a, _, _ = continuous_model(vehicle)
    np.testing.assert_allclose(np.linalg.eigvals(a), 0.0, atol=1e-9)
    assert np.any(np.linalg.matrix_power(a, 3) != 0)  # x, v, angle, rate: t³ growth
    ad = discrete_model(vehicle, 0.01, motor_lag=False).a
    x = np.zeros(NX)
    x[3] = 1e-3  # a milliradian of roll
    for _ in range(300):
        x = ad @ x
    assert abs(x[1]) > 1e-3  # drifts sideways on its own


def test_riccati_residuals_are_small(vehicle):
    a, b, _ = continuous_model(vehicle)
    q, r = np.eye(NX), np.diag([0.1, 10.0, 10.0, 10.0])
    k, s = lqr(a, b, q, r)
    residual = s @ a + a.T @ s - s @ b @ np.linalg.solve(r, b.T @ s) + q
    assert np.abs(residual).max() < 1e-6 * np.abs(s).max()
    assert np.all(np.linalg.eigvals(a - b @ k).real < 0)
    model = discrete_model(vehicle, 0.01)
    qd = np.eye(model.nx)
    kd, p = dlqr(model.a, model.b, qd, r)
    bt_p = model.b.T @ p
    residual_d = (
        model.a.T @ p @ model.a
        - p
        - model.a.T @ p @ model.b @ np.linalg.solve(r + bt_p @ model.b, bt_p @ model.a)
        + qd
    )
    assert np.abs(residual_d).max() < 1e-6 * np.abs(p).max()
    assert np.all(np.abs(np.linalg.eigvals(model.a - model.b @ kd)) < 1)
