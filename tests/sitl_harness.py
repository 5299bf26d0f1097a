"""Helpers for the SITL loopback tests: start `python -m sitl.cli` and talk to it with pymavlink."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 15.0  # first HEARTBEAT; imports alone take ~0.5 s on an idle machine


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sitl_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "sitl.cli", *args]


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
        """Receive for up to timeout seconds (returns after the first message)."""
        msg = self.conn.recv_match(blocking=True, timeout=max(0.0, timeout))
        while msg is not None:
            if msg.get_type() != "BAD_DATA":
                self.history.append(msg)
            msg = self.conn.recv_match(blocking=False)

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
        index = self.mark() if since is None else since
        deadline = time.monotonic() + timeout
        next_call = time.monotonic()
        while True:
            for msg in self.history[index:]:
                if msg.get_type() == msg_type and condition(msg):
                    return msg
            index = len(self.history)
            now = time.monotonic()
            if now >= deadline:
                raise AssertionError(f"no {msg_type} met the condition within {timeout} s")
            if every is not None and now >= next_call:
                every()
                next_call = now + every_s
            wait_s = min(deadline, next_call if every else deadline) - now
            self.pump(min(0.1, wait_s))

    def collect(self, duration_s: float, every: Callable[[], None] | None = None) -> list:
        """Every message received during duration_s seconds."""
        start = self.mark()
        with contextlib.suppress(AssertionError):
            self.wait("NEVER", timeout=duration_s, every=every)
        return self.history[start:]

    def command(self, command: int, *params: float, target_system: int = 1, timeout=3.0):
        """Send a COMMAND_LONG (params padded to 7) and return its COMMAND_ACK."""
        padded = [*params, *[0.0] * (7 - len(params))]
        since = self.mark()
        self.mav.command_long_send(target_system, 1, command, 0, *padded)
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout, since)

    def close(self) -> None:
        self.conn.close()


class Sitl:
    """One SITL subprocess; stop() sends SIGTERM and returns its exit code."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            sitl_command(*args),
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=self._log,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )

    def log(self) -> str:
        return self.log_path.read_text()

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        self._log.close()
        return code


def start(tmp_path: Path, *args: str, name: str = "sitl") -> tuple[Sitl, Client]:
    """A SITL whose offboard link sends to a fresh Client; waits for its first HEARTBEAT."""
    port = free_udp_port()
    client = Client(port)
    sitl = Sitl(
        [
            "--offboard",
            f"udpout:127.0.0.1:{port}",
            "--offboard-source-port",
            "0",
            "--gcs",
            "none",
            *args,
        ],
        tmp_path / f"{name}.log",
    )
    try:
        client.wait("HEARTBEAT", timeout=START_TIMEOUT_S)
    except AssertionError:
        sitl.stop()
        client.close()
        raise AssertionError(f"SITL did not start:\n{sitl.log()}") from None
    return sitl, client
