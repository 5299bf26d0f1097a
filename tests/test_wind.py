"""Tests for mavquad.sim.wind: interface, gust shape, Dryden statistics and config validation."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mavquad.sim.wind import (
    CompositeWind,
    ConstantWind,
    DiscreteGust,
    DrydenTurbulence,
    NoWind,
    wind_from_config,
)

PERIOD_S = 0.01
N_SAMPLES = 200_000  # 2000 s: ~1700 u correlation times at the test conditions below
W20_MPS = 20.0
ALTITUDE_M = 3.048  # 10 ft: the shortest scales the low-altitude model allows, for fast stats


def sample(model, n, period_s=PERIOD_S):
    """Return an (n, 3) array of model winds at t = k * period_s."""
    f = model.velocity_ned
    return np.array([f(k * period_s) for k in range(n)])


def autocorr(x, lag):
    """Return the sample autocorrelation of x at an integer lag."""
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


@pytest.fixture(scope="module")
def dryden():
    """A Dryden model and a long seeded record of it at its own sample period."""
    model = DrydenTurbulence(W20_MPS, ALTITUDE_M, seed=7, sample_period_s=PERIOD_S)
    return model, sample(model, N_SAMPLES)


def test_no_wind_is_zero():
    assert NoWind().velocity_ned(3.0) == (0.0, 0.0, 0.0)


def test_constant_wind_returns_vector():
    wind = ConstantWind([13.89, -2.0, 0.5])
    for t in (0.0, 1.0, 100.0):
        assert wind.velocity_ned(t) == (13.89, -2.0, 0.5)


def test_gust_peak_at_mid_window_and_zero_outside():
    gust = DiscreteGust(start_s=2.0, duration_s=4.0, amplitude_ned=[3.0, -1.0, 0.5])
    assert gust.velocity_ned(4.0) == pytest.approx((3.0, -1.0, 0.5), abs=1e-12)
    assert gust.velocity_ned(3.0) == pytest.approx((1.5, -0.5, 0.25), abs=1e-12)
    for t in (0.0, 1.999, 6.0, 6.5, 100.0):
        assert gust.velocity_ned(t) == (0.0, 0.0, 0.0)
    assert gust.velocity_ned(2.0) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


@given(st.floats(min_value=-10.0, max_value=20.0))
def test_gust_bounded_by_amplitude(t):
    n, e, d = DiscreteGust(0.0, 5.0, [4.0, 0.0, -2.0]).velocity_ned(t)
    assert 0.0 <= n <= 4.0
    assert e == 0.0
    assert -2.0 <= d <= 0.0


def test_composite_sums_components():
    wind = CompositeWind(ConstantWind([1.0, 2.0, 3.0]), DiscreteGust(0.0, 2.0, [2.0, 0.0, 0.0]))
    assert wind.velocity_ned(1.0) == pytest.approx((3.0, 2.0, 3.0))
    assert wind.velocity_ned(5.0) == pytest.approx((1.0, 2.0, 3.0))


def test_dryden_spec_intensities_and_scales():
    model = DrydenTurbulence(10.0, altitude_m=30.48)  # h = 100 ft
    k = 0.177 + 0.000823 * 100.0
    assert model.length_scales_m == pytest.approx((153.98, 153.98, 30.48), rel=1e-3)
    assert model.sigma_uvw_mps == pytest.approx((1.0 / k**0.4, 1.0 / k**0.4, 1.0))
    assert model.sigma_uvw_mps[0] == pytest.approx(1.716, rel=1e-3)
    assert model.airspeed_mps == 10.0
    assert DrydenTurbulence(0.2).airspeed_mps == 1.0


def test_dryden_sigma_override_and_scale():
    model = DrydenTurbulence(5.0, sigma_uvw_mps=[1.0, 2.0, 3.0], sigma_scale=0.5)
    assert model.sigma_uvw_mps == pytest.approx((0.5, 1.0, 1.5))
    assert DrydenTurbulence(5.0, sigma_scale=2.0).sigma_uvw_mps == pytest.approx(
        tuple(2.0 * s for s in DrydenTurbulence(5.0).sigma_uvw_mps)
    )


def test_dryden_zero_intensity_is_still_air():
    assert np.all(sample(DrydenTurbulence(0.0, seed=3), 500) == 0.0)


def test_dryden_seeded_reproducibility():
    a = sample(DrydenTurbulence(8.0, seed=11), 2000)
    b = sample(DrydenTurbulence(8.0, seed=11), 2000)
    c = sample(DrydenTurbulence(8.0, seed=12), 2000)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_dryden_std_matches_sigma(dryden):
    model, x = dryden
    assert x.std(axis=0) == pytest.approx(model.sigma_uvw_mps, rel=0.10)
    assert np.all(np.abs(x.mean(axis=0)) < 0.1 * np.array(model.sigma_uvw_mps))


def test_dryden_u_lag1_autocorrelation(dryden):
    model, x = dryden
    expected = math.exp(-model.airspeed_mps * PERIOD_S / model.length_scales_m[0])
    assert autocorr(x[:, 0], 1) == pytest.approx(expected, abs=1.5e-3)


def test_dryden_u_correlation_time(dryden):
    model, x = dryden
    lag = round(model.length_scales_m[0] / model.airspeed_mps / PERIOD_S)
    expected = math.exp(-lag * PERIOD_S * model.airspeed_mps / model.length_scales_m[0])
    assert autocorr(x[:, 0], lag) == pytest.approx(expected, abs=0.05)


@pytest.mark.parametrize("axis, scale_index", [(1, 1), (2, 2)])
def test_dryden_v_w_autocorrelation_shape(dryden, axis, scale_index):
    model, x = dryden
    length = model.length_scales_m[scale_index]
    for lag_lengths in (0.5, 1.0, 2.0):
        lag = round(lag_lengths * length / model.airspeed_mps / PERIOD_S)
        xi = lag * PERIOD_S * model.airspeed_mps
        expected = (1.0 - xi / (2.0 * length)) * math.exp(-xi / length)
        assert autocorr(x[:, axis], lag) == pytest.approx(expected, abs=0.05)


def test_dryden_exact_at_coarse_sample_period():
    model = DrydenTurbulence(W20_MPS, ALTITUDE_M, seed=5, sample_period_s=0.5)
    x = sample(model, 20_000, period_s=0.5)
    assert x.std(axis=0) == pytest.approx(model.sigma_uvw_mps, rel=0.10)


def test_dryden_sample_period_far_above_time_constants():
    model = DrydenTurbulence(60.0, 1.0, seed=8, sample_period_s=100.0)  # T / tau_w ~ 2000
    x = sample(model, 4000, period_s=100.0)
    assert np.all(np.isfinite(x))
    assert x.std(axis=0) == pytest.approx(model.sigma_uvw_mps, rel=0.10)


def test_dryden_holds_between_samples_and_ignores_call_rate():
    coarse = DrydenTurbulence(6.0, seed=4)
    fine = DrydenTurbulence(6.0, seed=4)
    t = 0.0
    for k in range(300):
        held = coarse.velocity_ned(k * PERIOD_S)
        for _ in range(10):
            assert fine.velocity_ned(t) == held
            t += 0.001


def test_dryden_direction_rotates_horizontal_axes():
    north = sample(DrydenTurbulence(6.0, seed=9, direction_rad=0.0), 500)
    east = sample(DrydenTurbulence(6.0, seed=9, direction_rad=math.pi / 2), 500)
    np.testing.assert_allclose(east[:, 1], north[:, 0], atol=1e-12)
    np.testing.assert_allclose(east[:, 0], -north[:, 1], atol=1e-12)
    np.testing.assert_array_equal(east[:, 2], north[:, 2])


def test_config_empty_is_no_wind():
    assert isinstance(wind_from_config({}), NoWind)


def test_config_builds_composite():
    wind = wind_from_config(
        {
            "constant_ned": [13.89, 0, 0],
            "gust": {"start_s": 1.0, "duration_s": 2.0, "amplitude_ned": [0, 4.0, 0]},
            "dryden": {"altitude_m": 5.0, "seed": 3, "sigma_scale": 0.0},
        }
    )
    assert wind.velocity_ned(2.0) == pytest.approx((13.89, 4.0, 0.0))
    assert wind.velocity_ned(10.0) == pytest.approx((13.89, 0.0, 0.0))


def test_config_dryden_defaults_follow_constant_wind():
    from_config = wind_from_config({"constant_ned": [0.0, 8.0, 0.0], "dryden": {"seed": 2}})
    direct = CompositeWind(
        ConstantWind([0.0, 8.0, 0.0]),
        DrydenTurbulence(8.0, direction_rad=math.pi / 2, seed=2),
    )
    for k in range(200):
        assert from_config.velocity_ned(k * 0.01) == direct.velocity_ned(k * 0.01)


@pytest.mark.parametrize(
    "config, match",
    [
        ({"bogus": 1}, "bogus"),
        ({"dryden": {"mean_wind_speed_mps": 5.0, "sead": 1}}, "sead"),
        ({"gust": {"start_s": 0.0, "duration_s": 1.0, "amplitude": [1, 0, 0]}}, "amplitude"),
        ({"gust": {"start_s": 0.0, "duration_s": 1.0}}, "amplitude_ned"),
        ({"constant_ned": [1.0, 2.0]}, "constant_ned"),
        ({"constant_ned": [1.0, float("nan"), 0.0]}, r"constant_ned\[1\]"),
        ({"gust": {"start_s": 0.0, "duration_s": -1.0, "amplitude_ned": [1, 0, 0]}}, "duration_s"),
        ({"gust": {"start_s": math.inf, "duration_s": 1.0, "amplitude_ned": [1, 0, 0]}}, "start_s"),
        ({"dryden": {"mean_wind_speed_mps": -3.0}}, "mean_wind_speed_mps"),
        ({"dryden": {"mean_wind_speed_mps": 3.0, "altitude_m": 0.0}}, "altitude_m"),
        ({"dryden": {"mean_wind_speed_mps": 3.0, "seed": -1}}, "seed"),
        ({"dryden": {"mean_wind_speed_mps": 3.0, "sample_period_s": 0.0}}, "sample_period_s"),
        (
            {"dryden": {"mean_wind_speed_mps": 3.0, "sigma_uvw_mps": [1.0, -1.0, 1.0]}},
            "sigma_uvw_mps",
        ),
        ({"dryden": [1, 2]}, "dryden"),
        ({"constant_ned": "abc"}, "constant_ned"),
    ],
)
def test_config_errors_name_the_bad_key(config, match):
    with pytest.raises(ValueError, match=match) as info:
        wind_from_config(config)
    assert "\n" not in str(info.value)
