"""The sign of every frame conversion: NED/FRD, ZYX Euler, quaternions, the paper's z-up, the
mixer's torques and the actuator normalization."""

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from mavquad.core.dynamics import derivative, hover_wrench
from mavquad.core.frames import (
    euler_from_quaternion,
    euler_from_rotation,
    euler_rate_matrix,
    ned_to_paper,
    paper_to_ned,
    quaternion_from_euler,
    rotation_body_to_ned,
    tilt_rad,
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
