"""The main job: `mavquad-sitl` and `mavquad fly` as two processes on loopback.

    python tools/demo.py [--out out/demo] [--profile generic|px4] [--lockstep] [--controller mpc]

Starts the SITL, flies take-off, the paper's step, the helix and landing with the controller
over MAVLink (UDP), prints the metrics, writes the paper-style plots beside the logs, and stops
both daemons cleanly. Ports are chosen free at run time; the SITL's ground-station link goes to
127.0.0.1:14550 as PX4's does, so QGroundControl or MAVProxy can watch the flight.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from mavquad.control.config import CONTROLLERS
from mavquad.loopback import fly_command, free_udp_port, sitl_command, sitl_links, spawn, stop
from sitl.profiles import PROFILES


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/demo", help="log folder (default: out/demo)")
    parser.add_argument("--profile", choices=tuple(PROFILES), default="generic")
    parser.add_argument("--controller", choices=CONTROLLERS, default="mpc")
    parser.add_argument(
        "--lockstep", action="store_true", help="deterministic, faster than real time"
    )
    parser.add_argument("--gcs", default="udpout:127.0.0.1:14550", help="SITL ground-station link")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    lockstep = ["--lockstep"] if args.lockstep else []
    sitl_cmd = sitl_command(*sitl_links(port, gcs=args.gcs), "--profile", args.profile, *lockstep)
    fly_cmd = fly_command(
        port,
        "--trajectory",
        "demo",
        log_dir=out,
        lockstep=args.lockstep,
        controller=args.controller,
    )
    print("$ " + " ".join(sitl_cmd), flush=True)
    with (out / "sitl.log").open("w") as sitl_log:
        sitl = spawn(sitl_cmd, stdout=sitl_log, stderr=subprocess.STDOUT)
        try:
            print("$ " + " ".join(fly_cmd), flush=True)
            flown = spawn(fly_cmd)
            flown.wait()
        finally:
            stop(sitl, timeout_s=10)
    if flown.returncode != 0:
        print(
            f"demo: mavquad fly exited with {flown.returncode}; see {out}/sitl.log", file=sys.stderr
        )
        return flown.returncode
    plots = subprocess.run(
        [sys.executable, "-m", "mavquad.cli", "plot", str(out)],
        capture_output=True,
        text=True,
        check=False,
    )
    print(plots.stdout, end="")
    metrics = json.loads((out / "metrics.json").read_text())
    print(
        f"metrics: {out}/metrics.json ({', '.join(metrics)}); SITL exited {sitl.returncode}; "
        f"SITL log {out}/sitl.log"
    )
    return 0 if sitl.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
