"""RotorPy's Multirotor as the SITL's plant: rotor order, frames, ground, wind, and a flight.

The backend in process first (which rotor is which, which way a torque turns the vehicle,
hover, ground, wind, the frames round trip), then `mavquad-sitl --physics rotorpy` and
`mavquad fly` as real processes in lockstep over MAVLink.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip(
    "rotorpy", reason="the rotorpy extra is not installed: pip install -e '.[rotorpy]'"
)

from mavquad.core.mixer import Mixer  # noqa: E402
from mavquad.core.vehicle import load_vehicle  # noqa: E402
from mavquad.loopback import free_udp_port, stop  # noqa: E402
from mavquad.sim.rotorpy_plant import RotorPyPlant, rotor_order, rotorpy_params  # noqa: E402
from mavquad.sim.wind import ConstantWind  # noqa: E402
from sitl.plants import ROTORPY_VEHICLES, rotorpy_disagreement  # noqa: E402

PYTHON = sys.executable
DT_S = 0.005  # the 200 Hz physics RotorPy is flown at
IN_AIR = [0.0, 0.0, -1.0] + [0.0] * 9


def plant_for(name: str, state=IN_AIR, **kwargs) -> tuple[RotorPyPlant, Mixer]:
    vehicle = load_vehicle(ROTORPY_VEHICLES[name])
    return RotorPyPlant(name, vehicle, physics_dt_s=DT_S, state=state, **kwargs), Mixer.for_vehicle(
        vehicle
    )


def weight_n(plant: RotorPyPlant) -> float:
    """RotorPy's weight of the plant (its own g)."""
    return plant.multirotor.mass * plant.multirotor.g


def test_rotor_order_is_derived_from_rotorpy_positions_and_spins():
    # hummingbird and crazyflie: r1 front left, r2 front right, r3 back right, r4 back left;
    # the mixer's x frame: 1 front right, 2 back left, 3 front left, 4 back right
    for name in ("hummingbird", "crazyflie"):
        assert rotor_order(load_vehicle(ROTORPY_VEHICLES[name]), rotorpy_params(name)) == (
            1,
            3,
            0,
            2,
        )
    # the PX4 SIH quad is in PX4's quad-x order, which the x frame is
    px4 = "px4_sihsim_quadx"
    assert rotor_order(load_vehicle(ROTORPY_VEHICLES[px4]), rotorpy_params(px4)) == (0, 1, 2, 3)


def test_a_vehicle_file_of_another_layout_is_refused_by_name():
    with pytest.raises(ValueError, match=r"'default' \(plus frame\): its rotor 1 at 0 deg"):
        rotor_order(load_vehicle("default"), rotorpy_params("hummingbird"))


@pytest.mark.parametrize("name", list(ROTORPY_VEHICLES))
def test_rotor_thrusts_make_the_mixers_wrench_on_rotorpys_body(name):
    plant, mixer = plant_for(name)
    for axis in range(1, 4):
        wrench = np.array([weight_n(plant), 0.0, 0.0, 0.0])
        wrench[axis] = 0.05 * mixer.torque_scale_nm[axis - 1]
        speeds = np.sqrt(mixer.rotor_thrusts(wrench) / plant.params["k_eta"])
        np.testing.assert_allclose(plant.wrench(speeds), wrench, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("name", list(ROTORPY_VEHICLES))
@pytest.mark.parametrize("axis", [1, 2, 3], ids=["roll", "pitch", "yaw"])
def test_a_positive_frd_torque_turns_the_vehicle_that_way(name, axis):
    """+τx rolls right, +τy pitches nose up, +τz yaws right: FRD rates and Euler angles > 0."""
    plant, mixer = plant_for(name)
    wrench = np.array([weight_n(plant), 0.0, 0.0, 0.0])
    wrench[axis] = 0.02 * mixer.torque_scale_nm[axis - 1]
    plant.command_rotor_thrusts(mixer.rotor_thrusts(wrench))
    plant.advance(0.2)
    rates, angles = np.array(plant.x[9:12]), np.array(plant.x[3:6])
    others = [i for i in range(3) if i != axis - 1]
    assert rates[axis - 1] > 0.01 and angles[axis - 1] > 0.001
    assert np.all(np.abs(rates[others]) < 1e-3 * rates[axis - 1])


@pytest.mark.parametrize("name", list(ROTORPY_VEHICLES))
def test_hover_thrust_holds_altitude(name):
    plant, mixer = plant_for(name)
    plant.command_rotor_thrusts(mixer.rotor_thrusts(np.array([weight_n(plant), 0, 0, 0])))
    plant.advance(1.0)
    assert plant.t_s == pytest.approx(1.0)
    assert abs(plant.x[2] + 1.0) < 1e-6 and not plant.on_ground
    assert np.allclose(plant.x[3:], 0.0, atol=1e-9)


def test_the_ground_carries_the_vehicle_until_thrust_exceeds_weight():
    plant, mixer = plant_for("px4_sihsim_quadx", state=[0.0] * 12)
    assert plant.on_ground and plant.rotor_speed_radps == [0.0] * 4  # starts with rotors still
    plant.advance(0.5)  # rotors stopped: it would fall through without the ground
    assert plant.on_ground and plant.x[2] == 0.0 and plant.x[8] == 0.0
    plant.command_rotor_thrusts([0.9 * weight_n(plant) / 4] * 4)
    plant.advance(0.5)
    assert plant.on_ground and plant.x[2] == 0.0
    plant.command_rotor_thrusts(mixer.rotor_thrusts(np.array([1.2 * weight_n(plant), 0, 0, 0])))
    plant.advance(0.5)
    assert not plant.on_ground and plant.x[2] < -0.01 and plant.x[8] < 0.0


def test_landing_rests_level_and_keeps_heading():
    start = [0.0, 0.0, -0.05, 0.1, -0.1, 0.7, 0.3, 0.0, 1.0, 0.5, 0.5, 0.0]
    plant, _ = plant_for("px4_sihsim_quadx", state=start)
    plant.stop_rotors()  # it starts in the air at hover thrust, which would hold it up
    plant.advance(0.1)
    assert plant.on_ground
    assert plant.x[2] == 0.0 and plant.x[3] == 0.0 and plant.x[4] == 0.0
    assert plant.x[5] == pytest.approx(0.7, abs=0.02)
    assert plant.x[6:12] == [0.0] * 6


def test_wind_pushes_the_vehicle_downwind():
    """A north wind on a hovering vehicle: it drifts north, faster the longer it blows."""
    plant, mixer = plant_for("px4_sihsim_quadx", wind=None)
    plant.wind = ConstantWind((5.0, 0.0, 0.0))
    plant.command_rotor_thrusts(mixer.rotor_thrusts(np.array([weight_n(plant), 0, 0, 0])))
    plant.advance(0.5)
    vn_half = plant.x[6]
    plant.advance(0.5)
    assert 0.0 < vn_half < plant.x[6]
    # RotorPy's drag, c_D |v_air| v_air with c_D = 1e-2: 0.25 N on 1 kg at the start
    assert vn_half == pytest.approx(0.125, rel=0.1)
    assert abs(plant.x[7]) < 1e-9


@settings(max_examples=50, deadline=None)
@given(
    roll=st.floats(-1.5, 1.5),
    pitch=st.floats(-1.4, 1.4),
    yaw=st.floats(-3.1, 3.1),
    vector=st.lists(st.floats(-5, 5), min_size=9, max_size=9),
)
def test_frames_round_trip(roll, pitch, yaw, vector):
    plant, _ = plant_for("hummingbird")
    x = [*vector[0:3], roll, pitch, yaw, *vector[3:9]]
    plant._set_state(x)
    np.testing.assert_allclose(plant._mavquad_state(), x, atol=1e-9)


def test_rotorpys_identity_attitude_is_level_heading_north():
    plant, _ = plant_for("hummingbird", state=[1.0, 2.0, -3.0] + [0.0] * 9)
    np.testing.assert_allclose(plant._state["q"], [0.0, 0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(plant._state["x"], [1.0, -2.0, 3.0])  # north, west, up


def test_mismatch_scales_rotorpys_mass_and_inertia():
    plant, _ = plant_for("px4_sihsim_quadx", mass_scale=1.2, inertia_scale=1.3)
    assert plant.multirotor.mass == pytest.approx(1.2)
    np.testing.assert_allclose(np.diag(plant.multirotor.inertia), [0.0325, 0.0325, 0.039])


def test_the_crazyflies_impossible_inertia_is_said_not_dropped():
    plant, _ = plant_for("crazyflie")
    said = "\n".join(plant.differences())
    assert "breaks the triangle inequality" in said and "1.43e-05 1.43e-05 2.89e-05" in said
    hummingbird, _ = plant_for("hummingbird")
    assert "triangle" not in "\n".join(hummingbird.differences())


def test_a_file_of_another_vehicle_than_the_plant_is_said_in_one_line():
    """A user's own file, 60 % heavier than RotorPy's hummingbird it is flown on, is warned
    about (the controller flies a model of another vehicle); each plant's own file is not."""
    for name, file in ROTORPY_VEHICLES.items():
        assert rotorpy_disagreement(name, load_vehicle(file), rotorpy_params(name)) is None
    mine = replace(load_vehicle("rotorpy_hummingbird"), name="mine", mass_kg=0.8)
    said = rotorpy_disagreement("hummingbird", mine, rotorpy_params("hummingbird"))
    assert said is not None and "\n" not in said
    assert said.startswith("the vehicle file 'mine' is not RotorPy's hummingbird: mass 0.8 kg")
    assert said.endswith("its own file is --vehicle rotorpy_hummingbird")
    within = replace(mine, mass_kg=0.52)  # 4 %: the same vehicle, measured
    assert rotorpy_disagreement("hummingbird", within, rotorpy_params("hummingbird")) is None


def _sitl(port: int, *extra: str, log=subprocess.PIPE) -> subprocess.Popen:
    command = [
        PYTHON,
        "-m",
        "sitl.cli",
        "--offboard",
        f"udpout:127.0.0.1:{port}",
        "--offboard-source-port",
        "0",
        "--gcs",
        "none",
        *extra,
    ]
    return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, text=True)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--physics", "nope"], "physics must be one of ('builtin', 'rotorpy')"),
        (["--physics", "rotorpy", "--rotorpy-vehicle", "nope"], "rotorpy_vehicle must be one"),
        (["--physics", "rotorpy", "--vehicle", "default"], "has no single RotorPy rotor"),
        (
            ["--physics", "rotorpy", "--vehicle", "crazyflie"],
            "--vehicle crazyflie is RotorPy's crazyflie, but the plant is RotorPy's hummingbird",
        ),
        (["--plant-mass-scale", "0"], "plant_mass_scale must be > 0"),
    ],
)
def test_bad_plant_flags_end_with_one_line(flags, message):
    sitl = _sitl(free_udp_port(), *flags)
    output, _ = sitl.communicate(timeout=30)
    assert sitl.returncode == 2
    lines = output.strip().splitlines()
    assert message in lines[-1] and "Traceback" not in output


# Alone: beside another test worker on two cores its SITL has failed safe ("setpoint stream
# lost") right after arming, in two of two fresh-clone runs of make test, before any controller
# ran, and passed alone each time. Alone, it once went unanswered at arming: a lockstep SITL
# running free behind real time (RotorPy: 3.6 ms of CPU a 10 ms tick) read its links only every
# MAX_LAG_S (fixed; tests/test_sitl_daemon.py checks it). The SITL's log is in the failure.
@pytest.mark.alone
def test_step_over_mavlink_on_rotorpys_px4_quad_lockstep(tmp_path):
    """The paper's step, MPC, RotorPy's PX4 SIH quad flown with its own vehicle file."""
    port, log_path = free_udp_port(), tmp_path / "sitl.log"
    log = log_path.open("w")
    sitl = _sitl(
        port,
        "--lockstep",
        "--physics",
        "rotorpy",
        "--rotorpy-vehicle",
        "px4_sihsim_quadx",
        "--physics-rate-hz",
        "200",
        "--autopilot-rate-hz",
        "200",
        log=log,
    )
    fly = [
        PYTHON,
        "-m",
        "mavquad.cli",
        "fly",
        "--connect",
        f"udpin:127.0.0.1:{port}",
        "--trajectory",
        "step",
        "--vehicle",
        "rotorpy_px4_sihsim_quadx",
        "--log",
        str(tmp_path),
        "--lockstep",
    ]
    try:
        done = subprocess.run(fly, capture_output=True, text=True, timeout=300, check=False)
    finally:
        sitl_rc = stop(sitl)
        log.close()
    # took off, flew, landed, disarmed
    assert done.returncode == 0, done.stderr[-2000:] + log_path.read_text()[-3000:]
    assert sitl_rc == 0
    assert "plant: RotorPy px4_sihsim_quadx" in log_path.read_text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["missed_deadlines"] == 0
    # measured 0.75 s / 1.36 s / 0.63 % on the worst axis (tools/rotorpy_table.py)
    for axis, step in summary["step"].items():
        assert step["rise_s"] < 2.0, axis
        assert step["settle_s"] < 4.0, axis
        assert step["overshoot_pct"] < 2.0, axis
    assert math.isfinite(summary["pattern"]["rmse_m"])
