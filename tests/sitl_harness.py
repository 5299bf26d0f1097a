"""Helpers for the SITL loopback tests: start `python -m sitl.cli` and talk to it with pymavlink."""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.core.vehicle import load_vehicle
from mavquad.loopback import fly_command, free_udp_port, sitl_command, sitl_links, spawn, stop
from mavquad.mavlink.signing import signing_now
from mavquad.offboard.outputs import hover_controls

DEFAULT_VEHICLE = load_vehicle()
# the normalized collective thrust that holds the default vehicle (the one normalization)
HOVER_THRUST = float(hover_controls(DEFAULT_VEHICLE)[3])
START_TIMEOUT_S = 15.0  # first HEARTBEAT; imports alone take ~0.5 s on an idle machine


class Client:
    """A pymavlink udpin endpoint that keeps every message it received, in order."""

    def __init__(self, port: int, source_component: int = 191) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=255, source_component=source_component
        )
        self.history: list = []

    @property
    def mav(self):
        """The codec; pymavlink swaps it for MAVLink 2 when the first v2 packet arrives."""
        return self.conn.mav

    @property
    def sitl_address(self) -> tuple:
        """Where the SITL's packets come from (pymavlink's udpin answers every sender)."""
        return next(iter(self.conn.clients))

    def pump(self, timeout: float) -> None:
        """Receive for up to timeout s (returns after the first message); 0: only what is queued."""
        if timeout > 0:
            msg = self.conn.recv_match(blocking=True, timeout=timeout)
        else:  # recv_match's timeout=0 gives up before it reads, whatever is queued
            msg = self.conn.recv_match(blocking=False)
        while msg is not None:
            if msg.get_type() != "BAD_DATA":
                self.history.append(msg)
            msg = self.conn.recv_match(blocking=False)

    def drain(self) -> None:
        """Receive what is queued now: a full socket would drop the answer to what we send next."""
        self.pump(0.0)

    def mark(self) -> int:
        return len(self.history)

    def wait(
        self,
        msg_type: str,
        condition: Callable = lambda m: True,
        timeout: float = 5.0,
        since: int | None = None,
        every: Callable[[], None] | None = None,
        every_s: float = 0.02,
    ):
        """First msg_type message after index since (default: now) meeting condition.

        every, if given, is called every every_s seconds while waiting (to stream setpoints).
        """
        start = index = self.mark() if since is None else since
        deadline = time.monotonic() + timeout
        next_call = time.monotonic()
        while True:
            for msg in self.history[index:]:
                if msg.get_type() == msg_type and condition(msg):
                    return msg
            index = len(self.history)
            now = time.monotonic()
            if now >= deadline:
                seen = sorted({m.get_type() for m in self.history[start:]})
                raise AssertionError(
                    f"no {msg_type} met the condition within {timeout} s (received: {seen})"
                )
            if every is not None and now >= next_call:
                every()
                next_call = now + every_s
            wait_s = min(deadline, next_call if every else deadline) - now
            self.pump(min(0.1, wait_s))

    def collect(
        self, duration_s: float, every: Callable[[], None] | None = None, every_s: float = 0.02
    ) -> list:
        """Every message received during duration_s seconds (calling every meanwhile)."""
        start = self.mark()
        with contextlib.suppress(AssertionError):
            self.wait("NEVER", timeout=duration_s, every=every, every_s=every_s)
        return self.history[start:]

    def command(self, command: int, *params: float, target_system: int = 1, timeout=3.0):
        """Send a COMMAND_LONG (params padded to 7) and return its COMMAND_ACK."""
        padded = [*params, *[0.0] * (7 - len(params))]
        self.drain()
        since = self.mark()
        self.mav.command_long_send(target_system, 1, command, 0, *padded)
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout, since)

    def close(self) -> None:
        self.conn.close()


class Sender:
    """A raw UDP socket with its own codec, as any other radio in range: packs and sends.

    With key, packets are signed (link_id 0, timestamps from now); `packet()` returns the
    bytes so a test can replay them.
    """

    def __init__(
        self, address: tuple, key: bytes | None = None, system: int = 255, component: int = 191
    ) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink2.MAVLink(None, system, component)
        if key is not None:
            self.mav.signing.secret_key, self.mav.signing.sign_outgoing = key, True
            self.mav.signing.timestamp = signing_now()

    def packet(self, msg) -> bytes:
        return msg.pack(self.mav)

    def send(self, msg) -> bytes:
        data = self.packet(msg)
        self.sock.sendto(data, self.address)
        return data

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def command(self, command: int, *params: float) -> bytes:
        padded = [*params, *[0.0] * (7 - len(params))]
        return self.send(self.mav.command_long_encode(1, 1, command, 0, *padded))

    def actuator(self, thrust: float, roll: float = 0.0, time_usec: int = 0) -> bytes:
        controls = [roll, 0.0, 0.0, thrust, 0.0, 0.0, 0.0, 0.0]
        return self.send(self.mav.set_actuator_control_target_encode(time_usec, 0, 1, 1, controls))

    def close(self) -> None:
        self.sock.close()


def read_stats(path: Path) -> dict | None:
    """The SITL's --stats-file, or None before its first write."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None


def wait_stats(
    path: Path, condition: Callable[[dict], bool], client: Client, timeout: float = 5.0
) -> dict:
    """The first stats snapshot meeting condition (the file is rewritten every second).

    The client keeps receiving meanwhile: a socket nobody reads overflows within a second of
    telemetry, and the kernel then drops what the test waits for next.
    """
    deadline = time.monotonic() + timeout
    while True:
        stats = read_stats(path)
        if stats is not None and condition(stats):
            return stats
        if time.monotonic() >= deadline:
            raise AssertionError(f"stats never met the condition within {timeout} s: {stats}")
        client.pump(0.05)


class Sitl:
    """One SITL subprocess; stop() sends SIGTERM and returns its exit code."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = spawn(sitl_command(*args), stdout=subprocess.DEVNULL, stderr=self._log)

    def log(self) -> str:
        return self.log_path.read_text()

    def stop(self, sig: int = signal.SIGTERM) -> int:
        code = stop(self.proc, timeout_s=10, sig=sig)
        self._log.close()
        return code


def start(tmp_path: Path, *args: str, name: str = "sitl") -> tuple[Sitl, Client]:
    """A SITL whose offboard link sends to a fresh Client; waits for its first HEARTBEAT."""
    port = free_udp_port()
    client = Client(port)
    sitl = Sitl([*sitl_links(port), *args], tmp_path / f"{name}.log")
    try:
        client.wait("HEARTBEAT", timeout=START_TIMEOUT_S)
    except AssertionError:
        sitl.stop()
        client.close()
        raise AssertionError(f"SITL did not start:\n{sitl.log()}") from None
    return sitl, client


FLIGHT_TIMEOUT_S = 240.0  # a real-time flight and its hand-back on a loaded host


class Watched:
    """One `mavquad fly` against one mavquad-sitl, the SITL's ground-station link listened to
    throughout (LOCAL_POSITION_NED there is the plant's truth: no sensor noise by default):
    `run` flies to the end and returns the controller's exit status."""

    def __init__(self, tmp_path: Path, sitl_args, name: str = "flight") -> None:
        self.log_dir = tmp_path / name
        self.stats_path = tmp_path / f"{name}-sitl.json"
        self.port, gcs_port = free_udp_port(), free_udp_port()
        self.gcs = Client(gcs_port, source_component=190)
        args = [*sitl_links(self.port, 0, gcs_port), "--stats-file", str(self.stats_path)]
        self.sitl = Sitl([*args, *sitl_args], tmp_path / f"{name}-sitl.log")
        self.stderr_path = tmp_path / f"{name}-fly.err"
        self.proc: subprocess.Popen | None = None
        try:
            self.gcs.wait("HEARTBEAT", timeout=START_TIMEOUT_S)
        except AssertionError:
            self.close()
            raise

    def start(self, *fly_args: str) -> None:
        """Start `mavquad fly` (its stderr to a file: never a pipe nobody reads)."""
        command = fly_command(self.port, *fly_args, log_dir=self.log_dir)
        with open(self.stderr_path, "w") as err:
            self.proc = spawn(command, stdout=subprocess.DEVNULL, stderr=err)

    def stderr(self) -> str:
        return self.stderr_path.read_text()

    def pump_until(self, condition: Callable[[], bool], timeout_s: float) -> None:
        """Listen on the ground-station link until condition() (AssertionError at timeout)."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            assert time.monotonic() < deadline, f"not within {timeout_s} s:\n{self.stderr()}"
            self.gcs.pump(0.05)

    def run(self, *fly_args: str) -> int:
        """Fly to the end; the exit status."""
        self.start(*fly_args)
        return self.finish()

    def finish(self) -> int:
        self.pump_until(lambda: self.proc.poll() is not None, FLIGHT_TIMEOUT_S)
        return self.proc.returncode

    def altitudes_m(self) -> list[float]:
        """Every altitude (-z, m) the vehicle reported on the ground-station link so far."""
        return [-m.z for m in self.gcs.history if m.get_type() == "LOCAL_POSITION_NED"]

    def summary(self) -> dict:
        return json.loads((self.log_dir / "summary.json").read_text())

    def vehicle(self, condition: Callable[[dict], bool] = lambda s: True, timeout_s=5.0) -> dict:
        """The SITL's state (--stats-file, rewritten every second) once condition holds."""
        return wait_stats(self.stats_path, condition, self.gcs, timeout_s)

    def close(self) -> int:
        """Stop the controller (if still running) and the SITL; the SITL's exit status."""
        if self.proc is not None and self.proc.poll() is None:
            stop(self.proc, timeout_s=5)
        code = self.sitl.stop()
        self.gcs.close()
        return code
