"""How an autopilot's rate loop answered the body rates `mavquad fly` sent, from a flight's tlog.

    python tools/rate_loop_response.py LOGDIR [--json]

For a flight over the rates output (SET_ATTITUDE_TARGET body rates), against the rates the
vehicle reported (ODOMETRY, else ATTITUDE), both on the tlog's own wall stamps, over the
airborne part less its first 8 s (the take-off) and its last second: the delay that
lines them up best (cross-correlation), the gain and phase at 1, 1.4 and 2 Hz (least squares on
a sine there), and what the reported pose and rates carry beyond a local quadratic over 9
samples (an upper bound on their noise).  The px4_sih vehicle file's rate_loop_delay_s and
PX4's noise levels in `mavquad/offboard/outputs.py` come from this on PX4 SIH demo flights.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from scipy.signal import savgol_filter

from mavquad.core.frames import euler_from_quaternion

SKIP_START_S, SKIP_END_S = 8.0, 1.0
AIRBORNE_THRUST = 0.3  # normalized thrust sent above this: flying
GRID_S = 0.002  # both series resampled onto this grid
MAX_DELAY_S = 0.3
FREQUENCIES_HZ = (1.0, 1.4, 2.0)
NOISE_WINDOW = 9


def read(tlog: Path) -> tuple[np.ndarray, np.ndarray]:
    """(sent: stamp, roll/pitch rate, thrust), (reported: stamp, roll/pitch rate, x, y, z, roll)."""
    log = mavutil.mavlink_connection(str(tlog))
    sent, reported = [], []
    kinds = ["SET_ATTITUDE_TARGET", "ODOMETRY", "ATTITUDE", "LOCAL_POSITION_NED"]
    position = None
    odometry = False
    while (msg := log.recv_match(type=kinds)) is not None:
        kind, stamp = msg.get_type(), msg._timestamp
        if kind == "SET_ATTITUDE_TARGET":
            sent.append((stamp, msg.body_roll_rate, msg.body_pitch_rate, msg.thrust))
        elif kind == "ODOMETRY":
            odometry = True
            roll = euler_from_quaternion(tuple(msg.q))[0]
            reported.append((stamp, msg.rollspeed, msg.pitchspeed, msg.x, msg.y, msg.z, roll))
        elif kind == "LOCAL_POSITION_NED":
            position = (msg.x, msg.y, msg.z)
        elif not odometry and position is not None:  # ATTITUDE, paired with the last position
            reported.append((stamp, msg.rollspeed, msg.pitchspeed, *position, msg.roll))
    if not sent or not reported:
        raise SystemExit(f"{tlog}: no SET_ATTITUDE_TARGET or no reported rates: not a rates flight")
    return np.array(sent), np.array(reported)


def response(sent: np.ndarray, reported: np.ndarray) -> dict:
    """The delay, gains and phases (roll and pitch) and the noise bounds, over the window."""
    flying = sent[sent[:, 3] > AIRBORNE_THRUST, 0]
    start_s, end_s = flying[0] + SKIP_START_S, flying[-1] - SKIP_END_S
    if end_s - start_s < 5.0:
        raise SystemExit("less than 5 s of flight between the take-off and the landing")
    grid = np.arange(start_s, end_s, GRID_S)
    out: dict = {"span_s": round(end_s - start_s, 1)}
    for column, axis in ((1, "roll"), (2, "pitch")):
        asked = np.interp(grid, sent[:, 0], sent[:, column])
        flown = np.interp(grid, reported[:, 0], reported[:, column])
        shifts = range(int(MAX_DELAY_S / GRID_S))
        scores = [np.corrcoef(asked[: len(grid) - k], flown[k:])[0, 1] for k in shifts]
        best = int(np.argmax(scores))
        at = {}
        for f_hz in FREQUENCIES_HZ:
            w = 2 * np.pi * f_hz
            basis = np.column_stack([np.sin(w * grid), np.cos(w * grid), np.ones_like(grid)])
            (a, b, _), (c, d, _) = (
                np.linalg.lstsq(basis, y, rcond=None)[0] for y in (asked, flown)
            )
            ratio = complex(c, d) / complex(a, b)
            at[f"{f_hz:g} Hz"] = {
                "asked_radps": round(abs(complex(a, b)), 3),
                "gain": round(abs(ratio), 3),
                "phase_deg": round(float(np.degrees(np.angle(ratio))), 1),
            }
        out[axis] = {
            "delay_ms": round(best * GRID_S * 1e3),
            "correlation": round(float(scores[best]), 3),
            "at": at,
        }
    inside = (reported[:, 0] > start_s) & (reported[:, 0] < end_s)
    noise = {}
    for column, name in ((3, "x_m"), (4, "y_m"), (5, "z_m"), (6, "roll_rad"), (1, "p_radps")):
        values = reported[inside, column]
        noise[name] = float(np.std(values - savgol_filter(values, NOISE_WINDOW, 2)))
    out["noise_bound"] = {k: float(f"{v:.2g}") for k, v in noise.items()}
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log_dir", type=Path, help="a `mavquad fly --log` folder")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    tlog = args.log_dir / "flight.tlog"
    if not tlog.is_file():
        print(f"error: no {tlog}", file=sys.stderr)
        return 2
    found = response(*read(tlog))
    if args.json:
        print(json.dumps(found))
        return 0
    for axis in ("roll", "pitch"):
        f = found[axis]
        phases = ", ".join(
            f"{k}: gain {v['gain']:.2f}, {v['phase_deg']:.0f} deg" for k, v in f["at"].items()
        )
        print(f"{axis}: reported {f['delay_ms']} ms after sent (r {f['correlation']}); {phases}")
    print("noise at most: " + ", ".join(f"{k} {v:g}" for k, v in found["noise_bound"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
