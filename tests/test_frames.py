"""The sign of every frame conversion: NED/FRD, ZYX Euler, quaternions, the paper's z-up, the
mixer's torques and the actuator normalization."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mavquad.core.dynamics import derivative, hover_wrench, rk4_step
from mavquad.core.frames import (
    attitude_and_thrust,
    euler_from_quaternion,
    euler_from_rotation,
    euler_rate_matrix,
    ned_to_paper,
    paper_to_ned,
    quaternion_from_euler,
    rotation_body_to_ned,
    tilt_rad,
    wrap_angle,
)
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import load_vehicle

angles = st.tuples(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))


def test_paper_altitude_is_negative_ned_z():
    np.testing.assert_array_equal(paper_to_ned((1.0, 2.0, 3.0)), [1.0, 2.0, -3.0])
    np.testing.assert_array_equal(ned_to_paper(paper_to_ned((1.0, 2.0, 3.0))), [1.0, 2.0, 3.0])


def test_body_axes_in_ned():
    # yaw +90 deg: the nose (body x) points east
    np.testing.assert_allclose(
        rotation_body_to_ned(0, 0, math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12
    )
    # pitch up: the nose points up (negative NED z)
    assert (rotation_body_to_ned(0, 0.3, 0) @ [1, 0, 0])[2] < 0
    # roll right: the right wing (body y) points down (positive NED z)
    assert (rotation_body_to_ned(0.3, 0, 0) @ [0, 1, 0])[2] > 0


def test_thrust_tilt_accelerates_the_way_a_pilot_expects():
    vehicle = load_vehicle()
    hover = hover_wrench(vehicle)
    args = (np.zeros(3), vehicle.mass_kg, vehicle.inertia_kg_m2)
    pitched_up = derivative([0, 0, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0], hover, *args)
    rolled_right = derivative([0, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0, 0], hover, *args)
    assert pitched_up[6] < 0  # nose up: backwards (south)
    assert rolled_right[7] > 0  # right wing down: to the east
    more_thrust = derivative([0] * 12, hover * 1.1, *args)
    assert more_thrust[8] < 0  # climbs: NED z decreases


@given(angles)
def test_quaternion_and_rotation_round_trip(rpy):
    roll, pitch, yaw = rpy
    q = quaternion_from_euler(roll, pitch, yaw)
    assert abs(sum(c * c for c in q) - 1.0) < 1e-12
    back = euler_from_quaternion(q)
    np.testing.assert_allclose(rotation_body_to_ned(*back), rotation_body_to_ned(*rpy), atol=1e-9)
    np.testing.assert_allclose(
        rotation_body_to_ned(*euler_from_rotation(rotation_body_to_ned(*rpy))),
        rotation_body_to_ned(*rpy),
        atol=1e-9,
    )


def test_quaternion_convention_is_mavlinks():
    assert quaternion_from_euler(0, 0, 0) == (1.0, 0.0, 0.0, 0.0)
    w, x, y, z = quaternion_from_euler(0, 0, math.pi / 2)
    assert math.isclose(w, z) and z > 0 and x == 0 and y == 0  # +yaw about +z (down)


@given(angles)
def test_euler_rate_matrix_matches_rotation_derivative(rpy):
    roll, pitch, yaw = rpy
    omega = np.array([0.3, -0.2, 0.5])
    rates = euler_rate_matrix(roll, pitch) @ omega
    h = 1e-6
    r_dot = (
        rotation_body_to_ned(*(np.array(rpy) + h * rates))
        - rotation_body_to_ned(*(np.array(rpy) - h * rates))
    ) / (2 * h)
    skew = rotation_body_to_ned(*rpy).T @ r_dot  # R^T R' = [ω]x
    np.testing.assert_allclose([skew[2, 1], skew[0, 2], skew[1, 0]], omega, atol=1e-5)


def test_tilt_is_the_angle_from_vertical():
    assert math.isclose(tilt_rad(math.radians(30), 0), math.radians(30))
    assert tilt_rad(0.3, 0.4) > 0.4


def test_mixer_torque_signs_for_both_frames():
    for name in ("default", "crazyflie"):
        mixer = Mixer.for_vehicle(load_vehicle(name))
        hover = mixer.rotor_thrusts(np.array([1.0, 0, 0, 0]))
        roll_right = mixer.rotor_thrusts(np.array([1.0, 0.01, 0, 0])) - hover
        pitch_up = mixer.rotor_thrusts(np.array([1.0, 0, 0.01, 0])) - hover
        m = mixer.matrix
        # +roll torque (right wing down) needs the left rotors (y < 0, τx = -y f > 0) to push
        assert np.all((m[1] > 1e-12) <= (roll_right > 0))
        # +pitch torque (nose up) needs the front rotors (x > 0) to push
        assert np.all((m[2] > 1e-12) <= (pitch_up > 0))


def test_normalization_round_trip_and_scale():
    mixer = Mixer.for_vehicle(load_vehicle())
    wrench = np.array([13.0, 0.4, -0.3, 0.05])
    np.testing.assert_allclose(mixer.denormalize(mixer.normalize(wrench)), wrench)
    full = mixer.normalize(np.array([4 * mixer.thrust_max_n, *mixer.torque_scale_nm]))
    np.testing.assert_allclose(full, [1, 1, 1, 1])


any_angle = st.floats(-1e6, 1e6, allow_nan=False)


@given(any_angle)
def test_wrap_angle_lands_in_the_half_open_range_on_the_same_direction(angle):
    for wrapped in (wrap_angle(angle), float(wrap_angle(np.array([angle]))[0])):
        assert -math.pi < wrapped <= math.pi
        assert math.isclose(math.cos(wrapped), math.cos(angle), abs_tol=1e-9)
        assert math.isclose(math.sin(wrapped), math.sin(angle), abs_tol=1e-9)


def test_wrap_angle_keeps_angles_in_range_and_maps_minus_pi_to_pi():
    inside = [0.1, -3.0, math.pi, 1e-300]
    assert [wrap_angle(a) for a in inside] == inside
    np.testing.assert_array_equal(wrap_angle(np.array(inside)), inside)
    # just past ±π, where (π - a) mod 2π rounds to 2π
    for angle in (-math.pi, math.pi + 4e-16, -math.pi - 4e-16, 3 * math.pi):
        assert -math.pi < wrap_angle(angle) <= math.pi
        assert -math.pi < float(wrap_angle(np.array([angle]))[0]) <= math.pi
    assert wrap_angle(-math.pi) == math.pi == float(wrap_angle(np.array([-math.pi]))[0])


thrust_vectors = st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(1.0, 40))


@given(thrust_vectors, st.floats(-3.1, 3.1))
def test_attitude_and_thrust_points_body_z_along_the_vector_with_the_yaw(vector, yaw):
    euler, thrust = attitude_and_thrust(vector, yaw)
    body_z = rotation_body_to_ned(*euler)[:, 2]
    np.testing.assert_allclose(thrust * body_z, vector, atol=1e-9)
    assert math.isclose(wrap_angle(float(euler[2]) - yaw), 0.0, abs_tol=1e-9)
    many, thrusts = attitude_and_thrust(np.array([vector, vector]), np.array([yaw, 0.0]))
    np.testing.assert_allclose(many[0], euler, atol=1e-12)
    assert thrusts.shape == (2,) and math.isclose(thrusts[1], thrust)


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")
@pytest.mark.parametrize("vector", [(0.0, 0.0, 0.0), (0.0, 5.0, 0.0)])
def test_attitude_and_thrust_of_no_attitude_is_nan_for_one_vector_as_for_many(vector):
    """No thrust, or body z along the heading's y axis: no attitude, the same NaN on the float
    path of one vector as on the arrays' (a daemon asking for it must not raise)."""
    euler, thrust = attitude_and_thrust(vector, 0.0)
    many, thrusts = attitude_and_thrust(np.array([vector]), np.array([0.0]))
    assert np.isnan(euler).all() and np.isnan(many[0]).all()
    assert thrust == thrusts[0] == math.hypot(*vector)


def test_attitude_and_thrust_signs():
    # hover: body z down along +NED z, level at the commanded heading
    euler, thrust = attitude_and_thrust([0.0, 0.0, 9.0], 0.7)
    np.testing.assert_allclose(euler, [0.0, 0.0, 0.7], atol=1e-12)
    assert thrust == 9.0
    # accelerating north (a_x > 0): T b3 = m (g e_z - a) leans back, so the nose pitches down
    euler, _ = attitude_and_thrust([-2.0, 0.0, 9.0], 0.0)
    assert euler[1] < 0 and abs(euler[0]) < 1e-12


def test_rk4_step_is_the_fourth_order_taylor_step():
    """On dx/dt = -x one RK4 step is 1 - h + h²/2 - h³/6 + h⁴/24 times x, exactly."""
    h = 0.1
    step = rk4_step(lambda x, _: [-v for v in x], [1.0, 2.0], h)
    factor = 1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24
    np.testing.assert_allclose(step, [factor, 2 * factor], rtol=1e-15)
    # a rate that depends on the stage: dx/dt = (1, x0²) from (0, 0) integrates x0³/3 exactly
    assert rk4_step(lambda x, _: [1.0, x[0] ** 2], [0.0, 0.0], 0.5)[1] == 0.5**3 / 3


def _hover_mixer():
    mixer = Mixer.for_vehicle(load_vehicle())
    return mixer, 4 * mixer.thrust_max_n


def test_mixer_scales_yaw_down_to_what_the_rotors_have_left():
    mixer, full = _hover_mixer()
    demand = np.array([0.5 * full, 0.0, 0.0, 5.0 * mixer.torque_scale_nm[2]])
    thrusts, saturated = mixer.saturate(demand)
    made = mixer.wrench(thrusts)
    assert saturated
    np.testing.assert_allclose(made[:3], demand[:3], atol=1e-9)  # thrust and roll/pitch kept
    assert 0.5 * mixer.torque_scale_nm[2] < made[3] < demand[3]  # yaw cut, not dropped
    # at the largest yaw that fits, one rotor pair is at its limit
    assert np.isclose(thrusts.max(), mixer.thrust_max_n) or np.isclose(
        thrusts.min(), mixer.thrust_min_n
    )
    fits = np.array([0.5 * full, 0.0, 0.0, 0.2 * mixer.torque_scale_nm[2]])
    thrusts, saturated = mixer.saturate(fits)
    assert not saturated
    np.testing.assert_allclose(mixer.wrench(thrusts), fits, atol=1e-9)


def test_mixer_gives_yaw_nothing_when_roll_alone_does_not_fit():
    mixer, full = _hover_mixer()
    demand = np.array([0.5 * full, 3.0 * mixer.torque_scale_nm[0], 0.0, 0.1])
    thrusts, saturated = mixer.saturate(demand)
    assert saturated and np.all(thrusts >= mixer.thrust_min_n)
    assert np.all(thrusts <= mixer.thrust_max_n)
    clipped_without_yaw = np.clip(
        mixer.rotor_thrusts(np.array([*demand[:3], 0.0])), mixer.thrust_min_n, mixer.thrust_max_n
    )
    np.testing.assert_allclose(thrusts, clipped_without_yaw)
