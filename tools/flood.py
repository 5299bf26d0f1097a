"""Flood a UDP port on this machine with MAVLink junk: a seeded mix of what a vehicle must reject.

    python tools/flood.py 127.0.0.1:14580 [--rate 12000] [--seconds 30] [--seed 1] [--json]

Sends --rate datagrams per second for --seconds, never more than --max-datagrams, to a
loopback address only (anything else is refused: this tests our own daemons, nothing else).
The mix: random bytes, runs of start markers, truncated, oversized, bit-flipped and bad-CRC
frames, MAVLink 1 frames, unknown message ids, valid messages for other systems, commands and
setpoints with NaN, infinity, out-of-range values or a non-unit quaternion, and frames signed
with a wrong key. None of it is a valid command for system 1, so none of it may change the
vehicle. Prints what it sent by kind and the rate it achieved (--json: one JSON object).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import random
import socket
import struct
import sys
import time

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.signing import signing_now

MIN_RATE, MAX_RATE = 1, 200_000  # datagrams per second
MAX_SECONDS = 600.0
POOL_SIZE = 4096  # distinct datagrams generated per run, then sent round-robin
BURST_S = 0.001  # pacing granularity
_NAN, _INF = math.nan, math.inf


def _codec(rng: random.Random, key: bytes | None = None) -> mavlink2.MAVLink:
    """A bare codec as some other sender (random system id), signing with key if given."""
    mav = mavlink2.MAVLink(None, rng.randint(2, 254), rng.randint(0, 255))
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = signing_now()
    return mav


def _bad_value(rng: random.Random) -> float:
    """Invalid for every parameter it is used for (a small number could be a valid mode)."""
    return rng.choice([_NAN, _INF, -_INF, 1e30, -1e30])


def _hostile_message(rng: random.Random, mav: mavlink2.MAVLink, target: tuple[int, int]):
    """A well-formed message that must still be refused: bad values, or not for system 1."""
    system, component = target
    bad = _bad_value(rng)
    too_high = rng.choice([_INF, -_INF, 1e30])  # NAV_TAKEOFF: NaN is valid (default height)
    q = rng.choice([[0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0], [_NAN, 0.0, 0.0, 1.0]])
    builders = [
        lambda: mav.command_long_encode(system, component, 400, 0, bad, 0, 0, 0, 0, 0, 0),
        lambda: mav.command_long_encode(system, component, 176, 0, bad, bad, 0, 0, 0, 0, 0),
        lambda: mav.command_long_encode(system, component, 22, 0, 0, 0, 0, 0, 0, 0, too_high),
        lambda: mav.command_int_encode(system, component, 6, 22, 0, 0, 0, 0, 0, 0, 0, 0, too_high),
        lambda: mav.set_actuator_control_target_encode(
            0, 0, system, component, [bad, 0, 0, 0.5, 0, 0, 0, 0]
        ),
        lambda: mav.set_actuator_control_target_encode(
            0, 0, system, component, [0, 0, 0, rng.choice([-0.5, 1.5, _NAN]), 0, 0, 0, 0]
        ),
        lambda: mav.set_attitude_target_encode(0, system, component, 0b111, q, 0, 0, 0, 0.5),
        lambda: mav.set_attitude_target_encode(0, system, component, 128, q, bad, 0, 0, 0.5),
    ]
    return rng.choice(builders)()


def _good_frame(rng: random.Random) -> bytes:
    """A valid frame for someone else, as raw material for the mutations."""
    mav = _codec(rng)
    return _hostile_message(rng, mav, (rng.randint(2, 255), rng.randint(2, 255))).pack(mav)


def _datagram(rng: random.Random, kind: str) -> bytes:
    """One datagram of the given kind."""
    if kind == "random":
        return rng.randbytes(rng.randint(1, 1400))
    if kind == "markers":  # the costliest junk: a candidate frame at every byte
        return bytes(rng.choice(b"\xfd\xfe\xfd\x00\x01\x09") for _ in range(rng.randint(64, 1400)))
    if kind == "truncated":
        frame = _good_frame(rng)
        return frame[: rng.randint(1, len(frame) - 1)]
    if kind == "oversized":  # longer than any frame, with frames and headers inside
        parts = [_good_frame(rng) + rng.randbytes(rng.randint(0, 300)) for _ in range(20)]
        return b"\xfd\xff" + b"".join(parts)[: rng.randint(2000, 8000)]
    if kind in ("bad_crc", "bit_flip"):
        frame = bytearray(_good_frame(rng))
        if kind == "bad_crc":
            frame[-1] ^= rng.randint(1, 255)
        else:
            bit = rng.randrange(8 * (len(frame) - 1)) + 8  # never the start marker
            frame[bit // 8] ^= 1 << bit % 8
        return bytes(frame)
    if kind == "mavlink1":
        mav = _codec(rng)
        msg = _hostile_message(rng, mav, (1, 1))
        return msg.pack(mav, force_mavlink1=True)
    if kind == "unknown_id":
        length = rng.randint(0, 255)
        msg_id = rng.choice([9999, 42_000, 0xFFFFFF, 300])
        header = struct.pack("<BBBBBBB", 0xFD, length, 0, 0, rng.randint(0, 255), 66, 1)
        return header + msg_id.to_bytes(3, "little") + rng.randbytes(length + 2)
    if kind == "other_target":
        mav = _codec(rng)
        target = rng.choice([(7, 1), (1, 99), (255, 0)])
        return _hostile_message(rng, mav, target).pack(mav)
    if kind == "bad_values":
        mav = _codec(rng)
        return _hostile_message(rng, mav, rng.choice([(1, 1), (1, 0), (0, 0)])).pack(mav)
    if kind == "wrong_key":
        mav = _codec(rng, key=rng.randbytes(32))
        return _hostile_message(rng, mav, (1, 1)).pack(mav)
    raise ValueError(f"unknown kind {kind}")


KINDS = (
    "random",
    "markers",
    "truncated",
    "oversized",
    "bad_crc",
    "bit_flip",
    "mavlink1",
    "unknown_id",
    "other_target",
    "bad_values",
    "wrong_key",
)


def build_pool(seed: int, size: int = POOL_SIZE) -> list[tuple[str, bytes]]:
    """size datagrams, kinds drawn uniformly, reproducible from seed."""
    rng = random.Random(seed)
    return [(kind, _datagram(rng, kind)) for kind in (rng.choice(KINDS) for _ in range(size))]


def loopback_target(text: str) -> tuple[str, int]:
    """HOST:PORT of a loopback address; ValueError for anything that leaves this machine."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    try:
        infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
    except OSError as exc:
        raise ValueError(f"cannot resolve {host}: {exc.strerror}") from None
    addresses = {info[4][0] for info in infos}
    if not all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addresses):
        raise ValueError(f"{host} is not a loopback address: refusing to flood it")
    return infos[0][4][0], int(port)


def flood(target: tuple[str, int], rate: int, seconds: float, limit: int, seed: int) -> dict:
    """Send the pool round-robin at rate per second until seconds or limit; what was sent."""
    pool = build_pool(seed)
    family = socket.AF_INET6 if ":" in target[0] else socket.AF_INET
    by_kind = dict.fromkeys(KINDS, 0)
    sent = size = errors = 0
    with socket.socket(family, socket.SOCK_DGRAM) as sock:
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < seconds and sent < limit:
            due = min(limit, math.ceil(elapsed * rate))
            while sent < due:
                kind, data = pool[sent % len(pool)]
                try:
                    sock.sendto(data, target)
                except OSError:
                    errors += 1
                by_kind[kind] += 1
                size += len(data)
                sent += 1
            time.sleep(BURST_S)
        elapsed = time.monotonic() - start
    return {
        "target": f"{target[0]}:{target[1]}",
        "seed": seed,
        "seconds": round(elapsed, 3),
        "started_monotonic_s": start,  # time.monotonic(): the same clock in every process here
        "sent": sent,
        "rate_requested": rate,
        "rate_achieved": round(sent / elapsed, 1) if elapsed > 0 else 0.0,  # datagrams per s
        "bytes": size,
        "send_errors": errors,
        "by_kind": by_kind,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target", help="HOST:PORT on loopback, e.g. the SITL's 127.0.0.1:14580")
    parser.add_argument("--rate", type=int, default=12_000, help="datagrams per second")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--max-datagrams", type=int, default=None, help="default: rate x seconds")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    try:
        if not MIN_RATE <= args.rate <= MAX_RATE:
            raise ValueError(f"--rate must be {MIN_RATE}..{MAX_RATE}")
        if not 0 < args.seconds <= MAX_SECONDS:
            raise ValueError(f"--seconds must be in (0, {MAX_SECONDS:g}]")
        limit = args.max_datagrams or math.ceil(args.rate * args.seconds)
        if limit < 1:
            raise ValueError("--max-datagrams must be >= 1")
        target = loopback_target(args.target)
    except ValueError as exc:
        print(f"flood: error: {exc}", file=sys.stderr)
        return 2
    result = flood(target, args.rate, args.seconds, limit, args.seed)
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"sent {result['sent']} datagrams ({result['bytes']} bytes) to {result['target']} "
            f"in {result['seconds']} s: {result['rate_achieved']:.0f}/s"
        )
        print("by kind: " + " ".join(f"{k}={v}" for k, v in result["by_kind"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
