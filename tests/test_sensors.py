"""Tests for mavquad.sim.sensors: noise statistics, exactness at zero sigma, yaw wrap,
validation."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mavquad.sim.sensors import SensorNoise

SIGMAS = {
    "sigma_position_m": 0.5,
    "sigma_velocity_mps": 0.2,
    "sigma_attitude_rad": 0.01,
    "sigma_rate_radps": 0.05,
}
EXPECTED_STD = np.repeat([0.5, 0.01, 0.2, 0.05], 3)  # state order: pos, att, vel, rate

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
in_range_yaw = st.floats(min_value=-math.pi, max_value=math.pi, exclude_min=True)


def draws(noise, state, n):
    """Return n stacked measurements of state."""
    return np.array([noise.measure(state) for _ in range(n)])


@given(st.lists(finite, min_size=12, max_size=12), in_range_yaw)
def test_zero_sigma_is_exact_copy(values, yaw):
    state = np.array(values)
    state[5] = yaw
    measured = SensorNoise(seed=1).measure(state)
    assert np.array_equal(measured, state)
    assert measured is not state


def test_noise_statistics_match_sigmas():
    state = np.linspace(-1.0, 1.0, 12)
    x = draws(SensorNoise(**SIGMAS, seed=3), state, 20_000)
    err = x - state
    np.testing.assert_allclose(err.std(axis=0), EXPECTED_STD, rtol=0.03)
    assert np.all(np.abs(err.mean(axis=0)) < 0.05 * EXPECTED_STD)
    corr = np.corrcoef(err.T)
    assert np.max(np.abs(corr - np.eye(12))) < 0.05


def test_measure_does_not_mutate_input():
    state = np.zeros(12)
    SensorNoise(**SIGMAS, seed=0).measure(state)
    assert np.all(state == 0.0)


def test_seeded_reproducibility():
    state = np.zeros(12)
    a = draws(SensorNoise(**SIGMAS, seed=5), state, 50)
    b = draws(SensorNoise(**SIGMAS, seed=5), state, 50)
    c = draws(SensorNoise(**SIGMAS, seed=6), state, 50)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


@given(st.floats(min_value=-100.0, max_value=100.0))
def test_yaw_wrapped_into_half_open_range(yaw):
    state = np.zeros(12)
    state[5] = yaw
    wrapped = SensorNoise(seed=0).measure(state)[5]
    assert -math.pi < wrapped <= math.pi
    assert math.cos(wrapped) == pytest.approx(math.cos(yaw), abs=1e-9)
    assert math.sin(wrapped) == pytest.approx(math.sin(yaw), abs=1e-9)


def test_yaw_noise_near_pi_stays_in_range():
    state = np.zeros(12)
    state[5] = math.pi
    yaws = draws(SensorNoise(sigma_attitude_rad=0.5, seed=2), state, 2000)[:, 5]
    assert np.all((yaws > -math.pi) & (yaws <= math.pi))
    assert np.any(yaws < 0.0) and np.any(yaws > 0.0)
    assert SensorNoise().measure(state)[5] == math.pi
    state[5] = -math.pi
    assert SensorNoise().measure(state)[5] == math.pi


@pytest.mark.parametrize("key", list(SIGMAS))
@pytest.mark.parametrize("bad", [-0.1, math.nan, math.inf, "1.0", None])
def test_bad_sigma_raises_naming_key(key, bad):
    with pytest.raises(ValueError, match=key):
        SensorNoise(**{key: bad})
    with pytest.raises(ValueError, match=key):
        SensorNoise.from_config({key: bad})


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_bad_seed_raises(bad):
    with pytest.raises(ValueError, match="seed"):
        SensorNoise(seed=bad)


def test_from_config_matches_constructor():
    state = np.ones(12)
    a = draws(SensorNoise.from_config({**SIGMAS, "seed": 4}), state, 20)
    b = draws(SensorNoise(**SIGMAS, seed=4), state, 20)
    assert np.array_equal(a, b)
    assert np.array_equal(SensorNoise.from_config({}).measure(state), state)


def test_from_config_rejects_unknown_key_and_non_mapping():
    with pytest.raises(ValueError, match="sigma_pos"):
        SensorNoise.from_config({"sigma_pos": 1.0})
    with pytest.raises(ValueError, match="mapping"):
        SensorNoise.from_config([("sigma_position_m", 1.0)])


def test_wrong_state_shape_raises():
    with pytest.raises(ValueError, match="shape"):
        SensorNoise().measure(np.zeros(9))
