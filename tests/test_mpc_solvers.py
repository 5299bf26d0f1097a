"""The MPC's QP backends and grids: each agrees with the exact solution of the same QP, equals
the LQR where no constraint binds, stays feasible from a bad start, and falls back when it
fails; and the paper's raw step, planned by the MPC that plans the move, beats the paper."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavquad.analysis.experiments import experiment_runs, fly_run
from mavquad.control.common import model_reference
from mavquad.control.config import PLANNED_MOVE, ControllerConfig
from mavquad.control.horizon import HorizonGrid, lqr_consistent_stage_cost
from mavquad.control.lqr import LQRController
from mavquad.control.mpc import BACKENDS, MPCController
from mavquad.control.qp import ITERATION_LIMIT, ROTOR_TOLERANCE_N, SOLVED, TILT_NORMALS, Answer
from mavquad.control.qp_exact import ExactQP
from mavquad.core.linear import discrete_model
from mavquad.core.vehicle import GRAVITY_MPS2, load_vehicle
from mavquad.planning.bound import time_optimal_move
from mavquad.planning.flatness import flat_reference
from mavquad.planning.paper import PAPER_TABLE_II
from mavquad.planning.trajectories import Hover

VEHICLE = load_vehicle()
MODEL = discrete_model(VEHICLE, 0.01)
GRIDS = {"uniform": HorizonGrid.graded(20), "graded": HorizonGrid.graded(20, 2, 10)}


def _mpc(solver, grid, **kwargs):
    return MPCController(
        VEHICLE, MODEL, horizon=GRIDS[grid], solver=solver, solve_time_limit_s=math.inf, **kwargs
    )


def _hover_window(grid):
    nodes = GRIDS[grid].node_ticks
    ref = flat_reference(VEHICLE, Hover((0.0, 0.0, -2.0)), np.arange(nodes[-1] + 1) * 0.01)
    return [a[nodes] for a in (ref.state, ref.wrench, ref.wrench_rate)]


def _state(dy_m, vy_mps=0.0, roll_rad=0.0):
    x = np.zeros(MODEL.nx)
    x[1], x[2], x[3], x[7] = dy_m, -2.0, roll_rad, vy_mps
    x[12] = VEHICLE.weight_n
    return x


def _sinking_state(vz_mps):
    """At the hover, sinking at vz_mps (NED): only the rotors' upper limit binds in braking."""
    x = _state(0.0)
    x[8] = vz_mps
    return x


def _share_of_full_scale(a, b, mixer):
    scale = np.concatenate([[4 * mixer.thrust_max_n], mixer.torque_scale_nm])
    return float(np.max(np.abs(a - b) / scale))


# Distances from the exact solution measured (share of full scale): DAQP 1e-8 (the exact
# solution's own accuracy), PIQP 1e-6 (8.6e-6 on the graded grid with a rotor at its limit),
# OSQP 1.4e-3 on the uniform grid but 0.16 on the graded one (ADMM at eps 1e-4 on the coarse
# stages' larger, non-diagonal weights): the bounds are about 3x those; OSQP's graded case is
# the reason it is not the default
AGREEMENT = {
    ("daqp", "uniform"): 5e-8,
    ("daqp", "graded"): 5e-8,
    ("piqp", "uniform"): 5e-6,
    ("piqp", "graded"): 2.5e-5,
    ("osqp", "uniform"): 5e-3,
    ("osqp", "graded"): 0.5,
}


@pytest.mark.parametrize("grid", GRIDS)
@pytest.mark.parametrize("solver", BACKENDS)
@pytest.mark.parametrize("dy_m, constrained", [(0.3, False), (2.0, True)])
def test_backends_agree_with_the_exact_solution(solver, grid, dy_m, constrained):
    x, window = _state(dy_m, vy_mps=dy_m), _hover_window(grid)
    mpc = _mpc(solver, grid)
    out = mpc.command(x, *window)
    exact_u, exact_active = ExactQP(mpc).solve(x, window)
    assert exact_active == constrained
    assert out.info["status"] == SOLVED
    assert bool(mpc.last_active_constraints()) == constrained
    distance = _share_of_full_scale(out.info["planned_wrench"], exact_u, mpc.mixer)
    assert distance <= AGREEMENT[solver, grid]


@pytest.mark.parametrize("solver", ("daqp", "piqp"))
@pytest.mark.parametrize(
    "x, binds",
    [
        (_state(0.3, vy_mps=0.3), ()),
        (_state(2.0), ("rotors", "tilt")),
        (_sinking_state(3.0), ("rotors",)),
    ],
    ids=("free", "tilt", "rotors"),
)
def test_the_condensed_backends_call_their_solver_only_where_a_limit_binds(solver, x, binds):
    """The unconstrained plan is flown without a solve (0 iterations) where it keeps every
    limit; where the exact plan touches one, the solver runs and agrees with the exact one."""
    window = _hover_window("graded")
    mpc = _mpc(solver, "graded")
    out = mpc.command(x, *window)
    exact_u, _ = ExactQP(mpc).solve(x, window)
    assert out.info["status"] == SOLVED
    assert set(binds) <= set(mpc.last_active_constraints())
    assert (out.info["iterations"] == 0) == (not binds)
    distance = _share_of_full_scale(out.info["planned_wrench"], exact_u, mpc.mixer)
    assert distance <= AGREEMENT[solver, "graded"]


# Off the hover by up to 1 m, 1 m/s, 0.2 rad and 2 rad/s per axis, all scaled by 0.05-1: a
# fifth of the ticks free, the rest with a limit bound somewhere in the 1.8 s ahead
hover_offsets = st.tuples(
    st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12), st.floats(0.05, 1.0)
).map(lambda d: np.array(d[0]) * d[1] * np.array([1, 1, 0.5, 0.2, 0.2, 1, 1, 1, 1, 2, 2, 2]))
# The unconstrained plan's first command from DAQP's own solve of the same tick (the check
# skipped): at most 6.4e-9 of full scale over 393 free ticks of this distribution, by hand.
# (From the exact solution it is up to 2.4e-5 on some: there Clarabel is the one off, as DAQP's
# solve agrees with the plan to 3e-9.)
FREE_PLAN_AGREEMENT = 2e-8


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(offset=hover_offsets)
def test_the_unconstrained_plan_is_flown_only_where_it_is_the_solution(offset):
    """Whatever the state, DAQP's command is the one its own solve gives with the check skipped
    (0 iterations when the unconstrained plan was flown), and a plan flown without a solve is
    one whose exact solution touches no limit."""
    x = _state(0.0)
    x[:12] += offset
    window = _hover_window("graded")
    mpc = _mpc("daqp", "graded")
    out = mpc.command(x, *window)
    solving = _mpc("daqp", "graded")
    solving.backend.qp.free_answer = lambda data: None  # always the solver
    solved = solving.command(x, *window)
    assert out.info["status"] == solved.info["status"] == SOLVED
    distance = _share_of_full_scale(
        out.info["planned_wrench"], solved.info["planned_wrench"], mpc.mixer
    )
    assert distance <= FREE_PLAN_AGREEMENT
    if out.info["iterations"] == 0:
        assert not ExactQP(mpc).solve(x, window)[1]


@pytest.mark.parametrize(
    "limit", ["rotor_lower_n", "rotor_upper_n", "tilt_lower_rad", "tilt_upper_rad", "floor_upper_m"]
)
def test_the_unconstrained_plan_is_refused_by_any_limit_it_breaks(limit):
    """One limit moved a micro-unit inside the unconstrained plan's extreme value on its side
    (a thrust, a tilt row, the height) makes the plan refused; a micro-unit outside, kept."""
    mpc = _mpc("daqp", "graded")
    data, _, _ = mpc.tick_data(_state(0.3, vy_mps=0.3), *_hover_window("graded"))
    free = mpc.backend.qp.free_answer(data)
    planned = {
        "rotor": free.corrections @ mpc.mixer.inverse.T,
        "tilt": free.errors[:, 3:5] @ TILT_NORMALS.T,
        "floor": free.errors[:, 2],
    }[limit.split("_")[0]]
    upper = "upper" in limit
    extreme = np.unravel_index(np.argmax(planned) if upper else np.argmin(planned), planned.shape)
    for inside, refused in ((1e-6, True), (-1e-6, False)):
        moved = getattr(data, limit).copy()
        moved[extreme] = planned[extreme] - inside if upper else planned[extreme] + inside
        answer = mpc.backend.qp.free_answer(replace(data, **{limit: moved}))
        assert (answer is None) == refused


@pytest.mark.parametrize("grid", GRIDS)
@pytest.mark.parametrize("solver", ("daqp", "piqp"))
def test_mpc_equals_lqr_where_no_constraint_is_active_on_every_grid(solver, grid):
    """The coarse stages' weights keep the LQR's cost-to-go (`horizon` module): unconstrained,
    the first command is the LQR's to the solver's accuracy (AGREEMENT) on the graded grid as
    on the uniform one (DAQP 1e-10; with the coarse stages weighted Q·steps instead, 16 %)."""
    x, window = _state(0.3, vy_mps=0.3), _hover_window(grid)
    mpc = _mpc(solver, grid)
    out = mpc.command(x, *window)
    assert mpc.last_active_constraints() == ()
    x_ref, u_ref = model_reference(MODEL, VEHICLE.motor_time_constant_s, *window)
    lqr_u = LQRController(VEHICLE, MODEL).law(x, x_ref[0], u_ref[0])
    assert (
        _share_of_full_scale(out.info["planned_wrench"], lqr_u, mpc.mixer)
        <= AGREEMENT[solver, grid]
    )


def test_coarse_stage_cost_keeps_the_lqrs_riccati_solution():
    riccati = LQRController(VEHICLE, MODEL).riccati
    coarse = discrete_model(VEHICLE, 0.1)
    r = np.diag([0.05, 20.0, 20.0, 20.0])
    q_c, r_c = lqr_consistent_stage_cost(riccati, coarse, r)
    a, b = coarse.a, coarse.b
    gain = np.linalg.solve(r_c + b.T @ riccati @ b, b.T @ riccati @ a)
    image = q_c + a.T @ riccati @ (a - b @ gain)
    np.testing.assert_allclose(image, riccati, rtol=1e-6, atol=1e-6 * np.abs(riccati).max())
    assert np.linalg.eigvalsh(q_c)[0] >= -1e-9 * np.abs(q_c).max()


@pytest.mark.parametrize("grid", GRIDS)
@pytest.mark.parametrize("solver", BACKENDS)
def test_soft_constraints_keep_a_bad_start_feasible(solver, grid):
    """Rolled 60° (past the 45° limit), 3 m off and moving away at 3 m/s, below the floor:
    no plan can keep the hard limits from the first stage; with them soft the QP solves, and
    the rotor limits (hard) hold."""
    x = _state(3.0, vy_mps=3.0, roll_rad=math.radians(60))
    x[2] = 0.5  # 0.5 m below the floor (NED z down, the floor at 0)
    mpc = _mpc(solver, grid)
    out = mpc.command(x, *_hover_window(grid))
    assert out.info["status"] == SOLVED and not out.fallback
    assert mpc.rotor_excess_n(out.info["planned_wrench"]) <= ROTOR_TOLERANCE_N


@pytest.mark.parametrize("grid", GRIDS)
@pytest.mark.parametrize("solver", BACKENDS)
def test_a_failed_solve_falls_back_to_the_saturated_lqr(solver, grid):
    x, window = _state(2.0), _hover_window(grid)
    mpc = _mpc(solver, grid, max_iter=1)
    out = mpc.command(x, *window)
    assert out.fallback and out.info["status"] == ITERATION_LIMIT
    assert mpc.fallback_count == 1
    lqr = LQRController(VEHICLE, MODEL).command(x, *(w[:2] for w in window))
    np.testing.assert_allclose(out.wrench, lqr.wrench)


@pytest.mark.parametrize("grid", GRIDS)
def test_a_failed_solve_flies_the_last_plan_interpolated_between_nodes(grid):
    """After one solve, a failing one at tick 5 flies the plan's stage holding tick 5 (on the
    graded grid: the third, 0.02-0.12 s) with the LQR's feedback on the departure from the
    plan's state there, interpolated between its nodes."""
    x, window = _state(0.3), _hover_window(grid)
    mpc = _mpc("daqp", grid)
    mpc.command(x, *window)
    errors, corrections = mpc._plan
    mpc.backend.solve = lambda data, started_s: Answer("failed", 0)
    mpc._plan_age = 4  # four ticks flown on the plan
    x_ref, u_ref = model_reference(MODEL, VEHICLE.motor_time_constant_s, *window)
    nodes = GRIDS[grid].node_ticks
    k = int(np.searchsorted(nodes, 5, side="right") - 1)
    share = (5 - nodes[k]) / (nodes[k + 1] - nodes[k])
    planned_error = (1 - share) * errors[k] + share * errors[k + 1]
    planned_x = x_ref[0] + planned_error
    out = mpc.command(planned_x, *window)
    assert out.fallback
    np.testing.assert_allclose(out.info["planned_wrench"], u_ref[0] + corrections[k], atol=1e-9)


def test_solver_must_be_known():
    with pytest.raises(ValueError, match="solver"):
        MPCController(VEHICLE, MODEL, solver="cplex")
    with pytest.raises(ValueError, match="solver"):
        ControllerConfig(solver="cplex")


def test_the_first_step_is_one_period():
    with pytest.raises(ValueError, match="first step"):
        MPCController(VEHICLE, MODEL, horizon=HorizonGrid((10, 10)))


def test_an_agile_vehicle_gets_an_mpc_on_shorter_steps():
    """RotorPy's hummingbird has no convex LQR-consistent cost on 0.1 s steps (nor the
    crazyflie on any coarse step): its MPC halves them, with a warning, rather than refuse the
    vehicle (an identified crazyflie file could not fly at all)."""
    hummingbird, crazyflie = load_vehicle("rotorpy_hummingbird"), load_vehicle("crazyflie")
    with pytest.warns(UserWarning, match="coarse steps halved"):
        mpc = ControllerConfig().build_controller(hummingbird)
    assert mpc.grid == HorizonGrid.graded(20, 2, 5)
    with pytest.warns(UserWarning, match="coarse steps halved"):
        mpc = ControllerConfig().build_controller(crazyflie)
    assert mpc.grid == HorizonGrid.graded(20)
    assert ControllerConfig().build_controller(VEHICLE).grid == HorizonGrid.graded(20, 2, 10)


# The paper's raw step with the MPC that plans the move (PLANNED_MOVE), against the paper's
# Table II and the LQR flown the same way. Measured (rise s / settle s / overshoot %): MPC
# x 0.56 / 1.62 / 3.4, y 0.60 / 1.02 / 1.5, z 0.86 / 1.59 / 0; LQR x 0.71 / 1.38 / 0.2,
# y 0.79 / 1.55 / 0, z 0.81 / 1.57 / 0. (z rises slower than the paper's 0.77 s: not asserted.)
@pytest.fixture(scope="module")
def raw_step():
    runs = {
        r.label: r
        for r in experiment_runs("step", VEHICLE, 0, ControllerConfig(**PLANNED_MOVE))
        if "raw" in r.label
    }
    return {label: fly_run(VEHICLE, run)[1] for label, run in runs.items()}


def test_raw_step_mpc_keeps_every_constraint_without_a_fallback(raw_step):
    mpc = raw_step["mpc_raw"]
    assert mpc["fallback_ticks"] == 0
    assert not mpc["tilt_limit_exceeded"] and mpc["motor_saturation_ticks"] == 0
    assert raw_step["lqr_raw"]["tilt_limit_exceeded"]  # the LQR does not


def test_raw_step_mpc_beats_the_paper_in_x_and_y(raw_step):
    step = raw_step["mpc_raw"]["step"]
    for axis in ("x", "y"):
        rise, settle, overshoot = PAPER_TABLE_II[axis]
        assert step[axis]["rise_s"] < rise and step[axis]["settle_s"] < settle
        assert step[axis]["overshoot_pct"] < overshoot
    assert step["z"]["settle_s"] < PAPER_TABLE_II["z"][1]
    assert step["z"]["overshoot_pct"] < PAPER_TABLE_II["z"][2]


def test_raw_step_mpc_rises_faster_than_the_lqr_in_x_and_y(raw_step):
    mpc, lqr = raw_step["mpc_raw"]["step"], raw_step["lqr_raw"]["step"]
    for axis in ("x", "y"):
        assert mpc[axis]["rise_s"] < lqr[axis]["rise_s"]


def test_an_in_process_flight_depends_on_its_configuration_only():
    """No time limit in process and fixed iteration limits: the raw step flown twice is the
    same flight to the last bit (the wall-clock columns aside)."""
    run = next(
        r
        for r in experiment_runs("step", VEHICLE, 0, ControllerConfig(**PLANNED_MOVE))
        if r.label == "mpc_raw"
    )
    first, second = fly_run(VEHICLE, run)[0], fly_run(VEHICLE, run)[0]
    for column in ("x", "y", "z", "roll", "pitch", "m1", "m2", "m3", "m4", "fallback"):
        np.testing.assert_array_equal(first[column], second[column])


def test_the_time_optimal_bound_is_bang_bang_at_the_tilt_limit():
    """Without drag, a rest-to-rest move of d at 45° (a = g) takes 2 sqrt(d / g); drag and a
    crosswind (which takes its share of the tilt) make it longer."""
    no_drag = replace(VEHICLE, drag_coefficient=0.0)
    bound = time_optimal_move(no_drag, 5.0, math.radians(45))
    assert bound.arrival_s == pytest.approx(2 * math.sqrt(5.0 / GRAVITY_MPS2), rel=2e-3)
    still = time_optimal_move(VEHICLE, 5.0, math.radians(45))
    windy = time_optimal_move(VEHICLE, 5.0, math.radians(45), crosswind_mps=50 / 3.6)
    assert bound.arrival_s < still.arrival_s
    # holding the line against 50 km/h takes 41° of the 45°: 1.51x as long (measured; 1.02x
    # with the crosswind's sideways drag left out)
    assert windy.arrival_s > 1.3 * still.arrival_s
