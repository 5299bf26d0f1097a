"""Real autopilot SITLs for the tests: ArduCopter and PX4 (SIH) from ../shared, booted once each.

A boot takes 30-45 s before the vehicle has a position estimate, so `start_early` boots the
SITLs a session needs as soon as its tests are collected (conftest.py) and the modules' fixtures
take them over (`take`); `stop_all` ends whatever is left.  Each runs in its own temporary
folder on its own instance and UDP ports (ArduPilot instances 3-6, PX4 2-4, ports 25000-25999),
a child of this process, stopped by its pid.  `fly` runs `mavquad fly` against one; after it
exited, `observe` listens on the same port (the SITL keeps sending there) to see what the
vehicle does on its own.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2
from sitl_harness import Client

from mavquad.analysis.identify import identify
from mavquad.core.vehicle import load_vehicle
from mavquad.loopback import ROOT

SHARED = ROOT.parent / "shared"
VEHICLES = ROOT / "mavquad" / "core" / "vehicles"
STOP_TIMEOUT_S = 10.0
READY_S = 150.0  # a flight's handshake waits up to 120 s for position and pre-arm readiness
# PX4: EKF2 height from SIH's exact range finder: stock EKF2 height was measured here up to
# 4.9 m off in hover, with these 5 mm (on the ground +0.1-0.2 m); no flight logs
PX4_OVERRIDES = "SDLOG_MODE=-1 EKF2_HGT_REF=2 EKF2_RNG_CTRL=2 EKF2_BARO_CTRL=0 EKF2_GPS_CTRL=5"
ARDUPILOT_HOME = "-35.363261,149.165230,584,90"  # heading 90: far from north


@dataclass(frozen=True)
class Kind:
    """One autopilot: where its SITL is found, how it is started, how it is flown."""

    name: str
    env_var: str
    script: str
    port: int  # the SITL sends MAVLink here; `mavquad fly` listens
    instance: int
    system_id: int
    vehicle: Path
    fly_args: tuple[str, ...] = ()
    env: dict = field(default_factory=dict)

    def folder(self) -> Path | None:
        """The SITL's folder ($env_var, else <repo>/../shared/<name>), None if absent."""
        folder = Path(os.environ.get(self.env_var) or SHARED / self.name)
        return folder if (folder / self.script).is_file() else None

    def skip_reason(self) -> str:
        return (
            f"no {self.name} SITL: neither ${self.env_var} nor {SHARED / self.name} "
            f"has {self.script}"
        )

    def command(self, run_dir: Path) -> list[str]:
        script = str(self.folder() / self.script)
        if self.name == "px4":  # offboard link, GCS link (unused), run folder
            return [script, str(self.port), str(self.port + 10), str(run_dir)]
        return [script, str(self.port), str(run_dir)]


ARDUPILOT = Kind(
    "ardupilot",
    "MAVQUAD_ARDUPILOT_DIR",
    "run-sitl",
    port=25310,
    instance=3,
    system_id=1,
    vehicle=VEHICLES / "ardupilot_plus.toml",
    env={"SITL_INSTANCE": "3", "SITL_HOME": ARDUPILOT_HOME},
)
PX4 = Kind(
    "px4",
    "MAVQUAD_PX4_DIR",
    "run-sitl",
    port=25320,
    instance=2,
    system_id=3,  # PX4_INSTANCE + 1
    vehicle=VEHICLES / "px4_sih.toml",
    fly_args=("--rate-hz", "50"),  # its ODOMETRY streams at 50 Hz; MPC at 100 Hz on 2 busy cores
    env={"PX4_INSTANCE": "2", "PX4_PARAM_OVERRIDES": PX4_OVERRIDES},
)
KINDS = {kind.name: kind for kind in (ARDUPILOT, PX4)}


def on_instance(kind: Kind, instance: int, port: int) -> Kind:
    """kind as another SITL instance sending to port (a tool or test beside the tests' own);
    PX4's system id is its instance + 1."""
    if kind.name == "px4":
        env = {**kind.env, "PX4_INSTANCE": str(instance)}
        return replace(kind, port=port, instance=instance, system_id=instance + 1, env=env)
    env = {**kind.env, "SITL_INSTANCE": str(instance)}
    return replace(kind, port=port, instance=instance, env=env)


class AutopilotSitl:
    """One running SITL of kind, in a temporary folder, until `stop`."""

    def __init__(self, kind: Kind):
        self.kind = kind
        self.run_dir = Path(tempfile.mkdtemp(prefix=f"mavquad-{kind.name}-"))
        self._log = open(self.run_dir / "sitl.out", "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            kind.command(self.run_dir / "run"),
            env={**os.environ, **kind.env},
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # PX4's start-up scripts run children: stop them together
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.alive():
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()
        shutil.rmtree(self.run_dir, ignore_errors=True)


_started: dict[str, AutopilotSitl] = {}


def start_early(name: str) -> None:
    """Boot the SITL of autopilot name now, if it is there and not booted yet."""
    kind = KINDS[name]
    if name not in _started and kind.folder() is not None:
        _started[name] = AutopilotSitl(kind)


def take(name: str) -> AutopilotSitl:
    """The SITL of autopilot name, booted early or now; its module's fixture stops it."""
    start_early(name)
    return _started.pop(name)


def stop_all() -> None:
    while _started:
        _started.popitem()[1].stop()


def fly(sitl: AutopilotSitl, log_dir: Path, *args: str, vehicle: str | None = None):
    """`mavquad fly` against sitl with vehicle file `vehicle` (default: its own), logging in
    log_dir; the subprocess.Popen."""
    kind = sitl.kind
    command = [
        *(sys.executable, "-m", "mavquad.cli", "fly"),
        *("--connect", f"udpin:127.0.0.1:{kind.port}", "--target-system", str(kind.system_id)),
        *("--vehicle", vehicle or str(kind.vehicle), "--log", str(log_dir), *kind.fly_args),
        *args,
    ]
    return subprocess.Popen(
        command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc: subprocess.Popen, timeout_s: float) -> tuple[int, str, str]:
    """Wait for a flight; its exit status, stdout and stderr (killed after timeout_s)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"mavquad fly did not finish in {timeout_s} s\n{out}\n{err}") from None
    return proc.returncode, out, err


def identify_cli(log_dir: Path, out: Path, *args: str) -> subprocess.CompletedProcess:
    """`mavquad identify log_dir --out out *args`, as a user runs it."""
    command = [sys.executable, "-m", "mavquad.cli", "identify", str(log_dir), "--out", str(out)]
    command += args
    return subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)


def check_identified(log_dir: Path, kind: Kind, share_rel: float) -> None:
    """`mavquad identify` on a flight of kind (its base: the file flown, the folder's
    vehicle.toml): a file that loads, the hover share of kind's own vehicle file (within
    share_rel), and the rate loop fitted on roll and pitch (the step excites them), which needs
    the setpoints (stamped on mavquad's clock) and the vehicle's rates (on its boot time) on
    one clock."""
    out = log_dir / "identified.toml"
    done = identify_cli(log_dir, out)
    assert done.returncode == 0, done.stderr
    identified, own = load_vehicle(out), load_vehicle(kind.vehicle)
    share = identified.weight_n / (4 * identified.motor_thrust_max_n)
    own_share = own.weight_n / (4 * own.motor_thrust_max_n)
    assert share == pytest.approx(own_share, rel=share_rel), (share, own_share)
    found = identify(log_dir, load_vehicle(log_dir / "vehicle.toml"))  # the file flown
    assert found.output == "rates" and {"roll", "pitch"} <= set(found.axes)
    for axis in ("roll", "pitch"):
        fitted = found.axes[axis]
        assert fitted.fit > 0.7 and 0.002 < fitted.lag_s < 0.5, fitted


def observe(sitl: AutopilotSitl) -> Client:
    """Listen where the SITL sends (after `mavquad fly` exited): the vehicle on its own."""
    return Client(sitl.kind.port, source_component=190)


def metrics(log_dir: Path) -> dict:
    return json.loads((log_dir / "metrics.json").read_text())


def hovering(csv_path: Path) -> bool:
    """The flight log (flushed every 0.5 s) shows the take-off done: 3 s flown, 0.8 m up."""
    try:
        log = np.genfromtxt(csv_path, delimiter=",", names=True)
    except (FileNotFoundError, ValueError):
        return False
    return log.size > 1 and log["t"][-1] > 3.0 and -log["z"][-1] > 0.8


def kill_once_hovering(sitl: AutopilotSitl, log_dir: Path, timeout_s: float) -> float:
    """Fly a long hover against sitl and SIGKILL `mavquad fly` once it hovers (a controller
    lost in the air); the time.monotonic() of the kill."""
    proc = fly(sitl, log_dir, "--trajectory", "hover", "--duration", "60")
    deadline = time.monotonic() + timeout_s
    while not hovering(log_dir / "flight.csv"):
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, "never hovered"
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    killed_s = time.monotonic()
    proc.communicate()
    return killed_s


# --- the autopilot's own take-off, and what a flight's tlog says of the altitude ------------

ARDUPILOT_GUIDED, ARDUPILOT_LOITER, ARDUPILOT_LAND = 4, 5, 9  # Copter custom modes
PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER = 4 << 16 | 2 << 24, 4 << 16 | 3 << 24  # HEARTBEAT custom_mode
PX4_AUTO_LAND = (4, 6)  # DO_SET_MODE main, sub mode
OWN_TAKEOFF_HEIGHT_M = 3.0  # ArduPilot's NAV_TAKEOFF
PX4_TAKEOFF_HEIGHT_M = 2.5  # PX4's NAV_TAKEOFF, over the ground it stands on (MIS_TAKEOFF_ALT's)
_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
FORCE_DISARM = 21196  # COMPONENT_ARM_DISARM param2: disarm even in the air or mid take-off


def heartbeat(client: Client, kind: Kind, condition=lambda m: True, timeout: float = 5.0):
    """The next HEARTBEAT of kind's autopilot (PX4 also relays others') meeting condition."""
    return client.wait(
        "HEARTBEAT",
        lambda m: (
            m.get_srcSystem() == kind.system_id and m.get_srcComponent() == 1 and condition(m)
        ),
        timeout=timeout,
    )


def take_off_own(sitl: AutopilotSitl) -> float:
    """The autopilot's own take-off to a hover (ArduPilot: GUIDED, arm, NAV_TAKEOFF to
    OWN_TAKEOFF_HEIGHT_M; PX4: NAV_TAKEOFF to 2.5 m over its ground, AUTO.TAKEOFF, arm, its
    AUTO.LOITER), arming retried until its pre-arm checks pass, a failed take-off disarmed
    (forced); the altitude (m) it hovers at."""
    client = observe(sitl)
    try:
        try:
            if sitl.kind.name == "ardupilot":
                _take_off_guided(client, sitl.kind)
            else:
                _take_off_auto(client, sitl.kind)
        except AssertionError:  # left armed on the ground, it would fail the tests after too
            with contextlib.suppress(AssertionError):
                client.command(
                    mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                    0,
                    FORCE_DISARM,
                    target_system=sitl.kind.system_id,
                )
            raise
        settled = client.collect(2.0)  # its climb ends in a hover
        return -[m for m in settled if m.get_type() == "LOCAL_POSITION_NED"][-1].z
    finally:
        client.close()


def altitude_now_m(sitl: AutopilotSitl) -> float:
    """The altitude (m) of the autopilot's next LOCAL_POSITION_NED."""
    client = observe(sitl)
    try:
        position = client.wait(
            "LOCAL_POSITION_NED", lambda m: m.get_srcSystem() == sitl.kind.system_id, timeout=5.0
        )
        return -position.z
    finally:
        client.close()


def _take_off_guided(client: Client, kind: Kind) -> None:
    heartbeat(client, kind)
    position = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, position, 1e5)
    deadline = time.monotonic() + READY_S
    while True:
        client.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, ARDUPILOT_GUIDED)
        if client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0:
            break
        assert time.monotonic() < deadline, "ArduPilot never let itself be armed"
        client.collect(2.0)
    takeoff = client.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, OWN_TAKEOFF_HEIGHT_M)
    assert takeoff.result == mavlink2.MAV_RESULT_ACCEPTED
    client.wait("LOCAL_POSITION_NED", lambda m: -m.z > OWN_TAKEOFF_HEIGHT_M - 0.1, timeout=30.0)


def _take_off_auto(client: Client, kind: Kind) -> None:
    system = kind.system_id
    beat = heartbeat(client, kind)
    deadline = time.monotonic() + READY_S
    while True:
        assert time.monotonic() < deadline, f"PX4 never took off (mode {beat.custom_mode:#x})"
        client.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 4, 2, target_system=system)
        arm = client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=system)
        if arm.result != mavlink2.MAV_RESULT_ACCEPTED:
            client.collect(2.0)  # its pre-arm checks are not through yet
            continue
        # and the take-off itself, to an altitude given (AMSL): with the mode alone, or with a
        # NaN altitude (MIS_TAKEOFF_ALT, what MAVSDK sends), PX4 sat armed in AUTO.TAKEOFF on
        # the ground for 40 s in 3 of 5 CI runs, MAV_LANDED_STATE_TAKEOFF, 0.01 m up
        ground = client.wait("GLOBAL_POSITION_INT", timeout=5.0)
        target_amsl_m = ground.alt / 1e3 + PX4_TAKEOFF_HEIGHT_M
        nan = float("nan")
        with contextlib.suppress(AssertionError):  # unanswered: the heartbeat says the rest
            client.command(
                mavlink2.MAV_CMD_NAV_TAKEOFF,
                *(0, 0, 0, nan, nan, nan, target_amsl_m),
                target_system=system,
            )
        # PX4 disarms itself on the ground if it did not take off: then try again
        beat = heartbeat(
            client,
            kind,
            lambda m: m.custom_mode == PX4_AUTO_LOITER or not m.base_mode & _ARMED,
            timeout=40.0,
        )
        if beat.base_mode & _ARMED:
            return


def land_own(sitl: AutopilotSitl) -> None:
    """The autopilot's own LAND, from wherever it flies, until it disarmed on the ground; the
    command sent again once if unanswered (PX4 once left it so after its own take-off)."""
    client = observe(sitl)
    kind = sitl.kind
    try:
        mode = (ARDUPILOT_LAND,) if kind.name == "ardupilot" else PX4_AUTO_LAND

        def land():
            return client.command(
                mavlink2.MAV_CMD_DO_SET_MODE, 1, *mode, target_system=kind.system_id
            )

        try:
            ack = land()
        except AssertionError:  # unanswered
            ack = land()
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        heartbeat(client, kind, lambda m: not m.base_mode & _ARMED, timeout=60.0)
    finally:
        client.close()


def tlog_altitudes_m(tlog: Path, kind: Kind) -> list[float]:
    """Every altitude (-z, m) in the autopilot's LOCAL_POSITION_NED of a flight's tlog."""
    log = mavutil.mavlink_connection(str(tlog))
    altitudes = []
    while (msg := log.recv_match(type="LOCAL_POSITION_NED")) is not None:
        if msg.get_srcSystem() == kind.system_id:
            altitudes.append(-msg.z)
    log.close()
    return altitudes


MAX_DROP_M = 0.3  # issue 14's bound on the altitude lost in a take-over
TAKEOVER_TIMEOUT_S = 240.0  # for each of the two flights (readiness after a landing: 5-15 s)
OURS = 191  # mavquad fly's component id (MAV_COMP_ID_ONBOARD_COMPUTER) in a tlog
# what would move a vehicle: setpoints, and the commands that switch its mode, arm or disarm
# it, take it off or land it
SETPOINTS = {"SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "SET_ACTUATOR_CONTROL_TARGET"}
MOVING_COMMANDS = {
    mavlink2.MAV_CMD_DO_SET_MODE,
    mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
    mavlink2.MAV_CMD_NAV_TAKEOFF,
    mavlink2.MAV_CMD_NAV_LAND,
}


def tlog_sent_moving(tlog: Path) -> list[str]:
    """What mavquad sent in a flight's tlog that would move the vehicle (SETPOINTS,
    MOVING_COMMANDS), by message name or command id."""
    log = mavutil.mavlink_connection(str(tlog))
    sent = []
    while (msg := log.recv_match()) is not None:
        if msg.get_srcComponent() != OURS:
            continue
        if msg.get_type() in SETPOINTS:
            sent.append(msg.get_type())
        elif msg.get_type() == "COMMAND_LONG" and msg.command in MOVING_COMMANDS:
            sent.append(f"COMMAND_LONG {msg.command}")
    log.close()
    return sent


def _heartbeat_now(sitl: AutopilotSitl):
    """The autopilot's next HEARTBEAT, on a link of its own."""
    client = observe(sitl)
    try:
        return heartbeat(client, sitl.kind)
    finally:
        client.close()


def refused_then_taken_over(sitl: AutopilotSitl, tmp_path: Path) -> tuple[float, dict, str]:
    """The vehicle hovering under the autopilot (after `take_off_own`): `--takeover refuse`
    exits 1 having sent nothing that moves it (no setpoint, no mode, arming, take-off or
    landing command), and it is still armed in the mode it hovered in, over 1 m up (its own
    hover wanders: PX4 SIH's AUTO.LOITER by 0.3 m within seconds, so its altitude says little
    of ours); then the helix taken over and handed back with --end hold, exit 0.  The
    altitude the take-over lost (m), its summary.json and its stderr."""
    mode = _heartbeat_now(sitl).custom_mode
    refusing = fly(sitl, tmp_path / "refused", "--takeover", "refuse")
    code, _, err = finish(refusing, TAKEOVER_TIMEOUT_S)
    assert code == 1, err
    assert "--takeover refuse leaves it to the autopilot as it is" in err
    assert tlog_sent_moving(tmp_path / "refused" / "flight.tlog") == []
    after = _heartbeat_now(sitl)
    assert after.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED and after.custom_mode == mode
    assert altitude_now_m(sitl) > 1.0
    log_dir = tmp_path / "taken"
    helix = ("--trajectory", "helix", "--duration", "8", "--end", "hold")
    code, _, err = finish(fly(sitl, log_dir, *helix), TAKEOVER_TIMEOUT_S)
    assert code == 0, err
    altitudes = tlog_altitudes_m(log_dir / "flight.tlog", sitl.kind)
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["started"] == "in the air" and "takeoff" not in summary["phases"]
    return max(0.0, altitudes[0] - min(altitudes)), summary, err
