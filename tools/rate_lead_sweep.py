"""The rate lead against a vehicle's swing in hover: one vehicle file flown in hover over the
rates output with each `rate_loop_delay_s` given, beside the autopilot's own hover.

    python tools/rate_lead_sweep.py --json > runs.json    # ~8 min: PX4, px4_sih, 4 leads x 2
    python tools/rate_lead_sweep.py --markdown --from-json runs.json   # the README's table
    python tools/rate_lead_sweep.py --autopilot ardupilot --vehicle ardupilot_plus --markdown

The rates output asks for the rates its plan predicts one period ahead, led by the vehicle's
rate loop delay less one period (`rate_loop_delay_s`), or by the motor lag where the file has
none ("none").  Per flight (`--trajectory hover`, --duration s, the autopilot's SITL from
../shared booted by tests/autopilots.py on an instance of its own, real time): from SETTLE_S
into the hover on, the standard deviation of roll and pitch (deg), the frequency of the
larger one's biggest swing above SWING_MIN_HZ, the max tilt, and the hover's RMSE by the
vehicle's own estimate (summary.json's pattern).  The autopilot's own hover: its take-off to
a hover (`autopilots.take_off_own`), OWN_HOVER_S of its ATTITUDE, then its LAND.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the SITL harnesses the tests fly with

import autopilots  # noqa: E402
import table_output  # noqa: E402

from mavquad.analysis.flightlog import read_csv  # noqa: E402
from mavquad.core.frames import tilt_rad  # noqa: E402
from mavquad.core.vehicle import load_vehicle, vehicle_toml  # noqa: E402

FLIGHT_TIMEOUT_S = 300.0
SETTLE_S = 2.0  # of the hover, before its swing is measured
OWN_HOVER_S = 10.0
# below it the tilt follows the estimate's wander (PX4's EKF2 in SIH: 0.1-0.2 Hz measured), not
# the attitude loop's swing (1.3-1.7 Hz measured on PX4)
SWING_MIN_HZ = 0.5
# the tests' SITLs and the other tools' are on other instances and ports
KINDS = {
    "px4": autopilots.on_instance(autopilots.PX4, 6, 25660),
    "ardupilot": autopilots.on_instance(autopilots.ARDUPILOT, 7, 25670),
}
TITLES = {"ardupilot": "ArduPilot 4.6.2", "px4": "PX4 1.15 SIH"}


def swing(t: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> dict:
    """Roll and pitch's spread (deg), the larger one's strongest frequency above SWING_MIN_HZ
    (Hz), the max tilt (deg)."""
    period_s = float(np.median(np.diff(t)))
    degrees = {"roll": np.degrees(roll - roll.mean()), "pitch": np.degrees(pitch - pitch.mean())}
    larger = max(degrees.values(), key=np.std)
    spectrum = np.abs(np.fft.rfft(larger))
    frequencies = np.fft.rfftfreq(len(larger), period_s)
    fast = frequencies >= SWING_MIN_HZ
    tilt = np.degrees(tilt_rad(roll, pitch))
    return {
        "roll_std_deg": float(degrees["roll"].std()),
        "pitch_std_deg": float(degrees["pitch"].std()),
        "swing_hz": float(frequencies[fast][spectrum[fast].argmax()]),
        "max_tilt_deg": float(tilt.max()),
    }


def lead_file(base_name: str, delay_s: float | None, out: Path) -> Path:
    """base_name's vehicle file with rate_loop_delay_s = delay_s (None: without one)."""
    base = load_vehicle(base_name)
    label = "none" if delay_s is None else f"{delay_s * 1e3:.0f}ms"
    vehicle = replace(base, name=f"{base.name}-lead-{label}", rate_loop_delay_s=delay_s)
    path = out / f"{vehicle.name}.toml"
    path.write_text(vehicle_toml(vehicle, [f"{base.name} with rate_loop_delay_s {label}"]))
    return path


def fly_hover(sitl, vehicle: Path, log_dir: Path, duration_s: float) -> dict:
    """One hover flight and its swing (only exit and outcome if it did not reach its hover)."""
    args = ("--trajectory", "hover", "--duration", f"{duration_s:g}")
    code, _, err = autopilots.finish(
        autopilots.fly(sitl, log_dir, *args, vehicle=str(vehicle)), FLIGHT_TIMEOUT_S
    )
    try:
        summary = json.loads((log_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return {"exit": code, "outcome": "no log", "error": err.strip().splitlines()[-1:]}
    row = {"exit": code, "outcome": summary["outcome"]}
    if code != 0 or "pattern" not in summary["phases"]:
        return row
    start_s, end_s = summary["phases"]["pattern"]
    log = read_csv(log_dir / "flight.csv")
    keep = (log["t"] >= start_s + SETTLE_S) & (log["t"] < end_s)
    row.update(swing(log["t"][keep], log["roll"][keep], log["pitch"][keep]))
    row["rmse_m"] = summary["pattern"]["rmse_m"]
    return row


def own_hover(sitl) -> dict:
    """The autopilot's own take-off and OWN_HOVER_S of its hover, then its LAND."""
    autopilots.take_off_own(sitl)
    client = autopilots.observe(sitl)
    try:
        messages = client.collect(OWN_HOVER_S)
    finally:
        client.close()
    autopilots.land_own(sitl)
    attitudes = [
        m
        for m in messages
        if m.get_type() == "ATTITUDE" and m.get_srcSystem() == sitl.kind.system_id
    ]
    t = np.array([m.time_boot_ms * 1e-3 for m in attitudes])
    roll, pitch = (np.array([getattr(m, axis) for m in attitudes]) for axis in ("roll", "pitch"))
    return swing(t, roll, pitch)


def run(name: str, vehicle: str, delays: list[float | None], reps: int, duration_s: float, out):
    kind = KINDS[name]
    if kind.folder() is None:
        return {"autopilot": name, "skipped": kind.skip_reason()}
    files = {delay: lead_file(vehicle, delay, out) for delay in delays}
    sitl = autopilots.AutopilotSitl(kind)
    flights: dict[str, list[dict]] = {}
    try:
        for rep in range(reps):
            for delay, path in files.items():
                log_dir = out / f"{path.stem}-{rep}"
                flights.setdefault(_label(delay), []).append(
                    fly_hover(sitl, path, log_dir, duration_s)
                )
        own = own_hover(sitl)
    finally:
        sitl.stop()
    return {
        "autopilot": name,
        "vehicle": vehicle,
        "duration_s": duration_s,
        "own": own,
        "flights": flights,
    }


def _label(delay_s: float | None) -> str:
    return "none" if delay_s is None else f"{delay_s:g}"


def markdown(result: dict) -> str:
    title = TITLES[result["autopilot"]]
    if "skipped" in result:
        return f"{title}: skipped: {result['skipped']}"
    lines = [
        "| flown by | rate_loop_delay_s | roll / pitch std, deg | strongest swing above "
        f"{SWING_MIN_HZ:g} Hz "
        "| max tilt "
        "| hover RMSE |",
        "|---|---|---|---|---|---|",
    ]
    for label, rows in result["flights"].items():
        flown = [r for r in rows if "rmse_m" in r]
        cells = [
            " ; ".join(f"{r['roll_std_deg']:.1f} / {r['pitch_std_deg']:.1f}" for r in flown),
            " ; ".join(f"{r['swing_hz']:.1f} Hz" for r in flown),
            " ; ".join(f"{r['max_tilt_deg']:.0f} deg" for r in flown),
            " ; ".join(f"{r['rmse_m'] * 1e3:.0f} mm" for r in flown),
        ]
        failed = [f"exit {r['exit']}, {r['outcome']}" for r in rows if "rmse_m" not in r]
        if failed:
            cells[0] = " ; ".join(filter(None, [cells[0], *failed]))
        lines.append(f"| mavquad, {result['vehicle']} | {label} | " + " | ".join(cells) + " |")
    own = result["own"]
    lines.append(
        f"| {title} itself | | {own['roll_std_deg']:.1f} / {own['pitch_std_deg']:.1f} | "
        f"{own['swing_hz']:.1f} Hz | {own['max_tilt_deg']:.0f} deg | |"
    )
    return "\n".join(lines)


def _delay(text: str) -> float | None:
    return None if text == "none" else float(text)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    table_output.add_flags(parser)
    parser.add_argument("--autopilot", choices=sorted(KINDS), default="px4")
    parser.add_argument("--vehicle", default="px4_sih", help="the vehicle file to vary")
    parser.add_argument(
        "--delays", default="none,0.06,0.095,0.13", help="rate_loop_delay_s values, s, or none"
    )
    parser.add_argument("--reps", type=int, default=2, help="flights of each")
    parser.add_argument("--duration", type=float, default=20.0, help="of each hover, s")
    parser.add_argument("--out", help="keep the flights' logs here (default: a temporary folder)")
    args = parser.parse_args()

    def fly() -> dict:
        out = Path(args.out or tempfile.mkdtemp(prefix="mavquad-rate-lead-"))
        out.mkdir(parents=True, exist_ok=True)
        delays = [_delay(text) for text in args.delays.split(",")]
        return run(args.autopilot, args.vehicle, delays, args.reps, args.duration, out)

    table_output.emit(args, fly, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
