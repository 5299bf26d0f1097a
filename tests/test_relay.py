"""The UDP impairment relay: forwards both ways, and loses, delays and blacks out as told."""

import asyncio
import json
import socket
import subprocess
import sys
import time

import pytest

from mavquad.loopback import free_udp_port
from sitl.relay import Impairment, Relay


def _sockets():
    controller = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    controller.bind(("127.0.0.1", 0))
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    for s in (controller, vehicle):
        s.setblocking(False)
    return vehicle, controller


async def _exchange(impairment, count=400, seed=1, spacing_s=0.0005):
    vehicle, controller = _sockets()
    relay = Relay(controller.getsockname(), impairment, seed)
    listen = await relay.start(("127.0.0.1", 0))
    loop = asyncio.get_running_loop()
    sent_at, arrived = {}, {}
    for i in range(count):
        sent_at[i] = time.monotonic()
        vehicle.sendto(i.to_bytes(4, "big"), listen)
        await asyncio.sleep(spacing_s)
    deadline = loop.time() + 2.0
    while loop.time() < deadline:
        try:
            data, addr = controller.recvfrom(64)
        except BlockingIOError:
            await asyncio.sleep(0.002)
            continue
        i = int.from_bytes(data, "big")
        arrived.setdefault(i, []).append(time.monotonic())
        controller.sendto(data, addr)  # answer through the relay
    replies = 0
    while True:
        try:
            vehicle.recvfrom(64)
            replies += 1
        except BlockingIOError:
            break
    vehicle.close()
    controller.close()
    return relay.stats, sent_at, arrived, replies


def test_clean_relay_forwards_both_ways():
    stats, sent, arrived, replies = asyncio.run(_exchange(Impairment(), count=100))
    assert len(arrived) == 100 and replies == 100
    assert stats.to_controller.forwarded == stats.to_vehicle.forwarded == 100


def test_loss_is_about_the_probability_and_seeded():
    stats, _, arrived, _ = asyncio.run(_exchange(Impairment(loss=0.2), seed=7))
    assert 0.12 < stats.to_controller.dropped_loss / 400 < 0.28
    again, _, arrived_again, _ = asyncio.run(_exchange(Impairment(loss=0.2), seed=7))
    assert set(arrived) == set(arrived_again)  # the same seed loses the same datagrams


def test_delay_holds_every_datagram_at_least_that_long():
    _, sent, arrived, _ = asyncio.run(_exchange(Impairment(delay_ms=20.0), count=50))
    assert len(arrived) == 50
    assert min(arrived[i][0] - sent[i] for i in arrived) >= 0.019


def test_duplicates_and_reordering():
    stats, _, arrived, _ = asyncio.run(
        _exchange(Impairment(duplicate=0.3, reorder=0.3, reorder_hold_ms=3.0))
    )
    assert stats.to_controller.duplicated > 50
    assert any(len(times) == 2 for times in arrived.values())
    order = sorted(arrived, key=lambda i: arrived[i][0])
    assert order != sorted(order)  # some arrive out of order


def test_blackout_drops_everything_inside_the_window():
    stats, _, arrived, _ = asyncio.run(_exchange(Impairment(blackouts=((0.0, 10.0),)), count=50))
    assert not arrived and stats.to_controller.dropped_blackout == 50


def test_bad_probability_is_refused():
    with pytest.raises(ValueError, match="loss must be a probability"):
        Impairment(loss=1.5)


def test_relay_process_prints_its_counters_on_sigterm():
    controller = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    controller.bind(("127.0.0.1", 0))
    controller.settimeout(5.0)
    listen = free_udp_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl.relay",
            "--listen",
            f"127.0.0.1:{listen}",
            "--forward",
            f"127.0.0.1:{controller.getsockname()[1]}",
            "--seed",
            "3",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert "listening" in proc.stdout.readline()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
            vehicle.sendto(b"ping", ("127.0.0.1", listen))
            assert controller.recvfrom(16)[0] == b"ping"
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    finally:
        proc.kill()
        controller.close()
    assert proc.returncode == 0
    assert json.loads(out.strip().splitlines()[-1])["to_controller"]["forwarded"] == 1


def test_relay_bad_arguments_exit_with_one_line():
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl.relay",
            "--listen",
            "127.0.0.1:1",
            "--forward",
            "127.0.0.1:2",
            "--loss",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 2 and done.stderr.count("\n") == 1
