"""`mavquad fly` end to end over real UDP on 127.0.0.1, against a small fake autopilot.

The fake (below) is a pymavlink autopilot in a thread: HEARTBEAT, COMMAND_ACKs, and ATTITUDE +
LOCAL_POSITION_NED of the in-process `mavquad.sim.physics.Plant`, flown by the
SET_ACTUATOR_CONTROL_TARGET it receives (through `Mixer.denormalize`), in real time at 100 Hz
or in lockstep.  The controller runs as a subprocess, as a user would start it.
"""

from __future__ import annotations

import json
import math
import select
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.analysis.flightlog import read_csv
from mavquad.core.dynamics import hover_wrench
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import load_vehicle
from mavquad.offboard.loop import FLIGHT_COLUMNS
from mavquad.offboard.preflight import AT_REST_HOLD_S
from mavquad.planning.trajectories import LANDING_BELOW_M
from mavquad.sim.physics import Plant

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
EXTERNAL = 1  # PROTOCOL.md: generic custom_mode in which actuator setpoints are applied
HOLD = 2  # the one in which it holds by itself (here: hover thrust, level)
LAND = 3  # and the one in which the autopilot lands by itself, then disarms
FLY_TIMEOUT_S = 40.0
LOCKSTEP_TIMEOUT_S = 1.0  # PROTOCOL.md: the vehicle advances anyway after this


class FakeAutopilot(threading.Thread):
    """A generic-profile autopilot on an ephemeral UDP port; it answers whoever sends to it."""

    def __init__(
        self,
        arm_result=ACCEPTED,
        lockstep=False,
        pause_after_arm=None,
        nan_after_s=None,
        jump_after_s=None,
        drift=None,
        silent_for_s=0.0,
    ):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, 1, 1)
        self.vehicle = load_vehicle("default")
        self.mixer = Mixer.for_vehicle(self.vehicle)
        self.plant = Plant(self.vehicle)
        self.period_s = 0.01
        self.arm_result, self.lockstep = arm_result, lockstep
        self.pause_after_arm = pause_after_arm  # (after s, for s): telemetry stops meanwhile
        self.nan_after_s = nan_after_s  # s after arming: the position it reports turns NaN
        self.jump_after_s = jump_after_s  # (s after arming, m): its reported x jumps by m
        # (steady until s, in pulses until s, m/s), from the first contact: disarmed, its
        # estimate moves north, then for the first half of each second only
        self.drift = drift
        self.silent_for_s = silent_for_s  # after the first contact: heartbeats, no telemetry
        self.contact_s: float | None = None
        self.armed = False
        self.armed_at: float | None = None
        self.mode = 0
        self.controls = np.zeros(4)
        self.peer = None
        self.tick = 0
        self.received: list[tuple[float, object]] = []  # (time.monotonic(), message)
        self.halt = threading.Event()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.halt.set()
        self.join(5)
        self.sock.close()

    def send(self, msg) -> None:
        if self.peer is not None:
            self.sock.sendto(msg.pack(self.mav), self.peer)

    def run(self) -> None:
        t0 = due = beat_due = time.monotonic()
        while not self.halt.is_set():
            timeout_s = max(0.0, min(due, beat_due) - time.monotonic())
            ready, _, _ = select.select([self.sock], [], [], timeout_s)
            now = time.monotonic()
            if ready:
                data, peer = self.sock.recvfrom(4096)
                if self.peer is None:
                    due = beat_due = self.contact_s = now  # say hello at once
                self.peer = peer
                for msg in self.mav.parse_buffer(data) or []:
                    if self.handle(msg, now):
                        due = now  # lockstep: this tick's setpoint arrived
            if now >= beat_due:
                beat_due = now + 1.0
                armed = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
                base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | armed
                self.send(self.mav.heartbeat_encode(2, 0, base_mode, self.mode, 4))
            if now >= due:
                self.step()
                if not self.paused(now):
                    self.telemetry()
                due = now + LOCKSTEP_TIMEOUT_S if self.lockstep else t0 + self.tick * self.period_s

    def paused(self, now: float) -> bool:
        if self.contact_s is None or now - self.contact_s < self.silent_for_s:
            return True
        if self.pause_after_arm is None or self.armed_at is None:
            return False
        after, length = self.pause_after_arm
        return after <= now - self.armed_at < after + length

    def step(self) -> None:
        thrusts = np.zeros(4)
        if self.armed and self.mode == EXTERNAL:
            wrench = self.mixer.denormalize(self.controls)
            thrusts = np.clip(
                self.mixer.rotor_thrusts(wrench), self.mixer.thrust_min_n, self.mixer.thrust_max_n
            )
        elif self.armed and self.mode == HOLD:
            thrusts = np.full(4, self.vehicle.weight_n / 4)
        elif self.armed and self.mode == LAND:  # sink on 90 % of the weight, disarm on the ground
            thrusts = np.full(4, 0.9 * self.vehicle.weight_n / 4)
            if self.plant.on_ground and self.plant.x[8] == 0.0:
                self.armed = False
        self.plant.command_rotor_thrusts(thrusts)
        self.plant.advance(self.period_s)
        self.tick += 1

    def telemetry(self) -> None:
        ms = self.tick * 10
        x = list(self.plant.x)
        since_arming = None if self.armed_at is None else time.monotonic() - self.armed_at
        if self.nan_after_s is not None and since_arming is not None:
            x[0] = math.nan if since_arming > self.nan_after_s else x[0]
        if self.jump_after_s is not None and since_arming is not None:
            after_s, jump_m = self.jump_after_s
            x[0] += jump_m if since_arming > after_s else 0.0
        if self.drift is not None and self.contact_s is not None and not self.armed:
            steady_s, pulsed_s, speed_mps = self.drift
            since_s = time.monotonic() - self.contact_s
            moving = since_s < steady_s or (since_s < pulsed_s and since_s % 1.0 < 0.5)
            x[6] += speed_mps if moving else 0.0
        self.send(self.mav.attitude_encode(ms, *x[3:6], *x[9:12]))
        self.send(self.mav.local_position_ned_encode(ms, *x[0:3], *x[6:9]))
        if self.tick % 20 == 0:
            on_ground = self.plant.on_ground
            landed = mavlink2.MAV_LANDED_STATE_ON_GROUND if on_ground else 2  # 2: in air
            self.send(self.mav.extended_sys_state_encode(0, landed))

    def handle(self, msg, now: float) -> bool:
        """Act on one message; True if it is lockstep's setpoint for the current tick."""
        self.received.append((now, msg))
        kind = msg.get_type()
        if kind == "SET_ACTUATOR_CONTROL_TARGET":
            self.controls = np.array(msg.controls[:4])
            return self.lockstep and msg.time_usec == self.tick * 10_000
        if kind == "COMMAND_LONG":
            result = ACCEPTED
            if msg.command == mavlink2.MAV_CMD_DO_SET_MODE:
                # as mavquad-sitl's generic profile: EXTERNAL only once armed
                result = ACCEPTED if self.armed else mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
                self.mode = int(msg.param2) if self.armed else self.mode
            elif msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                arming = msg.param1 == 1
                result = self.arm_result if arming else ACCEPTED
                self.armed = arming and result == ACCEPTED
                self.mode = EXTERNAL if self.armed else 0  # arming with a stream: EXTERNAL
                self.armed_at = now if self.armed else self.armed_at
            self.send(
                self.mav.command_ack_encode(
                    msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )
        return False

    def messages(self, kind: str) -> list[tuple[float, object]]:
        return [(t, m) for t, m in list(self.received) if m.get_type() == kind]


def fly(port: int, *args: str, log_dir=None) -> subprocess.Popen:
    command = [sys.executable, "-m", "mavquad.cli", "fly", "--connect", f"udpout:127.0.0.1:{port}"]
    if log_dir is not None:
        command += ["--log", str(log_dir)]
    return subprocess.Popen(
        [*command, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc: subprocess.Popen, timeout_s: float = FLY_TIMEOUT_S) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"mavquad fly did not finish in {timeout_s} s\n{out}\n{err}")
    return proc.returncode, out, err


def wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def assert_landed_and_disarmed(fake: FakeAutopilot, x=0.0, y=0.0) -> None:
    """Down and disarmed where it should be; 0.15 m allows for late ticks on a loaded machine
    (the touchdown is flown in real time, and the ground stops the vehicle where it lands)."""
    assert not fake.armed
    assert fake.plant.on_ground
    assert fake.plant.x[0] == pytest.approx(x, abs=0.15)
    assert fake.plant.x[1] == pytest.approx(y, abs=0.15)


def test_no_heartbeat_is_one_line_and_exit_2(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        port = silent.getsockname()[1]
        code, out, err = finish(fly(port, "--heartbeat-timeout-s", "0.5", log_dir=tmp_path), 20)
    assert code == 2
    assert err.strip().splitlines() == [
        "mavquad: error: no heartbeat from a vehicle within 0.5 s: a HEARTBEAT from system 1 "
        f"(its autopilot, component 1) on udpout:127.0.0.1:{port}: nothing came; udpout sends "
        "there and hears only replies: a vehicle that sends first (mavquad-sitl, PX4 SITL) "
        "needs udpin:0.0.0.0:PORT, PORT the one it sends to"
    ]


def _read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    """The next line proc writes on stderr, or "" at timeout_s."""
    ready, _, _ = select.select([proc.stderr], [], [], timeout_s)
    return proc.stderr.readline() if ready else ""


def test_the_heartbeat_wait_says_within_1_s_where_it_listens_and_a_signal_exits_4(tmp_path):
    """udpin on a port nobody sends to: after HEARTBEAT_TELL_S (plus the interpreter's
    start-up), long before the 60 s timeout, a line names the port and the usual mistakes;
    SIGINT then ends it with 4 (interrupted), not 0."""
    port = free_port()
    command = [sys.executable, "-m", "mavquad.cli", "fly", "--connect", f"udpin:127.0.0.1:{port}"]
    command += ["--log", str(tmp_path), "--heartbeat-timeout-s", "60"]  # the wait, not its end
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        started = time.monotonic()
        line = _read_line(proc, 15.0)  # the interpreter's start-up (imports) comes first
        assert line.startswith("mavquad: waiting for a HEARTBEAT from system 1"), line
        assert f"nothing came to port {port}" in line and "udpout:HOST:PORT" in line
        assert time.monotonic() - started < 15.0
        proc.send_signal(signal.SIGINT)
        code, _, err = finish(proc, 20)
    finally:
        proc.kill()
    assert code == 4, err
    assert "interrupted before take-off" in err


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_arming_denied_is_a_clear_error(tmp_path):
    with FakeAutopilot(arm_result=mavlink2.MAV_RESULT_DENIED) as fake:
        code, _, err = finish(fly(fake.port, log_dir=tmp_path))
        assert not fake.armed
    assert code == 1
    assert "mavquad: error: arming denied: MAV_RESULT_DENIED" in err.splitlines()


def test_step_flight_writes_csv_tlog_and_metrics(tmp_path):
    with FakeAutopilot() as fake:
        code, out, err = finish(
            fly(fake.port, "--trajectory", "step", "--duration", "2", log_dir=tmp_path)
        )
        assert code == 0, err
        assert_landed_and_disarmed(fake, x=1.0, y=1.0)
        # setpoints streamed for a second before arming (which enters EXTERNAL here)
        first_setpoint = fake.messages("SET_ACTUATOR_CONTROL_TARGET")[0][0]
        commands = fake.messages("COMMAND_LONG")
        arm_at = next(t for t, m in commands if m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM)
        assert arm_at - first_setpoint >= 0.9
        assert any(m.command == mavlink2.MAV_CMD_DO_SET_MODE for _, m in commands)
        _, beat = next((t, m) for t, m in fake.messages("HEARTBEAT") if m.get_srcComponent() == 191)
        assert (beat.type, beat.autopilot) == (
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink2.MAV_AUTOPILOT_INVALID,
        )
    log = read_csv(tmp_path / "flight.csv")
    assert tuple(log) == FLIGHT_COLUMNS
    assert len(log["t"]) > 500
    # the plan's clock starts at the flight's first tick: none was skipped while it was built
    assert log["t"][0] == 0.0, log["t"][:3]
    assert np.all(np.diff(log["t"]) > 0)
    assert log["z"].min() < -1.9  # took off 1 m, stepped 1 m up
    metrics = json.loads((tmp_path / "metrics.json").read_text())["flight"]
    assert metrics["rmse_m"] < 0.1
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["output"] == "actuator" and summary["autopilot"] == "generic"
    assert set(summary["step"]) == {"x", "y", "z"}
    assert "step x: rise" in out and "logs:" in out
    # the tlog holds both directions and reads back with pymavlink
    tlog = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    seen = set()
    while (msg := tlog.recv_match()) is not None:
        seen.add((msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type()))
    assert {
        (1, 1, "HEARTBEAT"),
        (1, 1, "ATTITUDE"),
        (1, 1, "LOCAL_POSITION_NED"),
        (1, 1, "COMMAND_ACK"),
        (1, 191, "HEARTBEAT"),
        (1, 191, "COMMAND_LONG"),
        (1, 191, "SET_ACTUATOR_CONTROL_TARGET"),
    } <= seen


def test_stale_telemetry_sends_the_safe_command_then_recovers(tmp_path):
    pause = (3.0, 0.6)  # s after arming (hovering at 1 m), for s
    with FakeAutopilot(pause_after_arm=pause) as fake:
        code, out, err = finish(fly(fake.port, "--duration", "2.5", log_dir=tmp_path))
        assert code == 0, err
        assert_landed_and_disarmed(fake)
        hover = Mixer.for_vehicle(fake.vehicle).normalize(hover_wrench(fake.vehicle))
        during = [
            m.controls[:4]
            for t, m in fake.messages("SET_ACTUATOR_CONTROL_TARGET")
            if fake.paused(t - 0.3) and fake.paused(t)
        ]
    assert during and np.allclose(during, hover, atol=1e-6)
    assert err.count("telemetry stale") == 1 and err.count("telemetry back") == 1
    log = read_csv(tmp_path / "flight.csv")
    assert 20 <= log["safe"].sum() <= 50
    assert json.loads((tmp_path / "summary.json").read_text())["stale_episodes"] == 1


def test_sigterm_lands_disarms_and_keeps_the_logs(tmp_path):
    """... and a plan long enough to hold the event loop while it is built (a 300 s hover:
    ~1.2 s) still starts on fresh telemetry, not blind."""
    with FakeAutopilot() as fake:
        proc = fly(fake.port, "--duration", "300", log_dir=tmp_path)
        wait_for(lambda: fake.plant.x[2] < -0.9, 20, "the take-off")
        proc.send_signal(signal.SIGTERM)
        code, out, err = finish(proc)
        assert code == 4, err  # interrupted, landed
        assert_landed_and_disarmed(fake)
    assert "landing" in err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "interrupted"
    assert summary["stale_episodes"] == 0 and summary["safe_ticks"] == 0
    phases = summary["phases"]  # cut at the signal: nothing measured past it
    assert max(end for _, end in phases.values()) == pytest.approx(summary["ended_at_s"])
    log = read_csv(tmp_path / "flight.csv")
    assert log["t"][-1] < 15  # it did not fly the 300 s hover
    assert 0 <= log["z_ref"][-1] <= LANDING_BELOW_M  # landing, its reference at the ground
    assert log["z"][-1] == pytest.approx(0.0, abs=0.01)
    assert (tmp_path / "metrics.json").exists() and "logs:" in out


def _disarms(fake: FakeAutopilot) -> list:
    return [
        m
        for _, m in fake.messages("COMMAND_LONG")
        if m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 0
    ]


def test_second_signal_hands_the_landing_to_the_autopilot(tmp_path):
    """A repeated Ctrl-C hurries the landing (the autopilot's LAND), it never disarms in flight."""
    with FakeAutopilot() as fake:
        proc = fly(fake.port, "--duration", "30", log_dir=tmp_path)
        wait_for(lambda: fake.plant.x[2] < -0.5, 20, "the take-off")
        proc.send_signal(signal.SIGINT)
        wait_for(lambda: fake.plant.x[8] > 0.05, 5, "the landing")  # signals do not queue
        proc.send_signal(signal.SIGINT)
        code, _, err = finish(proc)
        modes = [m.param2 for _, m in fake.messages("COMMAND_LONG") if m.command == 176]
        assert_landed_and_disarmed(fake)
        assert not _disarms(fake)  # it disarmed itself on the ground
    assert code == 4, err
    assert modes[-1] == LAND
    assert "handing back: LAND: MAV_RESULT_ACCEPTED" in err


def test_telemetry_that_turns_nan_trips_the_guard_and_lands(tmp_path):
    with FakeAutopilot(nan_after_s=3.0) as fake:
        code, out, err = finish(fly(fake.port, "--duration", "10", log_dir=tmp_path))
        modes = [m.param2 for _, m in fake.messages("COMMAND_LONG") if m.command == 176]
        assert_landed_and_disarmed(fake, x=fake.plant.x[0], y=fake.plant.x[1])
        assert not _disarms(fake)
    assert code == 3, err
    assert "guard tripped: the state estimate is not finite" in err
    assert "Traceback" not in err
    assert modes[-2:] == [HOLD, LAND]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "guard"
    assert 2.5 < summary["ended_at_s"] < 3.5


def test_an_estimate_that_jumps_moves_the_plan_not_the_vehicle(tmp_path):
    """The reported position jumps 1.5 m north in flight (an estimator correction): the plan
    follows it, so the vehicle itself stays over the spot it hovered above."""
    with FakeAutopilot(jump_after_s=(3.0, 1.5)) as fake:
        proc = fly(fake.port, "--duration", "6", log_dir=tmp_path)
        wait_for(lambda: fake.armed_at is not None, 20, "arming")
        wait_for(lambda: time.monotonic() - fake.armed_at > 2.9, 10, "the hover before the jump")
        x_before = fake.plant.x[0]
        drift = []
        while proc.poll() is None:
            drift.append(abs(fake.plant.x[0] - x_before))
            time.sleep(0.05)
        code, _, err = finish(proc)
    assert code == 0, err
    assert "estimate jumped by 1.50 m: the plan moves with it" in err
    assert max(drift) < 0.3  # without the plan moving it flies 1.5 m south


def test_no_take_off_while_the_estimate_moves_on_the_ground(tmp_path):
    """The estimate says 1.5 m/s north while the vehicle stands (PX4 SIH's EKF2 dead-reckons
    so before it fuses GPS), then does so in pulses: mavquad waits, saying so, and arms only
    once the estimate has been at rest for AT_REST_HOLD_S (its telemetry starts 1 s after its
    heartbeat, as a booting autopilot's does)."""
    with FakeAutopilot(drift=(6.0, 9.0, 1.5), silent_for_s=1.0) as fake:
        code, _, err = finish(fly(fake.port, "--duration", "2", log_dir=tmp_path))
        # at rest for good from the last pulse's end, 8.5 s (the hold cannot end sooner);
        # without the hold it arms in a pause, at about 7.6 s
        assert fake.armed_at is not None and fake.armed_at - fake.contact_s > 8.5 + AT_REST_HOLD_S
        # and until it arms, whatever the estimate says, no torque and no thrust is asked for
        before = [
            m.controls[:4]
            for t, m in fake.messages("SET_ACTUATOR_CONTROL_TARGET")
            if t < fake.armed_at
        ]
    assert len(before) > 100 and not np.any(before)
    assert code == 0, err
    assert (
        "mavquad: waiting for the vehicle's estimate to rest on the ground (it says 1.50 m/s; "
        "< 1 m/s to take off): 5 s of 120 s"
    ) in err.splitlines()


def test_sigquit_is_the_emergency_stop(tmp_path):
    with FakeAutopilot() as fake:
        proc = fly(fake.port, "--duration", "30", log_dir=tmp_path)
        wait_for(lambda: fake.plant.x[2] < -0.5, 20, "the take-off")
        proc.send_signal(signal.SIGQUIT)
        code, _, err = finish(proc)
        disarms = _disarms(fake)
    assert code == 4, err
    assert disarms and disarms[0].param2 == 21196  # forced: it was in the air
    assert "emergency stop" in err


def test_lockstep_flight_echoes_the_vehicle_time(tmp_path):
    with FakeAutopilot(lockstep=True) as fake:
        code, _, err = finish(fly(fake.port, "--duration", "1", "--lockstep", log_dir=tmp_path))
        assert code == 0, err
        assert_landed_and_disarmed(fake)
        stamps = [m.time_usec for _, m in fake.messages("SET_ACTUATOR_CONTROL_TARGET")]
    assert np.all(np.diff(stamps) >= 0)
    log = read_csv(tmp_path / "flight.csv")
    assert np.allclose(np.diff(log["t"]), 0.01)  # one row per vehicle tick, none skipped


def test_controller_settings_come_from_the_file_and_the_flags_given_over_them(tmp_path):
    """--controller-config sets the flight's controller (its solver, grid, rate); a flag given
    on the command line wins over the file; summary.json records what flew."""
    settings = tmp_path / "controller.toml"
    settings.write_text('solver = "osqp"\nhorizon_step_s = "none"\nrate_hz = 80.0\n')
    with FakeAutopilot(lockstep=True) as fake:
        command = ("--duration", "1", "--lockstep", "--controller-config", str(settings))
        code, _, err = finish(fly(fake.port, *command, "--rate-hz", "100", log_dir=tmp_path))
        assert code == 0, err
    flown = json.loads((tmp_path / "summary.json").read_text())["controller_settings"]
    assert (flown["solver"], flown["horizon_step_s"], flown["rate_hz"]) == ("osqp", None, 100.0)
    assert flown["solve_time_limit_s"] == "inf"  # lockstep waits for every solve


def test_a_wrong_controller_settings_file_is_one_line_and_exit_2(tmp_path):
    settings = tmp_path / "controller.toml"
    settings.write_text('solver = "cplex"\n')
    code, _, err = finish(fly(free_port(), "--controller-config", str(settings)), 20)
    assert code == 2
    assert err.strip().splitlines() == [
        f"mavquad: error: controller settings {settings}: solver must be one of "
        "('daqp', 'osqp', 'piqp'), got 'cplex'"
    ]
