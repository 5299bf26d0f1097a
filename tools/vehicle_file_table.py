"""Start state x vehicle file x autopilot: how `mavquad fly` copes with a vehicle file that is
wrong and with a vehicle that already flies (issue 14's table).

    python tools/vehicle_file_table.py --json > runs.json   # ~12 min: 3 autopilots x 3 files
                                                            # x 2 start states, one flight each
    python tools/vehicle_file_table.py --markdown --from-json runs.json   # the README's table
    python tools/vehicle_file_table.py --autopilots sitl --markdown       # one autopilot only

Autopilots: ArduCopter 4.6.2 SITL and PX4 1.15 SIH (../shared or $MAVQUAD_ARDUPILOT_DIR /
$MAVQUAD_PX4_DIR, booted by tests/autopilots.py on instances of their own), in real time; and
`mavquad-sitl --profile px4` on px4_sih's plant, in lockstep.  Vehicle files: the matched one
(ardupilot_plus, px4_sih, px4_sih), `default`, and the file `mavquad identify` writes from the
default file's flight from the ground.  Start states: on the ground (`--trajectory demo`:
take-off, settle, the paper's step, the helix, landing) and hovering after the autopilot's own
take-off (GUIDED + NAV_TAKEOFF to 3 m, AUTO.TAKEOFF to 2.5 m, NAV_TAKEOFF to 2.5 m), taken
over (`--trajectory helix`, its hold, 16 s of helix, landing).  Per flight: exit status and
outcome, the hover thrust learned (`summary.json` hover_thrust_scale), the altitude lost in the
take-over (the autopilot's LOCAL_POSITION_NED in flight.tlog, from our first setpoint to the
end of the take-over hold), the helix RMSE over its second period (8 s) by the vehicle's own
estimate, and the guard's trip if any.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the SITL harnesses the tests fly with

import autopilots  # noqa: E402
import table_output  # noqa: E402
from sitl_harness import Watched  # noqa: E402

from mavquad.analysis.flightlog import read_csv  # noqa: E402
from mavquad.analysis.metrics import flight_metrics  # noqa: E402
from mavquad.offboard.flight import PRESTREAM_S, TAKEOVER_S  # noqa: E402
from mavquad.planning.trajectories import HELIX_PERIOD_S  # noqa: E402

FLIGHT_TIMEOUT_S = 300.0
STEP_S = 5.0  # the demo's step, before its helix (`mavquad.planning.missions`)
VEHICLES = ROOT / "mavquad" / "core" / "vehicles"
# the tests' SITLs on other instances and ports, so that this can run beside them
KINDS = {
    "ardupilot": autopilots.on_instance(autopilots.ARDUPILOT, 6, 25610),
    "px4": autopilots.on_instance(autopilots.PX4, 4, 25630),
}
SITL_MATCHED = VEHICLES / "px4_sih.toml"
SITL_ARGS = ("--profile", "px4", "--vehicle", str(SITL_MATCHED), "--lockstep")
TITLES = {
    "ardupilot": "ArduPilot 4.6.2",
    "px4": "PX4 1.15 SIH",
    "sitl": "mavquad-sitl px4 (px4_sih plant, lockstep)",
}
STARTS = {"ground": "on the ground", "hovering": "hovering (its own take-off)"}
FILES = ("matched", "default", "identified")
FLIGHTS = {
    "ground": ("--trajectory", "demo"),
    "hovering": ("--trajectory", "helix"),
}


def helix_rmse_m(log_dir: Path, start: str) -> float | None:
    """RMSE (m) of the helix's second period, by the vehicle's estimate (flight.csv)."""
    summary = json.loads((log_dir / "summary.json").read_text())
    if "pattern" not in summary["phases"]:
        return None  # the flight ended before its pattern began
    pattern_start_s = summary["phases"]["pattern"][0]
    helix_start_s = pattern_start_s + (STEP_S if start == "ground" else 0.0)
    span = (helix_start_s + HELIX_PERIOD_S, helix_start_s + 2 * HELIX_PERIOD_S)
    log = read_csv(log_dir / "flight.csv")
    keep = (log["t"] >= span[0]) & (log["t"] < span[1])
    if log["t"][-1] < span[1] - 0.1:
        return None  # the flight ended before the helix did
    return flight_metrics({name: values[keep] for name, values in log.items()})["rmse_m"]


def takeover_drop_m(log_dir: Path, system_id: int) -> float:
    """How far below its altitude at our first setpoint the vehicle went before the pattern
    (PRESTREAM_S of hover setpoints, the mode switch, the TAKEOVER_S hold), from flight.tlog."""
    log = mavutil.mavlink_connection(str(log_dir / "flight.tlog"))
    first_s, start_m, lowest_m = None, None, None
    while (msg := log.recv_match(type=["SET_ATTITUDE_TARGET", "LOCAL_POSITION_NED"])) is not None:
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            first_s = msg._timestamp if first_s is None else first_s
            continue
        if msg.get_srcSystem() != system_id or first_s is None:
            continue
        if msg._timestamp > first_s + PRESTREAM_S + TAKEOVER_S + 1.0:  # 1 s: the switch
            break
        start_m = -msg.z if start_m is None else start_m
        lowest_m = -msg.z if lowest_m is None else min(lowest_m, -msg.z)
    log.close()
    return max(0.0, start_m - lowest_m)


def measured(log_dir: Path, start: str, code: int, err: str, system_id: int) -> dict:
    """What one flight did, from its exit status, stderr and logs."""
    row = {"exit": code, "error": [line for line in err.splitlines() if "error:" in line]}
    if not (log_dir / "summary.json").exists():
        return row
    summary = json.loads((log_dir / "summary.json").read_text())
    row |= {
        "outcome": summary["outcome"],
        "outcome_reason": summary["outcome_reason"],
        "hover_thrust_scale": summary["hover_thrust_scale"],
        "helix_rmse_m": helix_rmse_m(log_dir, start),
        "max_tilt_deg": summary.get("pattern", {}).get("max_tilt_deg"),
    }
    if start == "hovering":
        row["drop_m"] = takeover_drop_m(log_dir, system_id)
    return row


def identify(out: Path, name: str, files: dict, rows: dict) -> bool:
    """`mavquad identify` of autopilot name's default-file flight from the ground: files gets
    the file it wrote, or rows says it refused (False)."""
    log_dir, written = out / f"{name}-default-ground", out / f"{name}-identified.toml"
    command = [sys.executable, "-m", "mavquad.cli", "identify", str(log_dir), "--out"]
    command += [str(written), "--vehicle", "default"]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        rows["identified"] = {"skipped": f"mavquad identify refused: {done.stderr.strip()}"}
        return False
    files["identified"] = written
    return True


def fly_autopilot(name: str, out: Path) -> dict:
    """Every file x start against one autopilot SITL, booted once."""
    kind = KINDS[name]
    if kind.folder() is None:
        return {"skipped": kind.skip_reason()}
    sitl = autopilots.AutopilotSitl(kind)
    files = {"matched": kind.vehicle, "default": VEHICLES / "default.toml"}
    rows: dict = {}
    try:
        for file in FILES:
            if file == "identified" and not identify(out, name, files, rows):
                continue
            rows[file] = {}
            for start, flight_args in FLIGHTS.items():
                if start == "hovering":
                    autopilots.take_off_own(sitl)
                log_dir = out / f"{name}-{file}-{start}"
                args = (*flight_args, "--vehicle", str(files[file]))
                if name == "ardupilot":
                    args += ("--set-guid-options",)
                proc = autopilots.fly(sitl, log_dir, *args)
                code, _, err = autopilots.finish(proc, FLIGHT_TIMEOUT_S)
                rows[file][start] = measured(log_dir, start, code, err, kind.system_id)
                land_if_armed(sitl)
    finally:
        sitl.stop()
    return rows


def land_if_armed(sitl) -> None:
    """After a flight that did not end disarmed: the autopilot's own LAND, for the next."""
    client = autopilots.observe(sitl)
    try:
        beat = autopilots.heartbeat(client, sitl.kind)
    finally:
        client.close()
    if beat.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED:
        autopilots.land_own(sitl)


def fly_sitl(out: Path) -> dict:
    """Every file x start against a fresh `mavquad-sitl` each (lockstep)."""
    files = {"matched": SITL_MATCHED, "default": VEHICLES / "default.toml"}
    rows: dict = {}
    for file in FILES:
        if file == "identified" and not identify(out, "sitl", files, rows):
            continue
        rows[file] = {}
        for start, flight_args in FLIGHTS.items():
            name = f"sitl-{file}-{start}"
            flight = Watched(out, SITL_ARGS, name=name)
            try:
                if start == "hovering":
                    take_off_sitl(flight)
                args = (*flight_args, "--vehicle", str(files[file]), "--lockstep")
                code = flight.run(*args)
                rows[file][start] = measured(flight.log_dir, start, code, flight.stderr(), 1)
            finally:
                flight.close()
    return rows


def take_off_sitl(flight: Watched) -> None:
    """mavquad-sitl's own take-off (arm, NAV_TAKEOFF to its 2.5 m, then its Hold)."""
    gcs = flight.gcs
    assert gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    takeoff = gcs.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, float("nan"))
    assert takeoff.result == mavlink2.MAV_RESULT_ACCEPTED
    flight.vehicle(lambda s: s["mode"] == "Hold" and s["armed"], timeout_s=30.0)


def run(names: list[str], out: Path) -> dict:
    return {name: fly_sitl(out) if name == "sitl" else fly_autopilot(name, out) for name in names}


def markdown(results: dict) -> str:
    lines = [
        "| autopilot | start | vehicle file | outcome | hover thrust learned | altitude lost "
        "in the take-over | helix RMSE (2nd period) | max tilt |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, rows in results.items():
        if "skipped" in rows:
            lines.append(f"| {TITLES[name]} | skipped: {rows['skipped']} ||||||||")
            continue
        for start in FLIGHTS:
            for file in FILES:
                row = rows.get(file, {})
                if "skipped" in row:
                    cells = [f"not flown: {row['skipped']}", "", "", "", ""]
                else:
                    cells = _cells(row[start])
                lines.append(f"| {TITLES[name]} | {STARTS[start]} | {file} | " + " | ".join(cells))
    return "\n".join(line if line.endswith("|") else line + " |" for line in lines)


def _cells(row: dict) -> list[str]:
    outcome = row.get("outcome", "no log")
    said = f"exit {row['exit']}, {outcome}"
    if outcome == "guard":
        said += f" (guard: {row['outcome_reason']})"
    elif row["exit"] != 0 and row["error"]:
        said += f": {row['error'][0].removeprefix('mavquad: error: ')}"
    scale = row.get("hover_thrust_scale")
    drop = row.get("drop_m")
    rmse = row.get("helix_rmse_m")
    tilt = row.get("max_tilt_deg")
    return [
        said,
        "n/a" if scale is None else f"{scale:.3f} x the file's",
        "" if drop is None else f"{drop * 1e3:.0f} mm",
        "n/a" if rmse is None else f"{rmse * 1e3:.0f} mm",
        "n/a" if tilt is None else f"{tilt:.0f} deg",
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    table_output.add_flags(parser)
    parser.add_argument("--autopilots", default="sitl,ardupilot,px4")
    parser.add_argument("--out", help="keep the flights' logs here (default: a temporary folder)")
    args = parser.parse_args()

    def fly() -> dict:
        out = Path(args.out or tempfile.mkdtemp(prefix="mavquad-vehicle-files-"))
        out.mkdir(parents=True, exist_ok=True)
        return run(args.autopilots.split(","), out)

    table_output.emit(args, fly, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
