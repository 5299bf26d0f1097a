"""Campaigns on real Dask: the same rows serially, on local workers and on a TCP cluster of
separate processes; a SIGKILLed worker, a raising flight, a bad spec, --resume."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mavquad.analysis.campaign import over_mavlink
from mavquad.analysis.campaign.draws import draw_parameters
from mavquad.analysis.campaign.flight import TIMING_COLUMNS, fly_one
from mavquad.analysis.campaign.runner import CampaignError, read_rows, run_campaign
from mavquad.analysis.campaign.spec import Draw, SpecError, load_spec
from mavquad.analysis.campaign.summary import conditions

distributed = pytest.importorskip("distributed")

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "campaigns" / "tiny.toml"
BIN = Path(sys.executable).parent
WAIT_S = 60.0  # the longest any condition here is waited for
THREADS_1 = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _wait(condition, what: str, timeout_s: float = WAIT_S):
    """Poll condition() until it is truthy; fail naming what was awaited."""
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.05)
    return value


def _rows(out: Path, spec) -> list[dict]:
    """The rows of a campaign folder without the timing columns, in index, controller order."""
    rows = read_rows(out, spec).to_pylist()
    drop = (*TIMING_COLUMNS, "traceback")
    return sorted(
        ({k: v for k, v in r.items() if k not in drop} for r in rows),
        key=lambda r: (r["index"], r["controller"]),
    )


@pytest.fixture(scope="module")
def tiny():
    return load_spec(TINY)


@pytest.fixture(scope="module")
def serial(tiny, tmp_path_factory) -> list[dict]:
    """The tiny campaign flown in this process without Dask: the reference rows."""
    out = tmp_path_factory.mktemp("serial")
    run_campaign(tiny, out, workers=0, say=lambda line: None)
    return _rows(out, tiny)


def _start(*args: str) -> subprocess.Popen:
    env = os.environ | THREADS_1
    return subprocess.Popen(
        [sys.executable, "-m", *args],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _start_worker(scheduler_file: Path) -> subprocess.Popen:
    """A `dask worker` process of its own (no nanny: a SIGKILL really ends it)."""
    return _start(
        "distributed.cli.dask_worker",
        "--scheduler-file",
        str(scheduler_file),
        "--nthreads",
        "1",
        "--no-nanny",
        "--no-dashboard",
        "--host",
        "127.0.0.1",
    )


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """`dask scheduler` and two `dask worker`s as separate processes on loopback TCP."""
    folder = tmp_path_factory.mktemp("cluster")
    scheduler_file = folder / "scheduler.json"
    processes = [
        _start(
            "distributed.cli.dask_scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--no-dashboard",
            "--scheduler-file",
            str(scheduler_file),
        )
    ]
    try:
        _wait(scheduler_file.exists, "the scheduler's file")
        processes += [_start_worker(scheduler_file) for _ in range(2)]
        with distributed.Client(scheduler_file=str(scheduler_file), timeout=WAIT_S) as client:
            client.wait_for_workers(2, timeout=WAIT_S)
            address = client.scheduler.address
        yield address, scheduler_file
    finally:
        for process in processes:
            process.kill()
            process.wait(timeout=WAIT_S)


def test_draws_depend_on_seed_and_index_only(tiny):
    """A flight's draws are the same alone or after others; another index or seed differs;
    naming one more quantity leaves the others' values as they were."""
    alone = draw_parameters(tiny, 4)
    after = [draw_parameters(tiny, i) for i in range(6)][4]
    assert alone == after
    assert draw_parameters(tiny, 3) != alone
    assert draw_parameters(dataclasses.replace(tiny, seed=8), 4) != alone
    more = dataclasses.replace(tiny, draws={**tiny.draws, "inertia_scale": Draw("uniform", (1, 2))})
    widened = draw_parameters(more, 4)
    assert widened["inertia_scale"] != 1.0
    assert {k: v for k, v in widened.items() if k != "inertia_scale"} == {
        k: v for k, v in alone.items() if k != "inertia_scale"
    }


def test_serial_flights_hold_and_have_every_column(serial, tiny):
    assert [(r["index"], r["controller"]) for r in serial] == [
        (i, c) for i in range(tiny.flights) for c in sorted(tiny.controllers)
    ]
    assert all(r["status"] == "ok" and r["rmse_m"] > 0 for r in serial)
    assert all(
        r["wind_speed_mps"] == draw_parameters(tiny, r["index"])["wind_speed_mps"] for r in serial
    )


@pytest.mark.alone
def test_two_local_workers_give_the_serial_rows(serial, tiny, tmp_path):
    lines = []
    run_campaign(tiny, tmp_path, workers=2, say=lines.append)
    assert any("2 worker(s)" in line for line in lines)
    assert any(line.startswith("campaign: dashboard http://") for line in lines)  # bokeh's
    assert _rows(tmp_path, tiny) == serial


@pytest.mark.alone
def test_scheduler_and_two_worker_processes_give_the_serial_rows(serial, tiny, cluster, tmp_path):
    address, _ = cluster
    done = subprocess.run(
        [BIN / "mavquad", "campaign", TINY, "--scheduler", address, "--out", tmp_path],
        capture_output=True,
        text=True,
        timeout=WAIT_S * 2,
    )
    assert done.returncode == 0, done.stderr
    assert f"Dask scheduler {address}" in done.stderr
    assert "| mpc | 6 | 6 |" in done.stdout  # the summary table, printed by the tool itself
    assert _rows(tmp_path, tiny) == serial
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["paired"]["draws"] == tiny.flights
    assert all((tmp_path / name).stat().st_size > 0 for name in ("cdf_rmse.png", "failure_map.png"))


@pytest.mark.alone
def test_a_sigkilled_worker_loses_no_flight_and_duplicates_none(serial, tiny, cluster, tmp_path):
    address, scheduler_file = cluster
    doomed = _start_worker(scheduler_file)
    # 48 draws last 4-5 s on three workers: the rows' first part file is written only after
    # FLUSH_S (2 s), so a shorter campaign can be over before anything is seen of it
    flights = 48
    try:
        with distributed.Client(address, timeout=WAIT_S) as client:
            client.wait_for_workers(3, timeout=WAIT_S)
            by_pid = {pid: a for a, pid in client.run(os.getpid).items()}
            doomed_address = by_pid[doomed.pid]
            campaign = subprocess.Popen(
                [BIN / "mavquad", "campaign", TINY, "--flights", str(flights)]
                + ["--scheduler", address, "--out", tmp_path],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            _wait(lambda: client.processing(doomed_address)[doomed_address], "a flight on it")
            assert campaign.poll() is None, "the campaign ended before the kill"
            doomed.send_signal(signal.SIGKILL)
        _, err = campaign.communicate(timeout=WAIT_S * 2)
    finally:
        doomed.kill()
        doomed.wait(timeout=WAIT_S)
    assert campaign.returncode == 0, err
    rows = _rows(tmp_path, tiny)
    keys = [(r["index"], r["controller"]) for r in rows]
    assert keys == [(i, c) for i in range(flights) for c in sorted(tiny.controllers)]
    assert all(r["status"] == "ok" for r in rows)
    assert rows[: len(serial)] == serial


def test_a_raising_flight_is_an_error_with_its_traceback_and_the_campaign_goes_on(tiny, tmp_path):
    """A normal draw of the turbulence intensity lands below zero in some flights: Dryden's
    constructor raises there, and only there."""
    wild = Draw("normal", (0.0, 5.0))
    spec = dataclasses.replace(tiny, draws={**tiny.draws, "turbulence_w20_mps": wild})
    run_campaign(spec, tmp_path, workers=0, say=lambda line: None)
    rows = read_rows(tmp_path, spec).to_pylist()
    assert len(rows) == spec.flights * len(spec.controllers)
    errors = [r for r in rows if r["status"] == "error"]
    assert errors and len(errors) < len(rows)
    for row in rows:
        assert (row["status"] == "error") == (row["turbulence_w20_mps"] < 0)
    assert all("sigma_scale must be >= 0" in r["reason"] for r in errors)
    assert all(
        "Traceback" in r["traceback"] and "DrydenTurbulence" in r["traceback"] for r in errors
    )


def test_a_flight_past_its_wall_clock_limit_fails(tiny, tmp_path):
    spec = dataclasses.replace(tiny, flights=1, wall_limit_s=1e-3)
    run_campaign(spec, tmp_path, workers=0, say=lambda line: None)
    rows = read_rows(tmp_path, spec).to_pylist()
    assert [r["status"] for r in rows] == ["failed"] * len(spec.controllers)
    assert all("wall-clock limit" in r["reason"] for r in rows)


def test_a_tripped_guard_is_a_failed_flight_with_its_reason(tiny, tmp_path):
    heavy = Draw("constant", (4.0,))  # twice what the rotors can lift: it sinks to the ground
    draws = {**tiny.draws, "mass_scale": heavy}
    spec = dataclasses.replace(tiny, flights=1, duration_s=2.0, draws=draws)
    run_campaign(spec, tmp_path, workers=0, say=lambda line: None)
    rows = read_rows(tmp_path, spec).to_pylist()
    assert [r["status"] for r in rows] == ["failed"] * len(spec.controllers)
    assert all(r["reason"].startswith("guard: ") for r in rows)
    assert all(0 < r["flown_s"] < spec.duration_s for r in rows)


def test_a_bad_spec_is_refused_with_one_line_per_mistake_before_any_worker(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[campaign]\nname = "bad"\nflights = 4\ntrajectory = "circle"\nduration_s = 2.0\n'
        "[draws]\nwind_speed_mps = { uniform = [5.0, 1.0] }\n"
    )
    out = tmp_path / "out"
    # nothing listens on the discard port: reaching for the scheduler would fail otherwise
    done = subprocess.run(
        [BIN / "mavquad", "campaign", bad, "--scheduler", "tcp://127.0.0.1:9", "--out", out],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 2, done.stderr
    assert "trajectory" in lines[0] and "circle" in lines[0]
    assert "wind_speed_mps" in lines[1] and "low <= high" in lines[1]
    assert not out.exists()


def test_resume_flies_only_what_is_missing(serial, tiny, tmp_path):
    first = dataclasses.replace(tiny, flights=3)
    run_campaign(first, tmp_path, workers=0, say=lambda line: None)
    parts = {p.name: p.read_bytes() for p in (tmp_path / "flights").iterdir()}
    with pytest.raises(CampaignError, match="--resume"):
        run_campaign(tiny, tmp_path, workers=0, say=lambda line: None)
    lines = []
    assert run_campaign(tiny, tmp_path, workers=0, resume=True, say=lines.append) == 6
    assert "3 of 6 draws to fly" in lines[0]
    assert all((tmp_path / "flights" / name).read_bytes() == data for name, data in parts.items())
    assert _rows(tmp_path, tiny) == serial
    assert run_campaign(tiny, tmp_path, workers=0, resume=True, say=lambda line: None) == 0
    other = dataclasses.replace(tiny, seed=tiny.seed + 1)
    with pytest.raises(CampaignError, match="different campaign"):
        run_campaign(other, tmp_path, workers=0, resume=True, say=lambda line: None)
    # written before a spec field existed: the same campaign, flown with that field's default
    marker = tmp_path / "campaign.json"
    older = {k: v for k, v in json.loads(marker.read_text()).items() if k != "rotorpy_vehicle"}
    marker.write_text(json.dumps(older))
    assert run_campaign(tiny, tmp_path, workers=0, resume=True, say=lambda line: None) == 0
    marker.write_text(json.dumps(older | {"plant": "rotorpy"}))  # a field that differs does not
    with pytest.raises(CampaignError, match="different campaign"):
        run_campaign(tiny, tmp_path, workers=0, resume=True, say=lambda line: None)


def test_a_rotorpy_campaign_flies_rotorpys_multirotor_on_the_same_draws(tiny):
    """plant = "rotorpy": the same draws flown on RotorPy's hummingbird in process, with the
    vehicle file derived from it; the rows differ from the built-in plant's flown with that
    file, so the plant was RotorPy's."""
    pytest.importorskip("rotorpy")
    draws = {k: v for k, v in tiny.draws.items() if k != "motor_tau_scale"}
    rotorpy = dataclasses.replace(
        tiny, flights=1, plant="rotorpy", vehicle="rotorpy_hummingbird", draws=draws
    )
    builtin = dataclasses.replace(rotorpy, plant="builtin")
    row, log = fly_one(rotorpy, 0, "mpc")
    same_draws, _ = fly_one(builtin, 0, "mpc")
    assert row["status"] == "ok" == same_draws["status"], (row["reason"], same_draws["reason"])
    assert row["mass_scale"] == same_draws["mass_scale"]
    assert row["rmse_m"] < 0.1 and row["rmse_m"] != same_draws["rmse_m"]
    assert log["t"][-1] >= rotorpy.duration_s - 0.02


def test_a_rotorpy_spec_takes_its_vehicle_file_and_refuses_a_motor_time_constant(tmp_path):
    pytest.importorskip("rotorpy")
    spec = tmp_path / "rotorpy.toml"
    head = '[campaign]\nname = "r"\nflights = 1\ntrajectory = "hover"\nduration_s = 1.0\n'
    spec.write_text(head + 'plant = "rotorpy"\nrotorpy_vehicle = "px4_sihsim_quadx"\n')
    assert load_spec(spec).vehicle == "rotorpy_px4_sihsim_quadx"
    spec.write_text(head + 'plant = "rotorpy"\n[draws]\nmotor_tau_scale = 2.0\n')
    with pytest.raises(SpecError, match=r"motor_tau_scale: RotorPy's rotors keep their own"):
        load_spec(spec)


def test_over_mavlink_a_flight_is_a_sitl_and_fly_pair_measured_over_its_pattern(tiny):
    """--over-mavlink: a draw is a lockstep mavquad-sitl + mavquad fly pair (take-off,
    pattern, landing) whose row is measured over the pattern alone, with the draw's values."""
    draws = {k: v for k, v in tiny.draws.items() if k in over_mavlink.DRAWN}
    spec = dataclasses.replace(
        tiny, flights=1, controllers=("mpc",), draws=draws, over_mavlink=True, duration_s=2.0
    )
    row, log = fly_one(spec, 0, "mpc")
    assert row["status"] == "ok", row["reason"]
    assert {k: row[k] for k in draw_parameters(spec, 0)} == draw_parameters(spec, 0)
    assert 0 < row["rmse_m"] < 0.1 and row["flown_s"] >= 1.9  # the pattern, not take-off
    assert 0.0 <= log["t"][0] < 0.01 and log["t"][-1] < spec.duration_s  # its first tick on


def test_over_mavlink_a_quantity_the_sitl_cannot_draw_is_refused_before_any_flight(tmp_path):
    out = tmp_path / "out"
    done = subprocess.run(
        [BIN / "mavquad", "campaign", TINY, "--over-mavlink", "--out", out],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 3, done.stderr  # tiny draws an offset, delay and loss
    for line, name in zip(lines, ("offset_north_m", "delay_ticks", "loss_fraction"), strict=True):
        assert f"{name}: not drawn over MAVLink" in line
    assert not out.exists()


def test_the_summary_says_what_held_and_failed_flights_drew(tiny):
    """Held flights' mean, failed flights' mean and range, per controller and quantity."""
    data = {
        "controller": np.array(["mpc", "lqr"] * 3),
        "status": np.array(["ok", "ok", "failed", "ok", "failed", "failed"]),
        "wind_speed_mps": np.array([2.0, 2.0, 10.0, 10.0, 14.0, 14.0]),
    }
    drawn = conditions(data, tiny)["wind_speed_mps"]
    assert drawn["mpc"] == {"held_mean": 2.0, "failed_mean": 12.0, "failed_range": [10.0, 14.0]}
    assert drawn["lqr"] == {"held_mean": 6.0, "failed_mean": 14.0, "failed_range": [14.0, 14.0]}
