"""tools/rate_loop_response.py on a tlog whose rate loop is known: a vehicle that reports the
rates sent exactly DELAY_S later (ARRIVAL_S more to reach the tlog), with a millimetre of noise
on its position (real MAVLink bytes in a real tlog, read by the tool's own command line)."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.loopback import ROOT

DELAY_S = 0.08
ARRIVAL_S = 0.005  # each ODOMETRY reaches the tlog this long after its measurement
PERIOD_S = 0.02
SPAN_S = 30.0
NOISE_M = 0.001


def sent_rates(t: float) -> tuple[float, float]:
    """Roll and pitch rates (rad/s): two tones each, as a flight's swing and its pattern."""
    roll = 0.5 * math.sin(2 * math.pi * 1.4 * t) + 0.3 * math.sin(2 * math.pi * 0.9 * t)
    pitch = 0.4 * math.cos(2 * math.pi * 1.4 * t) + 0.2 * math.sin(2 * math.pi * 2.1 * t)
    return roll, pitch


def write_tlog(path) -> None:
    """Our setpoints and the vehicle's ODOMETRY, each record stamped (µs) as a tlog is."""
    ours, vehicle = mavlink2.MAVLink(None, 255, 191), mavlink2.MAVLink(None, 1, 1)
    noise = np.random.default_rng(7).normal(0.0, NOISE_M, size=(int(SPAN_S / PERIOD_S), 3))
    start_us = 1_700_000_000_000_000
    with open(path, "wb") as tlog:
        for k in range(int(SPAN_S / PERIOD_S)):
            t = k * PERIOD_S
            roll_rate, pitch_rate = sent_rates(t)
            setpoint = ours.set_attitude_target_encode(
                k * 20, 1, 1, 128, [1, 0, 0, 0], roll_rate, pitch_rate, 0.0, 0.5
            )
            flown_roll, flown_pitch = sent_rates(t - DELAY_S)
            position = np.array([math.sin(0.5 * t), math.cos(0.5 * t), -1.0]) + noise[k]
            odometry = vehicle.odometry_encode(
                int(t * 1e6), 1, 1, *position, [1, 0, 0, 0], 0, 0, 0,
                flown_roll, flown_pitch, 0.0, [math.nan] * 21, [math.nan] * 21,
            )  # fmt: skip
            for offset_us, msg in ((0, setpoint), (int(ARRIVAL_S * 1e6), odometry)):
                stamp = struct.pack(">Q", start_us + int(t * 1e6) + offset_us)
                tlog.write(stamp + msg.pack(ours if msg is setpoint else vehicle))


def test_the_rate_loops_delay_gain_and_noise_are_the_ones_written(tmp_path):
    write_tlog(tmp_path / "flight.tlog")
    done = subprocess.run(
        [sys.executable, "tools/rate_loop_response.py", str(tmp_path), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout)
    seen_s = DELAY_S + ARRIVAL_S  # on the tlog's stamps, as the tool reads it
    for axis in ("roll", "pitch"):
        assert abs(found[axis]["delay_ms"] - seen_s * 1e3) <= 2  # its 2 ms grid
        at = found[axis]["at"]["1.4 Hz"]
        assert abs(at["gain"] - 1.0) < 0.02
        assert abs(at["phase_deg"] + 360 * 1.4 * seen_s) < 2.0  # a pure delay's phase
    noise = found["noise_bound"]
    assert 0.5 * NOISE_M < noise["x_m"] < 1.2 * NOISE_M  # the quadratic takes a little of it


def test_a_folder_without_a_tlog_is_one_line_and_exit_2(tmp_path):
    done = subprocess.run(
        [sys.executable, "tools/rate_loop_response.py", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "no " in done.stderr and "flight.tlog" in done.stderr
