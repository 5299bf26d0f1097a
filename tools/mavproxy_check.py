"""MAVProxy against mavquad-sitl: does the ordinary ground station see a vehicle it can use?

    pip install -e '.[gcs]'          # MAVProxy (it pulls opencv and vtk: ~850 MB, so not a test)
    python tools/mavproxy_check.py [--profile px4] [--seconds 20] [--json]

Starts `mavquad-sitl` with its ground-station link to a free port, runs `mavproxy.py
--non-interactive` on that port (`param fetch`) for --seconds, and reports what MAVProxy said
(vehicle detected, parameters received and their values, the mode it shows) and what the SITL
accepted and refused of MAVProxy's traffic (its --stats-file). Exit 1 if MAVProxy did not
detect the vehicle or got no parameters.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from mavquad.loopback import free_udp_port, sitl_command, sitl_links, spawn, stop
from sitl.profiles import PROFILES

COMMANDS = "param fetch"  # MAVProxy saves what it received to mav.parm in its folder


def run(profile: str, seconds: float) -> dict:
    beside = Path(sys.executable).with_name("mavproxy.py")  # this environment's, first
    mavproxy = str(beside) if beside.exists() else shutil.which("mavproxy.py")
    if mavproxy is None:
        raise SystemExit("mavproxy_check: mavproxy.py not found: pip install -e '.[gcs]'")
    port = free_udp_port()
    with tempfile.TemporaryDirectory(prefix="mavquad-mavproxy-") as tmp:
        stats_file = Path(tmp) / "sitl.json"
        links = sitl_links(None, gcs=port)  # the ground-station link only
        command = sitl_command("--profile", profile, *links, "--stats-file", str(stats_file))
        sitl = spawn(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            done = subprocess.run(
                [mavproxy, f"--master=udpin:127.0.0.1:{port}", "--non-interactive"]
                + [f"--cmd={COMMANDS}", f"--state-basedir={tmp}"],
                capture_output=True,
                text=True,
                timeout=seconds,
                check=False,
                cwd=tmp,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},  # what it said before the timeout
            )
            out = done.stdout
        except subprocess.TimeoutExpired as expired:  # it runs until stopped: the usual end
            out = (expired.stdout or b"").decode(errors="replace")
        finally:
            stop(sitl)
        stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
        saved = Path(tmp) / "mav.parm"
        lines = saved.read_text().splitlines() if saved.exists() else []
        parameters = dict(line.split()[:2] for line in lines if line.strip())
    parameters = {name: float(value) for name, value in parameters.items()}
    received = re.search(r"Received (\d+) parameters", out)
    modes = re.findall(r"Mode (\S+)", out)
    return {
        "profile": profile,
        "vehicle_detected": "Detected vehicle 1:1" in out,
        "parameters_received": int(received.group(1)) if received else 0,
        "parameters": parameters,
        "modes_shown": sorted(set(modes)),
        "sitl_rejected": stats.get("rejected", {}),
        "sitl_accepted": stats.get("accepted", {}),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", choices=tuple(PROFILES), default="generic")
    parser.add_argument("--seconds", type=float, default=20.0, help="how long MAVProxy runs")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    result = run(args.profile, args.seconds)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0 if result["vehicle_detected"] and result["parameters_received"] else 1


if __name__ == "__main__":
    sys.exit(main())
