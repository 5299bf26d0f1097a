"""Measure mavquad-sitl's CPU share and telemetry rates in real time, both links drained.

    python tools/sitl_cpu.py [--seconds 20] [--stream-hz 100] [--flood-rate 20000]
        [-- extra mavquad-sitl flags]

Starts the SITL with its offboard and gcs links sent to two local sockets, optionally streams
hover setpoints for the active profile at --stream-hz to the offboard link (arming it first),
and prints the SITL's CPU time over wall time (of one core, from /proc), the rate of each
message per link and the round trip of TIMESYNC requests sent at 10 Hz. --flood-rate runs
tools/flood.py against the SITL's offboard port for the whole window.
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import subprocess
import sys
import time

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.analysis.metrics import percentile_stats
from mavquad.core.vehicle import load_vehicle
from mavquad.loopback import cpu_s, flood_command, sitl_command, sitl_links, spawn, stop
from mavquad.offboard.outputs import hover_controls

HOVER_THRUST = float(hover_controls(load_vehicle())[3])
TIMESYNC_PERIOD_S = 0.1
START_TIMEOUT_S = 15.0  # the SITL's first packet; its imports alone take ~0.5 s when idle


def _bound_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--stream-hz", type=float, default=0.0, help="0: no setpoints")
    parser.add_argument("--flood-rate", type=int, default=0, help="junk datagrams/s (0: none)")
    parser.add_argument("sitl_args", nargs="*", help="extra mavquad-sitl flags (after --)")
    args = parser.parse_args()
    offboard, gcs = _bound_socket(), _bound_socket()
    links = sitl_links(offboard.getsockname()[1], 0, gcs=gcs.getsockname()[1])
    proc = spawn(sitl_command(*links, "--log-level", "warning", *args.sitl_args))
    mav = mavlink2.MAVLink(None, 255, 191)
    px4 = "px4" in args.sitl_args
    try:
        if not select.select([offboard], [], [], START_TIMEOUT_S)[0]:
            raise SystemExit(f"sitl_cpu: no packet from the SITL within {START_TIMEOUT_S:g} s")
        sitl_address = offboard.recvfrom(4096)[1]

        def send(msg):
            offboard.sendto(msg.pack(mav), sitl_address)

        if args.stream_hz > 0:
            send(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        counts: dict[tuple[int, str], int] = {}
        for sock in (offboard, gcs):  # what queued before the window does not count
            while _drain(sock) is not None:
                pass
        flood = None
        if args.flood_rate > 0:
            flood_args = ("--rate", str(args.flood_rate), "--seconds", str(args.seconds), "--json")
            flood = spawn(flood_command(sitl_address[1], *flood_args), stdout=subprocess.PIPE)
        round_trips_ms: list[float] = []
        timesyncs = 0
        cpu0, wall0 = cpu_s(proc.pid), time.monotonic()
        next_setpoint = next_timesync = wall0
        while (now := time.monotonic()) < wall0 + args.seconds:
            if now >= next_timesync:
                next_timesync += TIMESYNC_PERIOD_S
                send(mav.timesync_encode(0, time.monotonic_ns()))
                timesyncs += 1
            if args.stream_hz > 0 and now >= next_setpoint:
                next_setpoint += 1.0 / args.stream_hz
                if px4:
                    q = [1.0, 0.0, 0.0, 0.0]
                    send(mav.set_attitude_target_encode(0, 1, 1, 0b111, q, 0, 0, 0, HOVER_THRUST))
                else:
                    controls = [0.0, 0.0, 0.0, HOVER_THRUST, 0.0, 0.0, 0.0, 0.0]
                    send(mav.set_actuator_control_target_encode(0, 0, 1, 1, controls))
            for link, sock in enumerate((offboard, gcs)):
                while (data := _drain(sock)) is not None:
                    for msg in mav.parse_buffer(data) or []:
                        key = (link, msg.get_type())
                        counts[key] = counts.get(key, 0) + 1
                        if link == 0 and key[1] == "TIMESYNC" and msg.tc1 != 0:
                            round_trips_ms.append((time.monotonic_ns() - msg.ts1) / 1e6)
            time.sleep(0.002)
        cpu1, wall1 = cpu_s(proc.pid), time.monotonic()
        flooded = json.loads(flood.communicate(timeout=30)[0]) if flood else None
    finally:
        stop(proc, timeout_s=10)
    wall = wall1 - wall0
    print(f"SITL CPU share: {100 * (cpu1 - cpu0) / wall:.1f} % of one core over {wall:.0f} s")
    for link, name in enumerate(("offboard", "gcs")):
        rates = {k[1]: round(v / wall, 1) for k, v in sorted(counts.items()) if k[0] == link}
        print(f"{name} link, messages per second: {rates}")
    if round_trips_ms:
        trip = percentile_stats(round_trips_ms)
        print(
            f"TIMESYNC round trip: {len(round_trips_ms)}/{timesyncs} answered, p50 "
            f"{trip['p50']:.2f} ms, p99 {trip['p99']:.2f} ms, max {trip['max']:.2f} ms"
        )
    if flooded:
        print(f"flood: {flooded['sent']} datagrams, {flooded['rate_achieved']:.0f}/s")
    return 0


def _drain(sock: socket.socket) -> bytes | None:
    try:
        return sock.recv(65536)
    except BlockingIOError:
        return None


if __name__ == "__main__":
    sys.exit(main())
