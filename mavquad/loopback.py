"""Running the daemons side by side on this host (the demo, the tools, the tests).

The one place that spells out how `mavquad-sitl` and `mavquad fly` are started as processes
of this interpreter and wired together over UDP on 127.0.0.1, and how they are stopped.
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


def sitl_links(offboard_port: int, source_port: int = 0, gcs: int | str | None = None) -> list[str]:
    """SITL flags: offboard link udpout to 127.0.0.1:offboard_port from source_port (0: any);
    ground-station link udpout to 127.0.0.1:gcs from any port (an int), a connection string
    (a str), or none."""
    gcs_flags = ["--gcs", "none" if gcs is None else gcs]
    if isinstance(gcs, int):
        gcs_flags = ["--gcs", f"udpout:{LOCALHOST}:{gcs}", "--gcs-source-port", "0"]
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
