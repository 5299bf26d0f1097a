"""`mavquad identify`: a crazyflie flown as the default vehicle is identified from its hover,
and the identified file flies the step without the overshoot; the sourced vehicle files.

The flights are real: `mavquad-sitl --vehicle crazyflie --lockstep` and `mavquad fly --lockstep`
as subprocesses on loopback (lockstep, so the numbers repeat run to run).
"""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import tomllib
from dataclasses import replace

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.analysis import identify as identify_module
from mavquad.analysis.flightlog import read_csv, write_csv
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import GRAVITY_MPS2, load_vehicle, vehicle_from_mapping, vehicle_toml
from mavquad.loopback import ROOT, free_udp_port, stop

PYTHON = sys.executable
CRAZYFLIE = load_vehicle("crazyflie")
CRAZYFLIE_HOVER_SHARE = CRAZYFLIE.weight_n / (4 * CRAZYFLIE.motor_thrust_max_n)  # 0.5117


def _fly(
    tmp_path,
    name: str,
    vehicle: str,
    trajectory: str,
    must_finish=True,
    profile="generic",
    plant="crazyflie",
):
    """Fly the SITL's `plant` (the crazyflie) with vehicle file `vehicle`; the log folder and
    its summary (None if the flight did not finish and need not)."""
    port = free_udp_port()
    sitl = subprocess.Popen(
        [PYTHON, "-m", "sitl.cli", "--vehicle", plant, "--lockstep", "--profile", profile]
        + ["--offboard", f"udpout:127.0.0.1:{port}", "--offboard-source-port", "0"]
        + ["--gcs", "none"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    log_dir = tmp_path / name
    try:
        done = subprocess.run(
            [PYTHON, "-m", "mavquad.cli", "fly", "--connect", f"udpin:127.0.0.1:{port}"]
            + ["--vehicle", vehicle, "--trajectory", trajectory, "--lockstep"]
            + ["--log", str(log_dir)],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        assert stop(sitl) == 0
    if done.returncode != 0 and not must_finish:
        return log_dir, None
    assert done.returncode == 0, done.stderr[-2000:]
    return log_dir, json.loads((log_dir / "summary.json").read_text())


def _identify(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [PYTHON, "-m", "mavquad.cli", "identify", *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@pytest.fixture(scope="module")
def hover(tmp_path_factory):
    """The crazyflie's hover flown with the default file (a yaw limit cycle at ~6 Hz, as the
    default underrates its yaw authority 24x), and the file identified from it."""
    tmp_path = tmp_path_factory.mktemp("identify")
    log_dir, _ = _fly(tmp_path, "hover", "default", "hover")
    out = tmp_path / "identified.toml"
    done = _identify(str(log_dir), "--vehicle", "default", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return log_dir, out


def test_the_file_flown_is_the_base_unless_another_is_given(tmp_path):
    """`mavquad fly --vehicle crazyflie`, then `mavquad identify LOGDIR` with no --vehicle: the
    base is the folder's vehicle.toml (the file flown), so the mass is the crazyflie's; the
    default file as the base would turn the crazyflie's thrust into that of a 1.4 kg vehicle."""
    log_dir, _ = _fly(tmp_path, "crazyflie-hover", "crazyflie", "hover")
    assert load_vehicle(log_dir / "vehicle.toml") == CRAZYFLIE
    out = tmp_path / "identified.toml"
    done = _identify(str(log_dir), "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert load_vehicle(out).mass_kg == pytest.approx(CRAZYFLIE.mass_kg, rel=0.02)
    assert "base vehicle 'crazyflie'" in out.read_text()


@pytest.mark.slow  # three lockstep flights: ~40 s
def test_identified_file_flies_the_step_without_the_overshoot(tmp_path, hover):
    """Measured, identified: 2.50 % (x) in each of 4 runs.  The default file's step depends on
    solve timing: worst overshoot 24.5 % and 15.2 %, or it flipped (guard, 78 deg tilt) or lost
    control (the SITL left EXTERNAL) in 2 of 4 runs; a flight that does not finish passes."""
    _, identified = hover
    _, default_summary = _fly(tmp_path, "default-step", "default", "step", must_finish=False)
    _, identified_summary = _fly(tmp_path, "identified-step", str(identified), "step")

    def worst(summary):
        return max(step["overshoot_pct"] for step in summary["step"].values())

    # the default file's worst overshoot has measured 3.8 % to 24.5 % (or no finished flight)
    assert default_summary is None or worst(identified_summary) < worst(default_summary)
    assert worst(identified_summary) <= 7.5


@pytest.mark.slow  # shares the hover flight above
def test_hover_share_mass_and_yaw_come_out_of_the_hover(hover):
    """Measured in 4 runs: share 0.5117, 0.5125, 0.5118, 0.5115 (true 0.5117; the yaw limit
    cycle's phase depends on solve timing), yaw lag 70.6 ms (RotorPy's 72) and yaw authority
    327.6 rad/s² per unit torque (true 333) each time; the bounds are ~3x the errors."""
    _, identified_path = hover
    identified, base = load_vehicle(identified_path), load_vehicle("default")
    share = identified.weight_n / (4 * identified.motor_thrust_max_n)
    assert share == pytest.approx(CRAZYFLIE_HOVER_SHARE, rel=5e-3)
    # the mass that the default's thrust normalization needs for the crazyflie's share
    mass_kg = CRAZYFLIE_HOVER_SHARE * 4 * base.motor_thrust_max_n / GRAVITY_MPS2  # 1.4133
    assert identified.mass_kg == pytest.approx(mass_kg, rel=5e-3)
    assert identified.motor_time_constant_s == pytest.approx(
        CRAZYFLIE.motor_time_constant_s, rel=0.06
    )
    # yaw authority: torque_scale / J of the model must be the crazyflie's
    true_yaw = Mixer.for_vehicle(CRAZYFLIE).torque_scale_nm[2] / CRAZYFLIE.inertia_kg_m2[2]
    model_yaw = Mixer.for_vehicle(identified).torque_scale_nm[2] / identified.inertia_kg_m2[2]
    assert model_yaw == pytest.approx(true_yaw, rel=0.05)
    # the hover never tilts: roll and pitch are not identified, the base's inertia stays
    assert identified.inertia_kg_m2[:2] == base.inertia_kg_m2[:2]
    text = identified_path.read_text()
    assert "roll: not excited" in text and "hover thrust share 0.511" in text


@pytest.mark.slow  # shares the hover flight above
def test_a_folder_without_a_hover_is_a_one_line_error(tmp_path, hover):
    """The take-off alone (first 2 s): airborne, but never steady."""
    log_dir, _ = hover
    shutil.copy(log_dir / "flight.tlog", tmp_path / "flight.tlog")
    log = read_csv(log_dir / "flight.csv")
    write_csv(tmp_path / "flight.csv", {k: v[log["t"] < 2.0] for k, v in log.items()})
    done = _identify(str(tmp_path), "--out", str(tmp_path / "x.toml"))
    assert done.returncode == 2
    assert done.stderr.startswith("mavquad: error: ") and "no usable hover" in done.stderr
    assert done.stderr.count("\n") == 1
    assert not (tmp_path / "x.toml").exists()


def test_rates_output_identifies_the_hover_and_keeps_the_motor_lag(tmp_path):
    """px4 profile (rates and thrust through the SITL's own loops; ~5 s in lockstep): measured
    share 0.5112 (true 0.5117).  A hover excites no rates: the base's lag and inertia stay."""
    log_dir, _ = _fly(tmp_path, "hover", "default", "hover", profile="px4")
    out = tmp_path / "identified.toml"
    done = _identify(str(log_dir), "--out", str(out))
    assert done.returncode == 0, done.stderr
    identified, base = load_vehicle(out), load_vehicle("default")
    share = identified.weight_n / (4 * identified.motor_thrust_max_n)
    assert share == pytest.approx(CRAZYFLIE_HOVER_SHARE, rel=3e-3)
    assert identified.motor_time_constant_s == base.motor_time_constant_s
    assert identified.inertia_kg_m2 == base.inertia_kg_m2
    assert "(rates output)" in out.read_text()


def test_missing_folder_and_columns_are_one_line_errors(tmp_path):
    done = _identify(str(tmp_path / "nothing"), "--out", str(tmp_path / "x.toml"))
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "no flight.csv" in done.stderr
    write_csv(tmp_path / "flight.csv", {"t": np.arange(3.0), "z": np.zeros(3)})
    done = _identify(str(tmp_path), "--out", str(tmp_path / "x.toml"))
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "missing column(s): vz, roll" in done.stderr


@pytest.mark.parametrize(
    ("name", "hover_share", "roll_authority"),
    # ArduPilot: measured hover 0.369; roll: 2 motors x f_max x 0.35 m / Jxx (SIM_Frame.cpp)
    # PX4 SIH: m g / (4 SIH_T_MAX); roll: 2 L_ROLL T_MAX / IXX (sih.cpp)
    [("ardupilot_plus", 0.369, 0.5 * 19.93 * 0.7 / 0.02297), ("px4_sih", 0.4903, 2.0 / 0.025)],
)
def test_sitl_vehicle_files_carry_their_sources_numbers(name, hover_share, roll_authority):
    vehicle = load_vehicle(name)
    assert vehicle.weight_n / (4 * vehicle.motor_thrust_max_n) == pytest.approx(hover_share, 1e-3)
    mixer = Mixer.for_vehicle(vehicle)
    assert mixer.torque_scale_nm[0] / vehicle.inertia_kg_m2[0] == pytest.approx(
        roll_authority, 1e-3
    )


def _loads(vehicle) -> None:
    """vehicle, written as `mavquad identify` writes it, loads back as a vehicle file."""
    vehicle_from_mapping(tomllib.loads(vehicle_toml(vehicle, [])), "test")


@pytest.mark.parametrize(
    ("estimate", "identified", "moved", "kept"),
    [
        # the demo's: roll and pitch fitted at 0.0077, yaw the base's 0.0157 > their sum
        ((0.0077, 0.0077, 0.0157), {0, 1}, [2], [0, 1]),
        # roll the base's, too small beside a fitted pitch and yaw
        ((0.002, 0.02, 0.03), {1, 2}, [0], [1, 2]),
        # all fitted: all three move, least in relative terms
        ((0.0077, 0.0077, 0.0157), {0, 1, 2}, [0, 1, 2], []),
    ],
)
def test_an_inertia_no_body_has_is_moved_onto_the_triangle_inequality(
    estimate, identified, moved, kept
):
    """What the data did not determine moves first; the result loads as a vehicle file."""
    base = load_vehicle("default")
    inertia, note = identify_module._physical_inertia(estimate, identified, base)
    jxx, jyy, jzz = inertia
    assert jxx + jyy >= jzz and jyy + jzz >= jxx and jzz + jxx >= jyy
    for i in kept:
        assert inertia[i] == estimate[i]
    for i in moved:
        assert inertia[i] != estimate[i]
    # the least move ends on the inequality it broke (TRIANGLE_MARGIN inside)
    assert max(inertia) == pytest.approx(sum(inertia) - max(inertia), rel=1e-3)
    assert "violates the triangle inequality" in note
    assert all(identify_module.AXES[i] in note.split(" moved onto it")[0] for i in moved)
    _loads(replace(base, inertia_kg_m2=inertia))


def test_a_physical_inertia_and_hover_share_are_written_as_estimated():
    base = load_vehicle("default")
    assert identify_module._physical_inertia((0.01, 0.01, 0.019), {0, 1, 2}, base) == (
        (0.01, 0.01, 0.019),
        None,
    )
    mass, notes = identify_module._physical_mass(base, 0.5)
    assert notes == [] and mass == pytest.approx(0.5 * 4 * base.motor_thrust_max_n / 9.80665)


def test_a_hover_share_that_leaves_nothing_to_steer_with_is_capped():
    """A share of 1 (all thrust to hover: the file would not load) is capped, and said."""
    base = load_vehicle("default")
    mass, notes = identify_module._physical_mass(base, 1.0)
    assert "capped at 0.9" in notes[0]
    _loads(replace(base, mass_kg=mass))
    mass, notes = identify_module._physical_mass(base, float("nan"))
    assert mass == base.mass_kg and "the base's mass kept" in notes[0]


def _restamp(source, target, setpoint_ms, vehicle_ms) -> None:
    """Copy a tlog, each record's wall stamp kept, with SET_ATTITUDE_TARGET.time_boot_ms
    replaced by setpoint_ms(ms) and the vehicle's ATTITUDE and LOCAL_POSITION_NED by
    vehicle_ms(ms): the flight as other clocks would have stamped it."""
    reader = mavutil.mavlink_connection(str(source))
    with open(target, "wb") as out:
        while (msg := reader.recv_msg()) is not None:
            kind = msg.get_type()
            if kind in ("SET_ATTITUDE_TARGET", "ATTITUDE", "LOCAL_POSITION_NED"):
                stamp = setpoint_ms if kind == "SET_ATTITUDE_TARGET" else vehicle_ms
                msg.time_boot_ms = stamp(msg.time_boot_ms)
                packer = mavlink2.MAVLink(None, msg.get_srcSystem(), msg.get_srcComponent())
                packer.seq = msg.get_seq()
                packet = msg.pack(packer)
            else:
                packet = msg.get_msgbuf()
            out.write(struct.pack(">Q", round(msg._timestamp * 1e6)) + bytes(packet))
    reader.close()


@pytest.fixture(scope="module")
def px4_step(tmp_path_factory):
    """The default vehicle's step through mavquad-sitl's px4 profile (rates), lockstep (~10 s),
    and what is identified from it."""
    log_dir, _ = _fly(
        tmp_path_factory.mktemp("px4-step"),
        "px4-step",
        "default",
        "step",
        profile="px4",
        plant="default",
    )
    return log_dir, identify_module.identify(log_dir, load_vehicle("default"))


def test_setpoints_on_our_clock_and_a_vehicle_booted_long_before_identify_the_same(
    tmp_path, px4_step
):
    """ArduPilot's case: its ATTITUDE carry its boot time (79 s in), mavquad's
    SET_ATTITUDE_TARGET mavquad's own clock (from 0 at the first): identified by the tlog's
    wall stamps, the rate loop's fit is the one of the same flight on one clock (measured in
    nine flights: dead time 10 ms, lag 1-10 ms, fit 0.96-0.97)."""
    log_dir, same = px4_step
    first = {}

    def ours(ms):
        first.setdefault("ms", ms)
        return ms - first["ms"]

    restamped = tmp_path / "restamped"
    restamped.mkdir()
    for name in ("flight.csv", "summary.json"):
        shutil.copy(log_dir / name, restamped / name)
    _restamp(log_dir / "flight.tlog", restamped / "flight.tlog", ours, lambda ms: ms + 79_000)
    other = identify_module.identify(restamped, load_vehicle("default"))
    assert other.output == "rates" and set(other.axes) == set(same.axes) >= {"roll", "pitch"}
    for axis, fitted in same.axes.items():
        # dead time and lag trade against each other on the tick grid (a lag at its 1 ms
        # bound beside one more dead tick fits about as well), so a rounding of the clocks
        # can move the fit from one to the other: their sum is what is identified
        found = other.axes[axis]
        delay_s = found.dead_time_s + found.lag_s
        assert delay_s == pytest.approx(fitted.dead_time_s + fitted.lag_s, abs=2e-3)
        assert found.fit == pytest.approx(fitted.fit, abs=0.01) and found.fit > 0.8
    assert other.hover_share == same.hover_share


def _with_another_vehicle(source, target, system=7, earlier_ms=5_000) -> None:
    """Copy a tlog with another vehicle's messages after each of the vehicle's: its own clock
    (earlier_ms behind), rates and positions of its own, and a setpoint sent to it."""
    reader = mavutil.mavlink_connection(str(source))
    other = mavlink2.MAVLink(None, system, 1)
    with open(target, "wb") as out:
        while (msg := reader.recv_msg()) is not None:
            stamp = struct.pack(">Q", round(msg._timestamp * 1e6))
            out.write(stamp + bytes(msg.get_msgbuf()))
            kind = msg.get_type()
            if kind not in ("ATTITUDE", "LOCAL_POSITION_NED", "SET_ATTITUDE_TARGET"):
                continue
            if kind == "SET_ATTITUDE_TARGET":
                msg.target_system = system
                msg.body_roll_rate = -msg.body_roll_rate
            else:
                msg.time_boot_ms = max(0, msg.time_boot_ms - earlier_ms)
                if kind == "ATTITUDE":
                    msg.rollspeed, msg.pitchspeed = msg.pitchspeed, -msg.rollspeed
                else:
                    msg.z -= 3.0
            out.write(stamp + bytes(msg.pack(other)))
    reader.close()


def test_a_tlog_with_another_vehicles_messages_identifies_the_vehicle_flown(tmp_path, px4_step):
    """A link may carry another vehicle's messages (PX4 and MAVLink routers relay them; so did
    two SITLs on neighbouring ports here): only the vehicle the setpoints went to is read."""
    log_dir, same = px4_step
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for name in ("flight.csv", "summary.json"):
        shutil.copy(log_dir / name, mixed / name)
    _with_another_vehicle(log_dir / "flight.tlog", mixed / "flight.tlog")
    other = identify_module.identify(mixed, load_vehicle("default"))
    assert other.output == "rates" and set(other.axes) == set(same.axes) >= {"roll", "pitch"}
    for axis, fitted in same.axes.items():
        assert other.axes[axis] == fitted
    assert other.hover_share == same.hover_share


@pytest.mark.slow  # `make demo`: a 32 s real-time flight
def test_the_demos_log_identifies_to_a_vehicle_file_that_loads(tmp_path):
    """`make demo`, then `mavquad identify out/demo --out mine.toml` (the README's sequence):
    measured roll and pitch 0.0077 kg m^2 beside the base's yaw 0.0157, which no body has;
    the yaw is moved onto the triangle inequality and the file says so."""
    demo = tmp_path / "demo"
    flown = subprocess.run(
        [PYTHON, "tools/demo.py", "--out", str(demo), "--gcs", "none"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    summary = json.loads((demo / "summary.json").read_text())
    if flown.returncode != 0 and summary["deadline_share"] < 0.5:
        # measured at load 8 on 2 cores: 0.3 % of the ticks on time, the guard at 3.2 s
        pytest.skip(f"the host starved the demo: {summary['deadline_share']:.1%} ticks on time")
    assert flown.returncode == 0, flown.stderr[-2000:]
    out = tmp_path / "mine.toml"
    done = _identify(str(demo), "--out", str(out))
    assert done.returncode == 0, done.stderr
    vehicle = load_vehicle(out)
    jxx, jyy, jzz = vehicle.inertia_kg_m2
    assert jxx + jyy >= jzz and jyy + jzz >= jxx and jzz + jxx >= jyy
    # the demo's plant is the default vehicle: the mass comes out as the base's
    assert vehicle.mass_kg == pytest.approx(load_vehicle("default").mass_kg, rel=0.02)
    if "violates the triangle inequality" in out.read_text():
        assert "yaw (not identified: the base's values) moved onto it" in done.stdout
