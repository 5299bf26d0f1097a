"""A UDP impairment relay to sit between the SITL and the controller: loss, delay, jitter,
duplication, reordering and blackouts, seeded, per direction.

    python -m sitl.relay --listen 127.0.0.1:14540 --forward 127.0.0.1:14541 \\
        --loss 0.2 --delay-ms 20 --jitter-ms 5 --seed 1

The vehicle side sends to --listen (where the controller would be); the relay forwards to
--forward (where the controller really is) from a socket of its own, and carries the replies
back to whoever last sent to --listen.  Impairments apply to both directions.  On SIGINT or
SIGTERM it prints its counters as one JSON line and exits 0.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import signal
import sys
import time
from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class Impairment:
    """What happens to each datagram, in one direction."""

    loss: float = 0.0  # probability a datagram is dropped
    delay_ms: float = 0.0  # one-way delay added to every datagram
    jitter_ms: float = 0.0  # extra uniform delay in [0, jitter_ms]: reorders when > spacing
    duplicate: float = 0.0  # probability a datagram is sent twice
    reorder: float = 0.0  # probability a datagram is held back behind the next ones
    reorder_hold_ms: float = 5.0
    blackouts: tuple[tuple[float, float], ...] = ()  # (start s, duration s) after start

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
        for name in ("delay_ms", "jitter_ms", "reorder_hold_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class DirectionStats:
    received: int = 0
    forwarded: int = 0
    dropped_loss: int = 0
    dropped_blackout: int = 0
    duplicated: int = 0
    reordered: int = 0


@dataclass
class RelayStats:
    to_controller: DirectionStats = field(default_factory=DirectionStats)
    to_vehicle: DirectionStats = field(default_factory=DirectionStats)


class _Side(asyncio.DatagramProtocol):
    def __init__(self, on_datagram):
        self.on_datagram = on_datagram
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        self.on_datagram(data, addr)

    def error_received(self, exc):  # ICMP port unreachable while a peer restarts: ignore
        pass


class Relay:
    """Forwards datagrams between a vehicle-side and a controller-side address, impaired."""

    def __init__(self, forward: tuple[str, int], impairment: Impairment, seed: int = 0):
        self.forward = forward
        self.impairment = impairment
        self.rng = random.Random(seed)
        self.stats = RelayStats()
        self.vehicle_addr = None
        self.started = time.monotonic()
        self._vehicle_side = _Side(self._from_vehicle)
        self._controller_side = _Side(self._from_controller)

    async def start(self, listen: tuple[str, int]) -> tuple[str, int]:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self._vehicle_side, local_addr=listen)
        await loop.create_datagram_endpoint(
            lambda: self._controller_side, local_addr=(listen[0], 0)
        )
        return self._vehicle_side.transport.get_extra_info("sockname")[:2]

    def _from_vehicle(self, data, addr):
        self.vehicle_addr = addr
        self._pass(data, self._controller_side, self.forward, self.stats.to_controller)

    def _from_controller(self, data, addr):
        if self.vehicle_addr is not None:
            self._pass(data, self._vehicle_side, self.vehicle_addr, self.stats.to_vehicle)

    def _in_blackout(self) -> bool:
        elapsed = time.monotonic() - self.started
        return any(start <= elapsed < start + length for start, length in self.impairment.blackouts)

    def _pass(self, data, side: _Side, addr, stats: DirectionStats) -> None:
        imp, rng = self.impairment, self.rng
        stats.received += 1
        if self._in_blackout():
            stats.dropped_blackout += 1
            return
        if rng.random() < imp.loss:
            stats.dropped_loss += 1
            return
        copies = 2 if rng.random() < imp.duplicate else 1
        stats.duplicated += copies - 1
        for _ in range(copies):
            delay_ms = imp.delay_ms + rng.uniform(0.0, imp.jitter_ms)
            if rng.random() < imp.reorder:
                delay_ms += imp.reorder_hold_ms
                stats.reordered += 1
            stats.forwarded += 1
            if delay_ms <= 0:
                side.transport.sendto(data, addr)
            else:
                asyncio.get_running_loop().call_later(
                    delay_ms / 1e3, side.transport.sendto, data, addr
                )


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _blackout(text: str) -> tuple[float, float]:
    start, _, length = text.partition(":")
    try:
        return float(start), float(length)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START_S:DURATION_S, got {text!r}") from None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sitl.relay", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--listen", type=_address, required=True, help="HOST:PORT, vehicle side")
    parser.add_argument("--forward", type=_address, required=True, help="HOST:PORT, controller")
    parser.add_argument("--loss", type=float, default=0.0)
    parser.add_argument("--delay-ms", type=float, default=0.0)
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    parser.add_argument("--duplicate", type=float, default=0.0)
    parser.add_argument("--reorder", type=float, default=0.0)
    parser.add_argument(
        "--blackout",
        type=_blackout,
        action="append",
        default=[],
        help="START_S:DURATION_S after the relay starts; repeatable",
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        impairment = Impairment(
            args.loss,
            args.delay_ms,
            args.jitter_ms,
            args.duplicate,
            args.reorder,
            blackouts=tuple(args.blackout),
        )
    except ValueError as exc:
        print(f"relay: error: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(_serve(args.listen, args.forward, impairment, args.seed))


async def _serve(listen, forward, impairment, seed) -> int:
    relay = Relay(forward, impairment, seed)
    try:
        await relay.start(listen)
    except OSError as exc:
        print(f"relay: error: cannot bind {listen[0]}:{listen[1]}: {exc.strerror}", file=sys.stderr)
        return 2
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(json.dumps({"listening": f"{listen[0]}:{listen[1]}"}), flush=True)
    await stop.wait()
    print(json.dumps(asdict(relay.stats)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
