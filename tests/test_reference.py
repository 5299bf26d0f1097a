"""Trajectories and flatness: derivatives are consistent, the flat reference satisfies the
model's kinematics, and the shaped step stays within the limits it was shaped for."""

import math

import numpy as np
import pytest

from mavquad.core.frames import euler_rate_matrix
from mavquad.core.vehicle import load_vehicle
from mavquad.planning.flatness import fastest_feasible_duration, flat_reference, reference_margins
from mavquad.planning.trajectories import (
    FigureEight,
    Helix,
    SCurveProfile,
    SmoothMove,
    Waypoints,
    smoothstep7,
)

VEHICLE = load_vehicle()
DT = 0.001
T = np.arange(0.0, 6.0, DT)

TRAJECTORIES = {
    "septic move": SmoothMove([0, 0, 0], [1, 2, -1], 2.0, t_start_s=0.5),
    "s-curve move": SmoothMove([0, 0, 0], [1, 1, -1], 1.5, profile=SCurveProfile(0.2)),
    "helix": Helix([0, 0, -1], 1.0, 4.0, 0.2),
    "figure eight": FigureEight(np.array([0, 0, -2.0]), 1.0, 5.0),
    "waypoints": Waypoints([[0, 0, -1], [1, 0, -1], [1, 1, -2]], speed_mps=1.0, dwell_s=0.5),
}


@pytest.mark.parametrize("name", TRAJECTORIES)
def test_trajectory_derivatives_are_consistent(name):
    s = TRAJECTORIES[name].sample(T)
    for lower, higher in ((s.pos, s.vel), (s.vel, s.acc), (s.acc, s.jerk)):
        numeric = np.gradient(lower, DT, axis=0)
        scale = max(1.0, np.abs(higher).max())
        assert np.abs(numeric - higher)[2:-2].max() < 2e-3 * scale


def test_profiles_go_from_rest_to_rest():
    for profile in (smoothstep7, SCurveProfile(0.15), SCurveProfile(0.25)):
        s, ds, dds, ddds = profile(np.array([0.0, 1.0]))
        np.testing.assert_allclose(s, [0, 1], atol=1e-9)
        np.testing.assert_allclose([ds, dds, ddds], 0, atol=1e-6)


@pytest.mark.parametrize("yaw_return_s", [None, 2.0])
def test_flat_reference_satisfies_euler_kinematics(yaw_return_s):
    ref = flat_reference(VEHICLE, TRAJECTORIES["s-curve move"], T, yaw_return_s)
    euler, rates = ref.state[:, 3:6], ref.state[:, 9:12]
    numeric = np.gradient(np.unwrap(euler, axis=0), DT, axis=0)
    predicted = np.array(
        [euler_rate_matrix(r, p) @ w for (r, p, _), w in zip(euler, rates, strict=True)]
    )
    assert np.abs(numeric - predicted)[2:-2].max() < 0.01


def test_flat_reference_thrust_holds_hover_and_climbs():
    ref = flat_reference(VEHICLE, TRAJECTORIES["septic move"], T)
    assert ref.wrench[0, 0] == pytest.approx(VEHICLE.weight_n)
    accel_up = ref.t_s[np.argmax(ref.wrench[:, 0])]
    assert 0.5 < accel_up < 1.5  # most thrust while accelerating upward, in the first half


def test_window_under_force_tilts_into_the_wind():
    ref = flat_reference(VEHICLE, TRAJECTORIES["helix"], T[:100])
    state, wrench, _ = ref.window(0, 5, np.array([5.0, 0.0, 0.0]))  # pushed north
    assert np.all(state[:, 4] > 0.3)  # nose up to push south against it
    assert np.all(wrench[:, 0] > VEHICLE.weight_n)


def test_coordinated_yaw_avoids_yaw_torque():
    move = TRAJECTORIES["s-curve move"]
    held = flat_reference(VEHICLE, move, T, yaw_return_s=None)
    free = flat_reference(VEHICLE, move, T, yaw_return_s=2.0)
    assert np.abs(free.wrench[:, 3]).max() < 0.3 * np.abs(held.wrench[:, 3]).max()
    assert abs(free.state[-1, 5]) < math.radians(1)  # and comes back to the commanded heading


def test_shaped_step_stays_within_its_limits():
    tilt = math.radians(42)
    duration = fastest_feasible_duration(VEHICLE, np.zeros(3), [1, 1, -1], tilt, SCurveProfile())
    ref = flat_reference(
        VEHICLE, SmoothMove([0, 0, 0], [1, 1, -1], duration, profile=SCurveProfile()), T
    )
    max_tilt, rotor_max, rotor_min = reference_margins(VEHICLE, ref)
    assert max_tilt <= tilt + 1e-3 and rotor_max <= 0.95 and rotor_min > 0
    faster = flat_reference(
        VEHICLE, SmoothMove([0, 0, 0], [1, 1, -1], 0.9 * duration, profile=SCurveProfile()), T
    )
    assert reference_margins(VEHICLE, faster)[0] > tilt  # and it is the shortest that does


def test_waypoint_file(tmp_path):
    path = tmp_path / "w.toml"
    path.write_text("points_ned = [[0, 0, -1], [2, 0, -1]]\nspeed_mps = 2.0\n")
    wp = Waypoints.from_file(path)
    np.testing.assert_allclose(wp.sample(np.array([wp.duration_s])).pos[0], [2, 0, -1])
    path.write_text("points = 1")
    with pytest.raises(ValueError, match="missing points_ned"):
        Waypoints.from_file(path)
