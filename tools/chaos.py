"""Hostile and broken links, measured: the SITL and the controller as real processes on loopback.

    python tools/chaos.py --json > run.json    # about three minutes; prints one JSON object
    python tools/chaos.py --markdown --from-json run.json   # the README's table

Scenarios, each a real-time helix flight (`mavquad fly --trajectory helix`, generic profile):
- clean: the baseline RMSE;
- flood: tools/flood.py sends 11 000 junk datagrams per second at the SITL's offboard port for
  the whole flight: datagrams sent and rejected per kind, RMSE, and whether a daemon died;
- loss_delay: sitl.relay between them, 20 % loss and 20 ms one-way delay each way;
- blackout: sitl.relay drops everything for 2 s in flight: the SITL's failsafe reaction time
  (from the blackout's start to its HOLD heartbeat) and whether the controller takes back over.
  Its RMSE is over the pattern's ticks with telemetry only, and says how long it leaves out:
  while blind the controller sees nothing and the SITL holds on its own;
- kill9: `kill -9` of the controller while it flies: how many seconds of tlog and CSV were lost
  (the last record on disk against the moment of the kill), and the SITL's hold-then-land.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import table_output
from pymavlink import mavutil

from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.metrics import flight_metrics
from mavquad.loopback import (
    flood_command,
    fly_command,
    free_udp_port,
    sitl_command,
    sitl_links,
    spawn,
    start_relay,
    stop,
)
from sitl.profiles import GENERIC, Mode

HOLD, LAND, EXTERNAL = (GENERIC.custom_mode(m) for m in (Mode.HOLD, Mode.LAND, Mode.EXTERNAL))


class Flight:
    """One SITL, optionally a relay in front of the controller, and one `mavquad fly`."""

    def __init__(self, folder: Path, relay_args=(), fly_args=("--trajectory", "helix")):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.sitl_port = free_udp_port()  # the SITL's own offboard socket (what a flood hits)
        self.gcs_port = free_udp_port()
        self.controller_port = free_udp_port()
        vehicle_target = free_udp_port() if relay_args else self.controller_port
        self.stats_file = folder / "sitl_stats.json"
        self.processes = {}
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port}", source_system=255)
        if relay_args:
            self.processes["relay"] = start_relay(vehicle_target, self.controller_port, *relay_args)
        self.relay_started = time.monotonic()
        links = sitl_links(vehicle_target, self.sitl_port, gcs=self.gcs_port)
        self.processes["sitl"] = spawn(
            sitl_command(*links, "--stats-file", str(self.stats_file)),
            stdout=(folder / "sitl.log").open("w"),
            stderr=subprocess.STDOUT,
        )
        self.processes["fly"] = spawn(
            fly_command(self.controller_port, *fly_args, log_dir=folder / "log"),
            stdout=(folder / "fly.log").open("w"),
            stderr=subprocess.STDOUT,
        )

    def heartbeats(self, until, timeout_s: float) -> list:
        """(wall time, custom_mode, armed) of the vehicle's heartbeats until `until(history)`."""
        history = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not until(history):
            msg = self.gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcComponent() == 1:
                armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                history.append((time.monotonic(), msg.custom_mode, armed))
        return history

    def wait_flight(self, timeout_s: float = 180.0) -> int:
        try:
            return self.processes["fly"].wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.processes["fly"].kill()
            return -9

    def finish(self) -> dict:
        """Stop everything; exit codes, metrics, SITL counters."""
        codes = {name: stop(p) for name, p in self.processes.items()}
        self.gcs.close()
        result = {"exit_codes": codes}
        summary = self.folder / "log" / "summary.json"
        if summary.exists():  # the pattern alone: take-off and landing left out
            result["rmse_m"] = json.loads(summary.read_text())["pattern"]["rmse_m"]
        if self.stats_file.exists():
            result["sitl_stats"] = json.loads(self.stats_file.read_text())
        return result


def failed(result: dict) -> int:
    """Daemons that did not end cleanly: an exit code other than 0 (1 is `mavquad fly` giving
    up on its flight), or killed by a signal other than our SIGTERM, which they exit 0 on."""
    return sum(1 for code in result["exit_codes"].values() if code != 0)


def seen_pattern_rmse(log_dir: Path) -> tuple[float | None, float]:
    """RMSE (m) over the pattern's ticks that had telemetry, and the pattern time (s) left
    without such ticks: while blind the controller logs little (the vehicle's clock it ticks
    on stands still for it) and what it logs repeats the last sample it saw."""
    summary_path, csv_path = log_dir / "summary.json", log_dir / "flight.csv"
    if not (summary_path.exists() and csv_path.exists()):
        return None, 0.0
    start_s, end_s = json.loads(summary_path.read_text())["pattern"]["span_s"]
    log = read_csv(csv_path)
    seen = (log["t"] >= start_s) & (log["t"] < end_s) & (log["safe"] == 0)
    if np.count_nonzero(seen) < 2:
        return None, end_s - start_s
    gaps_s = np.diff(np.concatenate([[start_s], log["t"][seen], [end_s]]))
    period_s = float(np.median(gaps_s))
    left_out_s = float(np.sum(gaps_s[gaps_s > 1.5 * period_s] - period_s))
    return flight_metrics({k: v[seen] for k, v in log.items()})["rmse_m"], left_out_s


def scenario_clean(folder: Path) -> dict:
    flight = Flight(folder)
    flight.wait_flight()
    return flight.finish()


def scenario_flood(folder: Path, rate: int, seconds: float) -> dict:
    flight = Flight(folder)
    flood_args = ("--rate", str(rate), "--seconds", str(seconds), "--json")
    flood = subprocess.run(
        flood_command(flight.sitl_port, *flood_args), capture_output=True, text=True, check=False
    )
    flight.wait_flight()
    result = flight.finish()
    result["flood"] = json.loads(flood.stdout) if flood.returncode == 0 else flood.stderr.strip()
    return result


def scenario_loss_delay(folder: Path) -> dict:
    flight = Flight(folder, ("--loss", "0.2", "--delay-ms", "20", "--seed", "1"))
    flight.wait_flight()
    return flight.finish()


def scenario_blackout(folder: Path, start_s: float = 14.0, length_s: float = 2.0) -> dict:
    flight = Flight(folder, ("--blackout", f"{start_s}:{length_s}", "--seed", "1"))
    blackout_at = flight.relay_started + start_s
    seen = flight.heartbeats(lambda h: bool(h) and h[-1][1] == HOLD, start_s + length_s + 10.0)
    holds = [t for t, mode, _ in seen if mode == HOLD]
    flown_again = (EXTERNAL, True)  # armed, on the controller's stream again
    back = flight.heartbeats(lambda h: bool(h) and h[-1][1:] == flown_again, 10.0) if holds else []
    code = flight.wait_flight()
    result = flight.finish()
    result["failsafe_reaction_s"] = holds[0] - blackout_at if holds else None
    taken_back = bool(back) and back[-1][1:] == flown_again
    result["controller_took_back_over"] = taken_back and code == 0
    result["taken_back_after_hold_s"] = back[-1][0] - holds[0] if taken_back else None
    result["rmse_m"], result["rmse_left_out_s"] = seen_pattern_rmse(folder / "log")
    return result


def _last_tlog_record_s(path: Path) -> float | None:
    """Wall time (Unix s) of the last whole record of a tlog."""
    log = mavutil.mavlink_connection(str(path))
    last = None
    while (msg := log.recv_match()) is not None:
        last = msg._timestamp
    return last


def scenario_kill9(folder: Path) -> dict:
    flight = Flight(folder, fly_args=("--trajectory", "hover", "--duration", "60"))
    flying = flight.heartbeats(lambda h: bool(h) and h[-1][1:] == (EXTERNAL, True), 30.0)
    time.sleep(3.0)  # fly a while: the logs have something to lose
    killed_unix = time.time()
    flight.processes["fly"].send_signal(signal.SIGKILL)
    flight.processes["fly"].wait()
    after = flight.heartbeats(lambda h: bool(h) and not h[-1][2], 60.0)
    result = flight.finish()
    log = folder / "log"
    last_tlog = _last_tlog_record_s(log / "flight.tlog")
    rows = (log / "flight.csv").read_text().strip().splitlines()
    complete = all(len(r.split(",")) == len(rows[0].split(",")) for r in rows)
    modes = [mode for _, mode, _ in after]
    result.update(
        airborne_before_kill=bool(flying),
        tlog_seconds_lost=None if last_tlog is None else killed_unix - last_tlog,
        csv_rows=len(rows) - 1,
        csv_rows_whole=complete,
        sitl_held_then_landed=HOLD in modes
        and LAND in modes
        and modes.index(HOLD) < modes.index(LAND),
        disarmed_after=bool(after) and not after[-1][2],
    )
    result["exit_codes"].pop("fly")  # killed on purpose
    return result


def run(rate: int, flood_seconds: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="mavquad-chaos-") as tmp:
        root = Path(tmp)
        results = {
            "clean": scenario_clean(root / "clean"),
            "flood": scenario_flood(root / "flood", rate, flood_seconds),
            "loss_delay": scenario_loss_delay(root / "loss_delay"),
            "blackout": scenario_blackout(root / "blackout"),
            "kill9": scenario_kill9(root / "kill9"),
        }
    clean = results["clean"].get("rmse_m")
    for name in ("flood", "loss_delay", "blackout"):
        rmse = results[name].get("rmse_m")
        results[name]["rmse_vs_clean"] = rmse / clean if rmse and clean else None
    results["failures"] = sum(failed(r) for r in results.values())
    return results


def table(results: dict) -> str:
    """The README's table of a run, and what the flood sent and the SITL refused."""
    clean, flood, impaired = results["clean"], results["flood"], results["loss_delay"]
    blackout, kill9 = results["blackout"], results["kill9"]
    sent = flood.get("flood") if isinstance(flood.get("flood"), dict) else {}
    stats = flood.get("sitl_stats") or {}

    def mm(r: dict) -> str:
        return "n/a" if r.get("rmse_m") is None else f"{r['rmse_m'] * 1e3:.2f} mm"

    def ratio(r: dict) -> str:
        return "" if r.get("rmse_vs_clean") is None else f"{r['rmse_vs_clean']:.2f}"

    reaction, back = blackout.get("failsafe_reaction_s"), blackout.get("taken_back_after_hold_s")
    lines = [
        "| scenario | helix RMSE (the helix alone) | vs clean | what else |",
        "|---|---|---|---|",
        f"| clean | {mm(clean)} | 1 | |",
        f"| flood: {sent.get('sent', '?')} junk datagrams at {sent.get('rate_achieved', 0):.0f}/s"
        f" for {sent.get('seconds', 0):.0f} s at the SITL | {mm(flood)} | {ratio(flood)} | "
        f"daemons that did not exit 0: {results['failures']}; refused by kind, below |",
        f"| 20 % loss and 20 ms each way (relay), delay compensated | {mm(impaired)} | "
        f"{ratio(impaired)} | target ≤ 2× |",
        f"| 2 s blackout (relay) | {mm(blackout)} (the pattern ticks with telemetry; "
        f"{blackout['rmse_left_out_s']:.2f} s blind left out) | {ratio(blackout)} | SITL in HOLD "
        + ("never" if reaction is None else f"{reaction:.2f} s after the link went")
        + "; flown by the controller again "
        + ("never" if back is None else f"{back:.2f} s after the HOLD")
        + " |",
        f"| `kill -9` of the controller in flight | | | tlog lost the last "
        f"{kill9['tlog_seconds_lost']:.2f} s, CSV rows whole: {kill9['csv_rows_whole']}; SITL "
        f"held, landed, disarmed: {kill9['sitl_held_then_landed'] and kill9['disarmed_after']} |",
        "",
        "The flood, by kind: "
        + ", ".join(f"{kind} {count}" for kind, count in sent.get("by_kind", {}).items())
        + ". What the SITL refused (its `--stats-file`): "
        + "; ".join(
            f"{what} {json.dumps(counts)}" for what, counts in stats.get("rejected", {}).items()
        )
        + "; and at its offboard link: "
        + json.dumps(
            {
                k: v
                for k, v in stats.get("links", {}).get("offboard", {}).items()
                if k.startswith("rx_") and v and k not in ("rx_bytes", "rx_packets")
            }
        )
        + ".",
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    table_output.add_flags(parser)
    parser.add_argument("--flood-rate", type=int, default=11_000, help="datagrams per second")
    parser.add_argument("--flood-seconds", type=float, default=30.0)
    args = parser.parse_args()

    def fly() -> dict:  # what JSON cannot hold (a path) as text
        return json.loads(json.dumps(run(args.flood_rate, args.flood_seconds), default=str))

    results = table_output.emit(args, fly, table)
    return 0 if results["failures"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
