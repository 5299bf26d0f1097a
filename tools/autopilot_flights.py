"""mavquad against real autopilots, beside their own position controllers, by estimate and truth.

    python tools/autopilot_flights.py --json     # ~10 min: both SITLs, MPC / LQR x rates /
                                                 # attitude, and their own controllers
    python tools/autopilot_flights.py --autopilots ardupilot --controllers mpc --outputs rates
    python tools/autopilot_flights.py --markdown --from-json run.json  # the README's tables

For each autopilot SITL (../shared or $MAVQUAD_ARDUPILOT_DIR / $MAVQUAD_PX4_DIR, booted once by
tests/autopilots.py): `mavquad fly --trajectory demo` (take-off, the paper's step, a helix r = 1
m, T = 8 s, the autopilot's LAND) with each controller over each output, and the autopilot's own
position controller flying the same references (SET_POSITION_TARGET_LOCAL_NED with position,
velocity and acceleration, in GUIDED / OFFBOARD). Each flight is measured by the vehicle's
estimate (what the controller saw) and by the simulator's ground truth (ArduPilot SIM_STATE, PX4
HIL_STATE_QUATERNION, streamed into the same log): step rise / settle / overshoot per axis and
the helix RMSE after its first period.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the SITL harness the tests boot them with

import autopilots  # noqa: E402

from mavquad.analysis.metrics import flight_metrics  # noqa: E402
from mavquad.control.config import ControllerConfig  # noqa: E402
from mavquad.core.vehicle import load_vehicle  # noqa: E402
from mavquad.planning.missions import pattern_segments  # noqa: E402
from mavquad.planning.trajectories import mission  # noqa: E402

FLIGHT_TIMEOUT_S = 300.0
EARTH_RADIUS_M = 6378137.0
TRUTH = {"ardupilot": "SIM_STATE", "px4": "HIL_STATE_QUATERNION"}
ESTIMATE = {"ardupilot": "LOCAL_POSITION_NED", "px4": "ODOMETRY"}
TRUTH_HZ = 50.0
OWN_SETPOINT_HZ = 50.0
OWN_MODES = {"ardupilot": (4, 0), "px4": (6, 0)}  # GUIDED, OFFBOARD
LAND_MODES = {"ardupilot": (9, 0), "px4": (4, 6)}  # LAND, AUTO.LAND
TAKEOFF_ALTITUDE_M = 1.0
# position, velocity and acceleration used; yaw used, yaw rate ignored
OWN_TYPE_MASK = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
# the tests' SITLs on other instances and ports, so that this can run beside them
KINDS = {
    "ardupilot": autopilots.on_instance(autopilots.ARDUPILOT, 4, 25410),
    "px4": autopilots.on_instance(autopilots.PX4, 3, 25420),
}


def demo_mission(kind, home_ned, yaw_rad: float):
    """The demo mission `mavquad fly` flies from home (the same segments and spans)."""
    vehicle = load_vehicle(kind.vehicle)
    pattern = pattern_segments("demo", vehicle, ControllerConfig().plan_limits)
    return mission(pattern, home_ned, yaw_rad, TAKEOFF_ALTITUDE_M)


def message_id(name: str) -> int:
    return getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")


def truth_ned(msg, origin) -> np.ndarray:
    """A truth message's position in metres north, east, down of origin (lat, lon deg, alt m)."""
    if msg.get_type() == "SIM_STATE":
        lat, lon, alt = msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt
    else:
        lat, lon, alt = msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3
    if origin is None:
        return np.array([lat, lon, alt])
    lat0, lon0, alt0 = origin
    return np.array(
        [
            math.radians(lat - lat0) * EARTH_RADIUS_M,
            math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0)),
            alt0 - alt,
        ]
    )


def request_truth(sitl) -> None:
    """Ask the SITL (nothing else talking to it) to stream its ground truth; it keeps on."""
    client = autopilots.observe(sitl)
    try:
        client.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout=30.0)
        truth_id = message_id(TRUTH[sitl.kind.name])
        for _ in range(10):  # ArduPilot answers from ~3.5 s after its start
            ack = client.command(
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                truth_id,
                1e6 / TRUTH_HZ,
                target_system=sitl.kind.system_id,
            )
            if ack.result == mavlink2.MAV_RESULT_ACCEPTED:
                return
            time.sleep(1.0)
        raise RuntimeError(f"{TRUTH[sitl.kind.name]} not streamed: {ack}")
    finally:
        client.close()


def read_tlog(path: Path, kind) -> dict:
    """Receive time (s, this host's clock) and NED position of each estimate and truth message."""
    log = mavutil.mavlink_connection(str(path))
    rows = {"estimate": [], "truth": []}
    while (msg := log.recv_match(type=[ESTIMATE[kind.name], TRUTH[kind.name]])) is not None:
        if msg.get_srcSystem() != kind.system_id:
            continue
        if msg.get_type() == TRUTH[kind.name]:
            rows["truth"].append((msg._timestamp, msg))
        else:
            rows["estimate"].append((msg._timestamp, np.array([msg.x, msg.y, msg.z])))
    log.close()
    return rows


def truth_track(truth_rows, home_truth) -> tuple[np.ndarray, np.ndarray]:
    """(times, positions NED of home) of the truth messages."""
    times = np.array([t for t, _ in truth_rows])
    return times, np.array([truth_ned(msg, home_truth) for _, msg in truth_rows])


def csv_clock_offset_s(csv: np.ndarray, estimates) -> float:
    """This host's time of flight.csv's t = 0: its rows carry the very positions the tlog has."""
    offsets = []
    positions = np.array([p for _, p in estimates])
    times = np.array([t for t, _ in estimates])
    for row in csv[:: max(1, len(csv) // 50)]:
        here = np.array([row["x"], row["y"], row["z"]])
        distance = np.abs(positions - here).max(axis=1)
        best = int(np.argmin(distance))
        if distance[best] < 1e-5:
            offsets.append(times[best] - row["t"])
    if not offsets:
        raise RuntimeError("flight.csv and flight.tlog share no sample: cannot align them")
    return float(np.median(offsets))


def measure(log: dict, spans: dict) -> dict:
    """Step response per axis over the step span, helix RMSE after its first period."""
    step_start, step_end = spans["step"]
    helix_start, helix_end = spans["helix"]
    t = log["t"]

    def part(start, end):
        keep = (t >= start) & (t < end)
        return {name: values[keep] for name, values in log.items()}

    step = flight_metrics(part(step_start, step_end), step_axes=("x", "y", "z"))["step"]
    helix = flight_metrics(part(helix_start + 0.5 * (helix_end - helix_start), helix_end))
    return {"step": step, "helix_rmse_m": helix["rmse_m"]}


def log_of(t, positions, refs) -> dict:
    return {
        "t": t,
        **{axis: positions[:, i] for i, axis in enumerate("xyz")},
        **{f"{axis}_ref": refs[:, i] for i, axis in enumerate("xyz")},
    }


def fly_mavquad(sitl, controller: str, output: str, folder: Path) -> dict:
    """`mavquad fly --trajectory demo` with controller and output; its step and helix, by
    estimate and truth."""
    kind = sitl.kind
    proc = autopilots.fly(
        sitl, folder, "--trajectory", "demo", "--controller", controller, "--output", output
    )
    code, out, err = autopilots.finish(proc, FLIGHT_TIMEOUT_S)
    if code != 0:
        errors = [line for line in err.splitlines() if "error:" in line]
        return {"exit": code, "error": errors or err.strip().splitlines()[-1:]}
    return measure_mavquad(kind, folder)


def measure_mavquad(kind, folder: Path) -> dict:
    """A `mavquad fly` demo flight's step and helix from its logs, by estimate and truth."""
    csv = np.genfromtxt(folder / "flight.csv", delimiter=",", names=True)
    summary = json.loads((folder / "summary.json").read_text())
    home = np.array([csv["x_ref"][0], csv["y_ref"][0], csv["z_ref"][0]])
    plan = demo_mission(kind, home, float(csv["yaw_ref"][0]))
    spans = {name: plan.span_s(name) for name in ("step", "helix")}
    refs = np.column_stack([csv["x_ref"], csv["y_ref"], csv["z_ref"]])
    estimate = log_of(csv["t"], np.column_stack([csv["x"], csv["y"], csv["z"]]), refs)
    rows = read_tlog(folder / "flight.tlog", kind)
    offset_s = csv_clock_offset_s(csv, rows["estimate"])
    truth_t, truth_pos = truth_track(rows["truth"], truth_at(rows["truth"], offset_s))
    flight_t = truth_t - offset_s
    inside = (flight_t >= csv["t"][0]) & (flight_t <= csv["t"][-1])
    truth_refs = np.column_stack([np.interp(flight_t[inside], csv["t"], r) for r in refs.T])
    truth = log_of(flight_t[inside], truth_pos[inside], truth_refs - home)
    return {
        "output": summary["output"],
        "rate_hz": summary["rate_hz"],
        "missed_deadlines": summary["missed_deadlines"],
        "estimate": measure(estimate, spans),
        "truth": measure(truth, spans),
    }


def truth_at(truth_rows, time_s: float):
    """The truth's (lat, lon, alt) at this host's time_s: the origin truth is measured from."""
    times = np.array([t for t, _ in truth_rows])
    return truth_ned(truth_rows[int(np.argmin(np.abs(times - time_s)))][1], None)


class OwnFlight:
    """The autopilot's own position controller flying the demo mission's references."""

    def __init__(self, sitl):
        self.sitl, self.kind = sitl, sitl.kind
        self.client = autopilots.observe(sitl)
        self.conn = self.client.conn
        self.estimates, self.truths, self.sent = [], [], []
        self.heartbeat = None
        self.prearm = False

    def pump(self) -> None:
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            if msg.get_srcSystem() != self.kind.system_id or msg.get_srcComponent() != 1:
                continue
            kind, now = msg.get_type(), time.monotonic()
            if kind == "HEARTBEAT":
                self.heartbeat = msg
            elif kind == "SYS_STATUS":
                self.prearm = bool(
                    msg.onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_PREARM_CHECK
                )
            elif kind == "LOCAL_POSITION_NED":
                self.estimates.append((now, np.array([msg.x, msg.y, msg.z]), msg.time_boot_ms))
            elif kind == TRUTH[self.kind.name]:
                self.truths.append((now, msg))

    def command(self, command: int, *params) -> int:
        """COMMAND_LONG, sent up to three times; its result (-1: never answered)."""
        padded = [*map(float, params), *[0.0] * (7 - len(params))]
        for _ in range(3):
            self.conn.mav.command_long_send(self.kind.system_id, 1, command, 0, *padded)
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                msg = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
                if msg is not None and msg.command == command:
                    return msg.result
        return -1

    def setpoint(self, sample, index: int, plan_t: float) -> None:
        pos, vel, acc = sample.pos[index], sample.vel[index], sample.acc[index]
        self.conn.mav.set_position_target_local_ned_send(
            0,
            self.kind.system_id,
            1,
            mavlink2.MAV_FRAME_LOCAL_NED,
            OWN_TYPE_MASK,
            *pos,
            *vel,
            *acc,
            float(sample.yaw[index]),
            0.0,
        )
        self.sent.append((time.monotonic(), plan_t, pos.copy()))

    def wait(self, condition, timeout_s: float, what: str, every=None) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                raise RuntimeError(f"own controller: timed out waiting for {what}")
            if every is not None:
                every()
            time.sleep(1.0 / OWN_SETPOINT_HZ)
            self.pump()

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and bool(self.heartbeat.base_mode & _ARMED)

    def fly(self) -> dict:
        kind = self.kind
        # udpin: nothing can be sent before the vehicle's first packet tells where it is
        self.wait(lambda: self.heartbeat is not None, 10.0, "a heartbeat")
        for message, hz in (("LOCAL_POSITION_NED", 50.0), ("SYS_STATUS", 5.0)):
            self.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, message_id(message), 1e6 / hz)
        self.wait(lambda: self.estimates and self.heartbeat, 60.0, "position")
        home = self.estimates[-1][1].copy()
        plan = demo_mission(kind, home, self._yaw())
        track = plan.sample(np.arange(0.0, plan.duration_s, 1.0 / OWN_SETPOINT_HZ))
        hold = lambda: self.setpoint(track, 0, 0.0)  # noqa: E731 - the first sample, at home
        self.wait(lambda: self.prearm, 120.0, "pre-arm readiness", every=hold)
        if kind.name == "px4":  # OFFBOARD wants setpoints for a while first
            streamed = time.monotonic() + 1.0
            self.wait(lambda: time.monotonic() > streamed, 2.0, "setpoints", every=hold)
        mode = self.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, *OWN_MODES[kind.name])
        armed = self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if mode != 0 or armed != 0:
            raise RuntimeError(f"own controller: mode {mode}, arm {armed}")
        first = 0
        if kind.name == "ardupilot":  # GUIDED flies position targets only once it took off
            self.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, TAKEOFF_ALTITUDE_M)
            self.wait(
                lambda: self.estimates[-1][1][2] < home[2] - 0.95 * TAKEOFF_ALTITUDE_M,
                30.0,
                "take-off",
            )
            first = round(plan.span_s("takeoff")[1] * OWN_SETPOINT_HZ)
        landing = round(plan.span_s("landing")[0] * OWN_SETPOINT_HZ)
        start = time.monotonic() - first / OWN_SETPOINT_HZ
        for index in range(first, landing):
            due = start + index / OWN_SETPOINT_HZ
            time.sleep(max(0.0, due - time.monotonic()))
            self.setpoint(track, index, index / OWN_SETPOINT_HZ)
            self.pump()
        self.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, *LAND_MODES[kind.name])
        self.wait(lambda: not self.armed, 60.0, "the landing's disarm")
        return self._measure(plan, start, home)

    def _yaw(self) -> float:
        """The vehicle's heading now: the plan's, as `mavquad fly` takes it at take-off."""
        self.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, message_id("ATTITUDE"), 1e5)
        msg = self.conn.recv_match(type="ATTITUDE", blocking=True, timeout=5.0)
        return float(msg.yaw)

    def _measure(self, plan, start: float, home) -> dict:
        spans = {name: plan.span_s(name) for name in ("step", "helix")}
        sent_t = np.array([t - start for t, _, _ in self.sent])
        refs = np.array([p for _, _, p in self.sent])
        keep = sent_t >= 0

        def log_for(times, positions):
            inside = (times >= sent_t[keep][0]) & (times <= sent_t[keep][-1])
            ref = np.column_stack([np.interp(times[inside], sent_t[keep], r) for r in refs[keep].T])
            return log_of(times[inside], positions[inside], ref)

        est_t = np.array([t - start for t, _, _ in self.estimates])
        est_pos = np.array([p for _, p, _ in self.estimates])
        truth_times = np.array([t for t, _ in self.truths])
        origin = truth_ned(self.truths[int(np.argmin(np.abs(truth_times - start)))][1], None)
        truth_t, truth_pos = truth_track(self.truths, origin)
        # truth relative to where it was at the plan's start; the plan relative to home
        est_at_start = est_pos[int(np.argmin(np.abs(est_t)))]
        return {
            "estimate": measure(log_for(est_t, est_pos), spans),
            "truth": measure(log_for(truth_t - start, truth_pos + est_at_start), spans),
        }

    def close(self) -> None:
        self.client.close()


def run(names, controllers, outputs, out: Path) -> dict:
    results = {}
    for name in names:
        kind = KINDS[name]
        if kind.folder() is None:
            results[name] = {"skipped": kind.skip_reason()}
            continue
        sitl = autopilots.AutopilotSitl(kind)
        try:
            request_truth(sitl)
            results[name] = {}
            for controller in controllers:
                for output in outputs:
                    folder = out / f"{name}-{controller}-{output}"
                    folder.mkdir(parents=True, exist_ok=True)
                    flight = fly_mavquad(sitl, controller, output, folder)
                    results[name][f"{controller} {output}"] = flight
            own = OwnFlight(sitl)
            try:
                results[name]["own"] = own.fly()
            except RuntimeError as exc:
                results[name]["own"] = {"error": str(exc)}
            finally:
                own.close()
        finally:
            sitl.stop()
    return results


def table(results: dict) -> str:
    lines = [
        f"{'autopilot':10} {'flown by':13} {'by':9} {'helix RMSE':>10}  "
        "step overshoot % / settle s (x, y, z)"
    ]
    for name, flights in results.items():
        for who, flight in flights.items():
            if not isinstance(flight, dict) or "estimate" not in flight:
                lines.append(f"{name:10} {who:13} {flight}")
                continue
            for by in ("estimate", "truth"):
                m = flight[by]
                steps = ", ".join(
                    f"{_num(m['step'][a]['overshoot_pct'], 1)} / "
                    f"{_num(m['step'][a]['settle_s'], 2)}"
                    for a in "xyz"
                )
                rmse = _num(m["helix_rmse_m"] and m["helix_rmse_m"] * 100, 1)
                lines.append(f"{name:10} {who:13} {by:9} {rmse + ' cm':>10}  {steps}")
    return "\n".join(lines)


OWN_CONTROLLER = {"ardupilot": "ArduPilot's own (GUIDED)", "px4": "PX4's own (OFFBOARD position)"}
TITLES = {"ardupilot": "ArduPilot SITL", "px4": "PX4 SITL (SIH)"}


def markdown(results: dict) -> str:
    """The README's tables: one per autopilot, a row per flight ("—": not settled)."""
    tables = []
    for name, flights in results.items():
        lines = [
            f"| {TITLES[name]} | helix RMSE, estimate / truth | step overshoot x, y: estimate / "
            "truth | step settle x / y (estimate) |",
            "|---|---|---|---|",
        ]
        for who, flight in flights.items():
            controller, _, output = who.partition(" ")
            label = (
                OWN_CONTROLLER[name] if who == "own" else f"mavquad {controller.upper()}, {output}"
            )
            if "estimate" not in flight:
                reason = "; ".join(flight.get("error", [])) or flight
                lines.append(
                    f"| {label} | not flown to the end (exit {flight.get('exit')}): {reason} | | |"
                )
                continue
            est, truth = flight["estimate"], flight["truth"]

            def overshoot(m):
                return ", ".join(_num(m["step"][a]["overshoot_pct"], 1, "—") for a in "xy")

            helix = " / ".join(
                _num(m["helix_rmse_m"] and m["helix_rmse_m"] * 100, 1) for m in (est, truth)
            )
            settle = " / ".join(_num(est["step"][a]["settle_s"], 2, "—") for a in "xy")
            lines.append(
                f"| {label} | {helix} cm | {overshoot(est)} / {overshoot(truth)} % | {settle} s |"
            )
        tables.append("\n".join(lines))
    return "\n\n".join(tables)


def _num(value, digits: int, missing: str = "n/a") -> str:
    return missing if value is None else f"{value:.{digits}f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--markdown", action="store_true", help="print the README's tables")
    parser.add_argument(
        "--from-json", metavar="FILE", help="format a saved --json run instead of flying"
    )
    parser.add_argument("--autopilots", default="ardupilot,px4")
    parser.add_argument("--controllers", default="mpc,lqr")
    parser.add_argument("--outputs", default="rates,attitude", help="setpoint messages to fly")
    parser.add_argument("--out", help="keep the flights' logs here (default: a temporary folder)")
    args = parser.parse_args()
    names = args.autopilots.split(",")
    if unknown := set(names) - set(KINDS):
        parser.error(f"unknown autopilot(s) {', '.join(sorted(unknown))}: ardupilot, px4")
    controllers = args.controllers.split(",")
    if unknown := set(controllers) - {"mpc", "lqr"}:
        parser.error(f"unknown controller(s) {', '.join(sorted(unknown))}: mpc, lqr")
    outputs = args.outputs.split(",")
    if unknown := set(outputs) - {"rates", "attitude"}:
        parser.error(f"unknown output(s) {', '.join(sorted(unknown))}: rates, attitude")
    if args.from_json:
        results = json.loads(Path(args.from_json).read_text())
    else:
        with tempfile.TemporaryDirectory(prefix="autopilot-flights-") as scratch:
            results = run(names, controllers, outputs, Path(args.out or scratch))
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(markdown(results) if args.markdown else table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
