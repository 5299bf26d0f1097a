"""Vehicle files: the shipped ones load and are physical; bad ones are refused with the reason."""

import pytest

from mavquad.core.vehicle import VehicleError, builtin_vehicles, load_vehicle

GOOD = """
name = "test"
frame = "x"
mass_kg = 1.0
inertia_kg_m2 = [0.01, 0.01, 0.018]
arm_length_m = 0.2
k_thrust = 1e-5
k_torque = 1.6e-7
motor_speed_min_radps = 50.0
motor_speed_max_radps = 1000.0
motor_time_constant_s = 0.02
drag_coefficient = 1.0
drag_area_m2 = 0.05
"""


def test_shipped_vehicles_are_physical():
    assert {"default", "crazyflie"} <= set(builtin_vehicles())
    default = load_vehicle("default")
    assert default.mass_kg == 1.38  # the paper's mass
    assert 1.8 < default.thrust_to_weight < 2.2
    assert 1.8 < load_vehicle("crazyflie").thrust_to_weight < 2.2


def test_a_file_path_loads(tmp_path):
    path = tmp_path / "v.toml"
    path.write_text(GOOD)
    assert load_vehicle(path).frame == "x"
    assert load_vehicle(path).rate_loop_delay_s is None  # optional
    path.write_text(GOOD + "rate_loop_delay_s = 0.095\n")
    assert load_vehicle(path).rate_loop_delay_s == 0.095


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("mass_kg = 1.0", "mass_kg = -1.0"), "mass_kg must be > 0"),
        (("mass_kg = 1.0", ""), "missing field(s): mass_kg"),
        (('frame = "x"', 'frame = "hex"'), "frame must be one of"),
        (("drag_area_m2 = 0.05", "drag_area_m2 = 0.05\ncolour = 1"), "unknown field(s): colour"),
        (("[0.01, 0.01, 0.018]", "[0.01, 0.01, 0.05]"), "triangle inequality"),
        (("[0.01, 0.01, 0.018]", "[0.01, 0.01]"), "inertia_kg_m2 must be 3 positive numbers"),
        (("k_thrust = 1e-5", "k_thrust = 1e-7"), "cannot hover"),
        (("motor_speed_min_radps = 50.0", "motor_speed_min_radps = 2000.0"), "below"),
        (("mass_kg = 1.0", "mass_kg = nan"), "finite number"),
        (("mass_kg = 1.0", "mass_kg = [1"), "invalid TOML"),
        (("mass_kg = 1.0", "mass_kg = 1.0\nrate_loop_delay_s = 0"), "rate_loop_delay_s must be"),
        (("mass_kg = 1.0", "mass_kg = 1.0\nrate_loop_delay_s = 2"), "in (0, 1)"),
    ],
)
def test_bad_vehicle_files_are_refused_with_the_reason(tmp_path, change, message):
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace(*change))
    with pytest.raises(VehicleError) as info:
        load_vehicle(path)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_unknown_vehicle_name():
    with pytest.raises(VehicleError, match="unknown vehicle 'nope'"):
        load_vehicle("nope")


def test_scaled_vehicle_for_mismatch():
    heavy = load_vehicle().scaled(mass_scale=1.2, inertia_scale=1.3)
    assert heavy.mass_kg == pytest.approx(1.38 * 1.2)
    assert heavy.inertia_kg_m2[2] == pytest.approx(0.0157 * 1.3)
