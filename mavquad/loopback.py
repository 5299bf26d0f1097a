"""Running the daemons side by side on this host (the demo, the tools, the tests).

The one place that spells out how `mavquad-sitl`, `mavquad fly`, the impairment relay
(`sitl.relay`) and tools/flood.py are started as processes of this interpreter and wired
together over UDP on 127.0.0.1, and how they are stopped.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
ROOT = Path(__file__).resolve().parents[1]  # the checkout, with tools/ and tests/
LOCALHOST = "127.0.0.1"


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCALHOST, 0))
        return s.getsockname()[1]


def sitl_command(*args: str) -> list[str]:
    """`mavquad-sitl args` as a command line of this interpreter."""
    return [sys.executable, "-m", "sitl.cli", *args]


def sitl_links(
    offboard_port: int | None, source_port: int = 0, gcs: int | str | None = None
) -> list[str]:
    """SITL flags: offboard link udpout to 127.0.0.1:offboard_port from source_port (0: any),
    or none (None); ground-station link udpout to 127.0.0.1:gcs from any port (an int), a
    connection string (a str), or none."""
    gcs_flags = ["--gcs", "none" if gcs is None else gcs]
    if isinstance(gcs, int):
        gcs_flags = ["--gcs", f"udpout:{LOCALHOST}:{gcs}", "--gcs-source-port", "0"]
    if offboard_port is None:
        return ["--offboard", "none", *gcs_flags]
    offboard = ["--offboard", f"udpout:{LOCALHOST}:{offboard_port}"]
    return [*offboard, "--offboard-source-port", str(source_port), *gcs_flags]


def fly_command(
    port: int,
    *args: str,
    log_dir: str | Path | None = None,
    lockstep: bool = False,
    controller: str = "mpc",
    kind: str = "udpin",
) -> list[str]:
    """`mavquad fly` connected to 127.0.0.1:port (a udpin: where the SITL's udpout sends)."""
    command = [
        sys.executable,
        "-m",
        "mavquad.cli",
        "fly",
        "--connect",
        f"{kind}:{LOCALHOST}:{port}",
    ]
    command += ["--controller", controller]
    if log_dir is not None:
        command += ["--log", str(log_dir)]
    if lockstep:
        command.append("--lockstep")
    return [*command, *args]


def relay_command(listen_port: int, forward_port: int, *impairment: str) -> list[str]:
    """`python -m sitl.relay` between the SITL (which sends to 127.0.0.1:listen_port) and the
    controller (listening on 127.0.0.1:forward_port), impairing as its flags say."""
    listen, forward = f"{LOCALHOST}:{listen_port}", f"{LOCALHOST}:{forward_port}"
    return [
        sys.executable,
        "-m",
        "sitl.relay",
        "--listen",
        listen,
        "--forward",
        forward,
        *impairment,
    ]


def start_relay(listen_port: int, forward_port: int, *impairment: str) -> subprocess.Popen:
    """The relay of relay_command, once it listens (its first stdout line; it prints nothing
    more until SIGTERM, so the pipe cannot fill); RuntimeError with its error if it exits."""
    command = relay_command(listen_port, forward_port, *impairment)
    relay = spawn(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if "listening" not in relay.stdout.readline():  # blocks until it prints or dies (EOF)
        stop(relay)
        raise RuntimeError(f"sitl.relay did not start: {relay.stderr.read().strip()}")
    return relay


def flood_command(port: int, *args: str) -> list[str]:
    """tools/flood.py sending its junk at 127.0.0.1:port (the SITL's own offboard socket)."""
    return [sys.executable, str(ROOT / "tools" / "flood.py"), f"{LOCALHOST}:{port}", *args]


def spawn(command: list[str], **popen) -> subprocess.Popen:
    """Start a daemon, its output unbuffered so that its log shows what it did until it died."""
    return subprocess.Popen(command, env={**os.environ, "PYTHONUNBUFFERED": "1"}, **popen)


def stop(process: subprocess.Popen, timeout_s: float = 15.0, sig: int = signal.SIGTERM) -> int:
    """Send sig (SIGTERM: a daemon's clean stop), then SIGKILL after timeout_s; the exit status."""
    if process.poll() is None:
        process.send_signal(sig)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


def cpu_s(pid: int) -> float | None:
    """User + system CPU time of a live process (s, from /proc), None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) * CLOCK_TICK_S
