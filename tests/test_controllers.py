"""LQR and MPC: MPC equals LQR where no constraint binds, constraints hold, the LQR fallback."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavquad.control.common import Weights
from mavquad.control.lqr import LQRController
from mavquad.control.mpc import MPCController
from mavquad.core.linear import discrete_model
from mavquad.core.vehicle import load_vehicle
from mavquad.planning.flatness import flat_reference
from mavquad.planning.trajectories import Hover, SmoothMove

VEHICLE = load_vehicle()
MODEL = discrete_model(VEHICLE, 0.01)
TILT = math.radians(45)


def _hover_window(length, position=(0.0, 0.0, -2.0)):
    ref = flat_reference(VEHICLE, Hover(position), np.arange(length) * 0.01)
    return ref.state, ref.wrench, ref.wrench_rate


def _state(offset):
    x = np.zeros(MODEL.nx)
    x[:12] = offset
    x[2] += -2.0
    x[12:] = VEHICLE.weight_n, 0, 0, 0
    return x


def test_mpc_equals_lqr_when_no_constraint_is_active():
    mpc = MPCController(VEHICLE, MODEL, horizon=30, eps=1e-7, max_iter=20000)
    lqr = LQRController(VEHICLE, MODEL)
    offset = np.zeros(12)
    offset[:3] = 0.05, -0.03, 0.02
    offset[9] = 0.1
    x = _state(offset)
    window = _hover_window(31)
    mpc_out, lqr_out = mpc.command(x, *window), lqr.command(x, *window)
    assert not mpc_out.fallback and not mpc_out.saturated
    np.testing.assert_allclose(mpc_out.wrench, lqr_out.wrench, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(mpc_out.predicted_state, lqr_out.predicted_state, atol=1e-5)


def test_mpc_differs_from_lqr_when_the_tilt_limit_binds():
    """A 3 m error: the LQR tilts past the limit, the MPC plans within it."""
    mpc = MPCController(VEHICLE, MODEL, horizon=20)
    lqr = LQRController(VEHICLE, MODEL)
    offset = np.zeros(12)
    offset[1] = 3.0
    x = _state(offset)
    window = _hover_window(21)
    mpc_out = mpc.command(x, *window)
    assert not mpc_out.fallback
    assert not np.allclose(mpc_out.wrench, lqr.command(x, *window).wrench, rtol=1e-2)


INSIDE_TILT = np.array([1, 1, 1, 0.5, 0.5, 1, 1, 1, 1, 0.2, 0.2, 1.0])
state_offsets = st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12).map(
    lambda v: np.array(v) * np.array([2, 2, 1, 0.3, 0.3, 1, 2, 2, 1, 1, 1, 1])
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(offset=state_offsets, target=st.tuples(*[st.floats(-3, 3)] * 3), yaw=st.floats(-3, 3))
def test_mpc_commands_respect_rotor_limits(offset, target, yaw):
    """Whatever the state and the move ahead, the QP's command fits every rotor's limits."""
    mpc = MPCController(VEHICLE, MODEL, horizon=20, tilt_max_rad=TILT)
    x = _state(offset)
    move = SmoothMove(x[:3], np.array(target), 1.0)
    ref = flat_reference(VEHICLE, move, np.arange(21) * 0.01)
    out = mpc.command(x, ref.state, ref.wrench, ref.wrench_rate)
    mixer = mpc.mixer
    thrusts = out.rotor_thrusts_n
    assert np.all(thrusts >= mixer.thrust_min_n - 1e-6)
    assert np.all(thrusts <= mixer.thrust_max_n + 1e-6)
    if not out.fallback:
        # the QP itself planned within limits, to OSQP's tolerance (out.wrench is rebuilt from
        # the clipped thrusts, so the check is on the wrench the QP asked for)
        planned = mixer.rotor_thrusts(out.info["planned_wrench"])
        assert np.all(planned >= mixer.thrust_min_n - 0.05)
        assert np.all(planned <= mixer.thrust_max_n + 0.05)


@settings(max_examples=40, deadline=None)
@given(offset=state_offsets.map(lambda v: v * INSIDE_TILT))
def test_mpc_predictions_stay_within_the_tilt_limit(offset):
    """Starting inside the limit, the plan keeps the tilt inside it (soft rows, exact penalty)."""
    mpc = MPCController(VEHICLE, MODEL, horizon=20, tilt_max_rad=TILT)
    out = mpc.command(_state(offset), *_hover_window(21))
    assert not out.fallback
    roll, pitch = out.predicted_state[3:5]
    assert math.hypot(roll, pitch) <= TILT + 1e-3


def test_failed_solve_falls_back_to_saturated_lqr():
    mpc = MPCController(VEHICLE, MODEL, horizon=20, max_iter=1)
    offset = np.zeros(12)
    offset[0] = 0.5
    out = mpc.command(_state(offset), *_hover_window(21))
    assert out.fallback and mpc.fallback_count == 1
    lqr = LQRController(VEHICLE, MODEL).command(_state(offset), *_hover_window(2))
    np.testing.assert_allclose(out.wrench, lqr.wrench)


def test_horizon_must_be_positive():
    with pytest.raises(ValueError, match="horizon"):
        MPCController(VEHICLE, MODEL, horizon=0)


def test_weights_shape():
    q = Weights().q_matrix(16)
    assert q.shape == (16, 16) and q[0, 0] > q[3, 3]
