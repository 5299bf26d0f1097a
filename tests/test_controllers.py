"""LQR and MPC: MPC equals LQR where no constraint binds, constraints hold, the fallbacks."""

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavquad.control.common import Weights, model_reference
from mavquad.control.config import ControllerConfig, ControllerConfigError, load_controller_config
from mavquad.control.lqr import LQRController
from mavquad.control.mpc import ROTOR_LIMITS_MISSED, MPCController
from mavquad.control.qp import ITERATION_LIMIT, ROTOR_TOLERANCE_N, TIMED_OUT
from mavquad.core.linear import discrete_model
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import load_vehicle
from mavquad.planning.flatness import flat_reference
from mavquad.planning.trajectories import Hover, SmoothMove

VEHICLE = load_vehicle()
MODEL = discrete_model(VEHICLE, 0.01)
MIXER = Mixer.for_vehicle(VEHICLE)
TILT = math.radians(45)
# Tests that check the QP's answer give it time: they test the plan, not this machine's speed
UNHURRIED_S = 1.0


def _mpc(tilt_max_rad=TILT, **kwargs):
    return MPCController(
        VEHICLE,
        MODEL,
        horizon=20,
        tilt_max_rad=tilt_max_rad,
        solve_time_limit_s=UNHURRIED_S,
        **kwargs,
    )


def _hover_window(length, position=(0.0, 0.0, -2.0)):
    ref = flat_reference(VEHICLE, Hover(position), np.arange(length) * 0.01)
    return ref.state, ref.wrench, ref.wrench_rate


def _move_window(start, target, length=21):
    ref = flat_reference(VEHICLE, SmoothMove(start, target, 1.0), np.arange(length) * 0.01)
    return ref.state, ref.wrench, ref.wrench_rate


def _state(offset):
    x = np.zeros(MODEL.nx)
    x[:12] = offset
    x[2] += -2.0
    x[12:] = VEHICLE.weight_n, 0, 0, 0
    return x


def _position_offset(dy_m):
    offset = np.zeros(12)
    offset[1] = dy_m
    return offset


def _infeasible_move(position_offset, target):
    """(x, window) for a move to `target` in 1 s from hover at `position_offset` off (0, 0, -2)."""
    offset = np.zeros(12)
    offset[:3] = position_offset
    x = _state(offset)
    return x, _move_window(x[:3], np.array(target))


def _rotor_excess_n(wrench):
    """How far outside [f_min, f_max] the rotor thrusts of an unclipped wrench lie (0: inside)."""
    thrusts = np.linalg.solve(MIXER.matrix, wrench)
    return max(0.0, np.max(thrusts - MIXER.thrust_max_n), np.max(MIXER.thrust_min_n - thrusts))


def _plan_tilt_rad(out):
    """The largest tilt over the QP's planned states (roll² + pitch² bounds the true tilt)."""
    plan = out.info["planned_states"]
    return float(np.max(np.hypot(plan[:, 3], plan[:, 4])))


def _lqr_wrench(x, window):
    """The LQR law's wrench before any clipping."""
    x_ref, u_ref = model_reference(MODEL, VEHICLE.motor_time_constant_s, *window)
    return LQRController(VEHICLE, MODEL).law(x, x_ref[0], u_ref[0])


def test_mpc_equals_lqr_when_no_constraint_is_active():
    mpc = MPCController(
        VEHICLE, MODEL, horizon=30, eps=1e-7, max_iter=20000, solve_time_limit_s=UNHURRIED_S
    )
    lqr = LQRController(VEHICLE, MODEL)
    offset = np.zeros(12)
    offset[:3] = 0.05, -0.03, 0.02
    offset[9] = 0.1
    x = _state(offset)
    window = _hover_window(31)
    mpc_out, lqr_out = mpc.command(x, *window), lqr.command(x, *window)
    assert not mpc_out.fallback and not mpc_out.saturated
    assert mpc.last_active_constraints() == ()
    np.testing.assert_allclose(mpc_out.wrench, lqr_out.wrench, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(mpc_out.predicted_state, lqr_out.predicted_state, atol=1e-5)


def test_mpc_plans_within_the_rotor_limits_that_the_lqr_law_exceeds():
    """A 3 m error: the LQR law asks 12 N past a rotor's limit; the QP plans on the limit."""
    x, window = _state(_position_offset(3.0)), _hover_window(21)
    assert _rotor_excess_n(_lqr_wrench(x, window)) > 5.0
    mpc = _mpc()
    out = mpc.command(x, *window)
    assert out.info["status"] == "solved" and not out.fallback
    assert _rotor_excess_n(out.info["planned_wrench"]) <= ROTOR_TOLERANCE_N
    assert "rotors" in mpc.last_active_constraints()


def test_mpc_plan_holds_a_tilt_that_the_unlimited_plan_exceeds():
    """A 2 m error: with the limit at 89° the plan leans to 73°; with 45° it stays within."""
    x, window = _state(_position_offset(2.0)), _hover_window(21)
    unlimited = _mpc(tilt_max_rad=math.radians(89)).command(x, *window)
    assert _plan_tilt_rad(unlimited) > TILT + 0.2
    mpc = _mpc()
    limited = mpc.command(x, *window)
    assert not limited.fallback and "tilt" in mpc.last_active_constraints()
    assert _plan_tilt_rad(limited) <= TILT + 1e-3


level_starts = st.tuples(
    st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
).map(lambda pv: np.concatenate([pv[0], np.zeros(3), pv[1], np.zeros(3)]))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(offset=level_starts)
def test_mpc_plan_stays_within_the_tilt_limit(offset):
    """Level, up to 2 m and 1 m/s off per axis: the whole plan stays within 45°. (Moving away
    at 2.8 m/s the last stages lean 2° past: see TILT_SLACK_LINEAR.)"""
    out = _mpc().command(_state(offset), *_hover_window(21))
    assert not out.fallback, out.info["status"]
    assert _plan_tilt_rad(out) <= TILT + 1e-3


state_offsets = st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12).map(
    lambda v: np.array(v) * np.array([2, 2, 1, 0.3, 0.3, 1, 2, 2, 1, 1, 1, 1])
)
# Moves over 1 s (smoothstep7: the peak acceleration is 7.5 m/s² per metre): at most 1 m down
# keeps the flat reference's thrust above zero; 1.5-3 m down asks to fall faster than gravity
flyable_moves = st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 1))
unflyable_moves = st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(1.5, 3))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(offset=state_offsets, move=flyable_moves)
def test_mpc_commands_respect_rotor_limits(offset, move):
    """Whatever the state and the move ahead, the QP solves and its planned first command,
    before the mixer clips it, fits every rotor's limits to 1e-3 N (the LQR law's mostly does
    not: with the rotor rows dropped this test fails)."""
    x = _state(offset)
    out = _mpc().command(x, *_move_window(x[:3], x[:3] + move))
    assert not out.fallback, out.info["status"]
    assert _rotor_excess_n(out.info["planned_wrench"]) <= ROTOR_TOLERANCE_N


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(offset=state_offsets, move=unflyable_moves)
def test_mpc_solved_only_within_rotor_limits(offset, move):
    """On a reference asking 10³ N·m, OSQP's relative tolerance is loose: a plan still past the
    rotor limits after polishing and refinement is not called solved, and the LQR flies."""
    x = _state(offset)
    out = _mpc().command(x, *_move_window(x[:3], x[:3] + move))
    assert out.fallback == (out.info["status"] != "solved")
    if not out.fallback:
        assert _rotor_excess_n(out.info["planned_wrench"]) <= ROTOR_TOLERANCE_N


def test_issue_case_solves_within_rotor_limits():
    """Seed 15's draw: OSQP called it solved 0.065 N past the limits; refined, it is on them."""
    x, window = _infeasible_move((1.5, 0.0, 0.0), (1.4921875, 0.0, 0.75))
    out = _mpc().command(x, *window)
    assert out.info["status"] == "solved"
    assert _rotor_excess_n(out.info["planned_wrench"]) <= ROTOR_TOLERANCE_N


def test_plan_past_the_rotor_limits_falls_back_to_lqr():
    """A draw whose first solve lands outside the rotor limits (hypothesis found it): either the
    refinement, in the time it has left, brings the plan within them, or the LQR flies the tick
    and says why; never a plan past the limits.  It hangs on OSQP's numerics and on the time
    the refinement gets, so a new OSQP may need a new draw."""
    offset = np.zeros(12)
    offset[10] = -0.5625
    x = _state(offset)
    window = _move_window(x[:3], np.array([-2.5859375, 0.0, 2.75]))
    mpc = _mpc()
    out = mpc.command(x, *window)
    if not out.fallback:
        assert _rotor_excess_n(out.info["planned_wrench"]) <= ROTOR_TOLERANCE_N
        return
    assert out.info["status"] in (ROTOR_LIMITS_MISSED, TIMED_OUT)
    lqr = LQRController(VEHICLE, MODEL).command(x, *(w[:2] for w in window))
    np.testing.assert_allclose(out.wrench, lqr.wrench)


def test_slow_solve_falls_back_at_the_time_limit():
    """Cold on an unflyable move OSQP needs ~1300 iterations (~40 ms); the default limit, 40 %
    of the 10 ms tick, stops it and the LQR flies. (Its wall time is not asserted: on a shared
    machine a descheduled solve is slow whatever the limit; iterations only shrink under load.)"""
    x, window = _infeasible_move((1.5, 0.0, 0.0), (1.4921875, 0.0, 0.75))
    mpc = MPCController(VEHICLE, MODEL, horizon=20, tilt_max_rad=TILT, solver="osqp")
    assert mpc.solve_time_limit_s == pytest.approx(0.4 * MODEL.dt_s)
    out = mpc.command(x, *window)
    assert out.fallback and out.info["status"] == TIMED_OUT
    assert mpc.timeout_count == mpc.fallback_count == 1
    assert out.info["iterations"] < 1000


def test_failed_solve_falls_back_to_saturated_lqr():
    mpc = MPCController(VEHICLE, MODEL, horizon=20, max_iter=1, solve_time_limit_s=UNHURRIED_S)
    offset = np.zeros(12)
    offset[0] = 0.5
    out = mpc.command(_state(offset), *_hover_window(21))
    assert out.fallback and mpc.fallback_count == 1 and mpc.timeout_count == 0
    assert out.info["status"] == ITERATION_LIMIT
    lqr = LQRController(VEHICLE, MODEL).command(_state(offset), *_hover_window(2))
    np.testing.assert_allclose(out.wrench, lqr.wrench)


def _max_tilt_deg(controller, x, window, fail_after_first=False, ticks=19):
    """The largest tilt over `ticks` ticks of the linear model under the controller's commands
    (every solve after the first made to fail, if asked), from x toward the window's hover."""
    x_ref, u_ref = model_reference(MODEL, VEHICLE.motor_time_constant_s, *window)
    tilts = []
    for k in range(ticks):
        if fail_after_first and k == 1:
            controller.backend.set_iteration_limit(1)
        out = controller.command(x, *window)
        x = x_ref[0] + MODEL.a @ (x - x_ref[0]) + MODEL.b @ (out.wrench - u_ref[0])
        tilts.append(math.degrees(math.hypot(x[3], x[4])))
    return max(tilts)


def test_failed_solves_fly_the_last_plan_within_the_tilt_limit():
    """From 2 m off, the first solve plans on the 45° limit; with every solve after it failing,
    the plan's later stages (under the LQR's feedback) fly the model within the limit as the
    solved MPC does (43.5° and 44.2° measured), where the LQR alone leans to 72°."""
    x, window = _state(_position_offset(2.0)), _hover_window(21)
    solved = _max_tilt_deg(_mpc(), x, window)
    mpc = _mpc()
    shifted = _max_tilt_deg(mpc, x, window, fail_after_first=True)
    assert mpc.fallback_count == 18
    lqr = _max_tilt_deg(LQRController(VEHICLE, MODEL), x, window)
    print(f"max tilt: solved {solved:.1f}°, shifted plan {shifted:.1f}°, LQR {lqr:.1f}°")
    assert lqr > 60.0 and solved <= 45.0
    assert shifted <= 45.0


def test_a_failed_solve_on_the_plan_flies_the_plans_next_input():
    """Where the last solve's plan said the vehicle would be, the fallback adds no feedback: it
    flies the plan's input for this tick (stage 1), not its first again or its next (0.3 m off,
    they differ by 0.2 N)."""
    x, window = _state(_position_offset(0.3)), _hover_window(21)
    x_ref, u_ref = model_reference(MODEL, VEHICLE.motor_time_constant_s, *window)
    mpc = _mpc()
    first = mpc.command(x, *window)
    x_planned = (
        x_ref[0] + MODEL.a @ (x - x_ref[0]) + MODEL.b @ (first.info["planned_wrench"] - u_ref[0])
    )
    mpc.backend.set_iteration_limit(1)
    out = mpc.command(x_planned, *window)
    assert out.fallback
    _, corrections = mpc._plan
    np.testing.assert_allclose(out.info["planned_wrench"], u_ref[0] + corrections[1], atol=1e-3)


def test_horizon_must_be_positive():
    with pytest.raises(ValueError, match="horizon"):
        MPCController(VEHICLE, MODEL, horizon=0)


def test_solve_time_limit_must_be_positive():
    with pytest.raises(ValueError, match="time limit"):
        MPCController(VEHICLE, MODEL, solve_time_limit_s=0.0)


def test_weights_shape():
    q = Weights().q_matrix(16)
    assert q.shape == (16, 16) and q[0, 0] > q[3, 3]


def test_the_shipped_controller_settings_are_the_defaults():
    """examples/controller.toml lists every key at its default: reading it changes nothing."""
    path = Path(__file__).parent.parent / "examples" / "controller.toml"
    assert load_controller_config(path) == ControllerConfig()


def test_controller_settings_override_the_defaults(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(
        'solver = "osqp"\nhorizon_step_s = "none"\nguard = false\n[weights]\nposition = 300\n'
    )
    config = load_controller_config(path)
    assert config.solver == "osqp" and config.horizon_step_s is None and config.guard is None
    assert config.grid.uniform and config.weights.position == 300.0
    assert config.weights.attitude == Weights().attitude


def test_controller_settings_mistakes_are_each_named_on_a_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(
        'solver = "cplex"\nhorizon = 2.5\ncolour = "red"\n'
        '[weights]\nposition = "high"\nspeed = 3\n[guard]\njump_m = -1.0\n'
    )
    with pytest.raises(ControllerConfigError) as raised:
        load_controller_config(path)
    lines = str(raised.value).splitlines()
    assert len(lines) == 6, lines
    words = ("solver must", "horizon must", "'colour'", "position must", "weights.speed", "jump_m")
    for word in words:
        assert sum(word in line for line in lines) == 1, (word, lines)
    assert all(line.startswith(f"controller settings {path}: ") for line in lines)


def test_controller_settings_range_errors_name_the_key(tmp_path):
    path = tmp_path / "range.toml"
    path.write_text("tilt_max_deg = 95.0\n")
    with pytest.raises(ControllerConfigError, match="tilt_max_deg must be in"):
        load_controller_config(path)
