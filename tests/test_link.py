"""mavquad.mavlink.link over real sockets on 127.0.0.1, a pty pair, and tlogs read back by
pymavlink;
commands resent over it."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import socket
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from mavquad.loopback import free_udp_port
from mavquad.mavlink import link as link_module
from mavquad.mavlink.commands import FIRST_RETRY_S, MAX_RETRY_S, command_long
from mavquad.mavlink.link import LinkError, MavLink
from mavquad.mavlink.signing import signing_now
from mavquad.mavlink.telemetry import Telemetry
from mavquad.offboard.flight import ARM_TIMEOUT_S

KEY = bytes.fromhex("8f3c1ad95be2470c66a1d0e4b9f27c3185d40e6fa2b7c91e03d5f8a6b4c27e19")
HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MARK = 0x12345678  # custom_mode of "the good frame": no 0xFD/0xFE byte in its packed form


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 10))


async def until(condition, timeout: float = 3.0) -> None:
    """Wait until condition() is true; fail after timeout seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.005)


def heartbeat(mav: mavlink2.MAVLink, custom_mode: int = 0) -> mavlink2.MAVLink_message:
    return mav.heartbeat_encode(2, 12, 0, custom_mode, 4)


def packet(
    sysid: int = 42, custom_mode: int = MARK, key: bytes | None = None, ts: int = 0
) -> bytes:
    """One HEARTBEAT packed by a bare pymavlink codec (signed with key if given)."""
    mav = mavlink2.MAVLink(None, sysid, 1)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = ts or signing_now()
    return heartbeat(mav, custom_mode).pack(mav)


async def next_heartbeat(link: MavLink, custom_mode: int, timeout: float = 3.0):
    """The next HEARTBEAT with this custom_mode (others are skipped), or None."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = await link.recv(left)
        if msg is not None and msg.get_type() == "HEARTBEAT" and msg.custom_mode == custom_mode:
            return msg
    return None


async def exchange(sender: MavLink, receiver: MavLink, custom_mode: int, timeout: float = 3.0):
    """Send HEARTBEATs until one arrives (a tcp client may still be connecting)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sender.send(heartbeat(sender.mav, custom_mode))
        msg = await next_heartbeat(receiver, custom_mode, timeout=0.05)
        if msg is not None:
            return msg
    raise AssertionError(f"no HEARTBEAT {custom_mode} arrived")


# --- transports ----------------------------------------------------------------------------


def test_udp_pair_and_reply_to_sender():
    async def main():
        server = await MavLink.open("udpin:127.0.0.1:0", 1, 1)
        port = server.local_address[1]
        server.send(heartbeat(server.mav))
        assert server.stats.tx_dropped_no_peer == 1 and server.peer is None

        source_port = free_udp_port()
        client = await MavLink.open(f"udpout:127.0.0.1:{port}", 255, 191, source_port=source_port)
        client.send(heartbeat(client.mav, 7))
        msg = await next_heartbeat(server, 7)
        assert msg.get_srcSystem() == 255 and msg.get_srcComponent() == 191
        assert server.peer == ("127.0.0.1", source_port)

        server.send(heartbeat(server.mav, 9))
        msg = await next_heartbeat(client, 9)
        assert msg.get_srcSystem() == 1 and client.peer == ("127.0.0.1", port)

        other = await MavLink.open(f"udpout:127.0.0.1:{port}", 254, 191)
        other.send(heartbeat(other.mav, 10))
        await next_heartbeat(server, 10)
        server.send(heartbeat(server.mav, 11))  # goes to the latest sender only
        assert await next_heartbeat(other, 11) is not None
        assert await client.recv(0.2) is None
        assert server.stats.tx_packets == 2 and server.stats.rx_packets == 2
        alias = await MavLink.open("udp:127.0.0.1:0", 1, 1)  # udp: is udpin:
        assert alias.local_address[1] != 0
        for link in (server, client, other, alias):
            await link.close()

    run(main())


def test_tcp_exchange_and_client_reconnects():
    async def main():
        server = await MavLink.open("tcpin:127.0.0.1:0", 1, 1)
        port = server.local_address[1]
        client = await MavLink.open(f"tcp:127.0.0.1:{port}", 255, 191)
        second = await MavLink.open(f"tcp:127.0.0.1:{port}", 254, 191)
        await exchange(client, server, 1)
        await exchange(second, server, 2)
        server.send(heartbeat(server.mav, 3))  # to every connected client
        assert (await next_heartbeat(client, 3)).get_srcSystem() == 1
        assert (await next_heartbeat(second, 3)).get_srcSystem() == 1
        await second.close()

        await server.close()

        def dropped() -> bool:  # sends while disconnected are counted, not raised
            client.send(heartbeat(client.mav))
            return client.stats.tx_dropped_no_peer > 0

        await until(dropped)
        server = await MavLink.open(f"tcpin:127.0.0.1:{port}", 1, 1)
        await exchange(client, server, 4)
        await exchange(server, client, 5)
        await client.close()
        await server.close()

    run(main())


@pytest.mark.parametrize("form", ["serial:{}:57600", "{},921600", "{}"])
def test_serial_over_pty(form):
    async def main():
        master, slave = os.openpty()
        os.set_blocking(master, False)
        link = await MavLink.open(form.format(os.ttyname(slave)), 1, 1)
        os.write(master, packet(sysid=2, custom_mode=21))
        assert (await next_heartbeat(link, 21)).get_srcSystem() == 2

        link.send(heartbeat(link.mav, 22))
        peer, received = mavlink2.MAVLink(None, 2, 1), []

        def read_master() -> bool:
            with contextlib.suppress(BlockingIOError):
                received.extend(peer.parse_buffer(os.read(master, 4096)) or [])
            return any(m.get_type() == "HEARTBEAT" and m.custom_mode == 22 for m in received)

        await until(read_master)
        await link.close()
        os.close(master)
        os.close(slave)

    run(main())


# --- receive path --------------------------------------------------------------------------


def bad_inputs() -> list[bytes]:
    """Junk, a bad-CRC frame, a MAVLink 1 frame and an unknown message id."""
    good = bytearray(packet(custom_mode=0x01020304))
    good[-1] ^= 0xFF
    mav = mavlink2.MAVLink(None, 42, 1)
    v1 = heartbeat(mav, 5).pack(mav, force_mavlink1=True)
    unknown = struct.pack("<BBBBBBBHB", 0xFD, 4, 0, 0, 0, 42, 1, 0xFFFF, 0x7F) + b"\x01" * 6
    return [b"hello, junk\x00\x01", bytes(good), v1, unknown]


def assert_bad_inputs_counted(link: MavLink) -> None:
    s = link.stats
    assert s.rx_junk_bytes >= len(b"hello, junk\x00\x01")
    assert (s.rx_bad_crc, s.rx_mavlink1, s.rx_unknown_id, s.rx_packets) == (1, 1, 1, 1)


@pytest.mark.parametrize("one_datagram", [False, True])
def test_bad_udp_input_is_counted_and_skipped(one_datagram):
    async def main():
        link = await MavLink.open("udpin:127.0.0.1:0", 1, 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            datagrams = [*bad_inputs(), packet()]
            for data in [b"".join(datagrams)] if one_datagram else datagrams:
                sock.sendto(data, link.local_address)
            assert await next_heartbeat(link, MARK) is not None
        assert_bad_inputs_counted(link)
        await link.close()

    run(main())


def test_bad_tcp_input_is_counted_and_skipped():
    async def main():
        link = await MavLink.open("tcpin:127.0.0.1:0", 1, 1)
        _, writer = await asyncio.open_connection(*link.local_address)
        writer.write(b"".join(bad_inputs()) + packet())
        assert await next_heartbeat(link, MARK) is not None
        assert_bad_inputs_counted(link)
        writer.close()
        await link.close()

    run(main())


async def junk_then_good(junk: bytes, cuts: list[int]) -> None:
    """Random bytes then a good frame, over udp (apart and together) and over a tcp stream."""
    udp = await MavLink.open("udpin:127.0.0.1:0", 1, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for data in (junk, packet(), junk + packet()):
            sock.sendto(data, udp.local_address)
        assert await next_heartbeat(udp, MARK) is not None
        assert await next_heartbeat(udp, MARK) is not None
    await udp.close()

    # On a stream a header in the junk may claim up to 280 bytes, so more traffic follows.
    tcp = await MavLink.open("tcpin:127.0.0.1:0", 1, 1)
    _, writer = await asyncio.open_connection(*tcp.local_address)
    data = junk + packet() + packet(custom_mode=0x01010101) * 15
    for a, b in zip([0, *sorted(cuts)], [*sorted(cuts), len(data)], strict=True):
        writer.write(data[a:b])
        await writer.drain()
    assert await next_heartbeat(tcp, MARK) is not None
    writer.close()
    await tcp.close()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    junk=st.binary(max_size=400)
    | st.lists(st.sampled_from([b"\xfd", b"\xfe", b"\x01", b"\x09", b"\xff", b"\x00"])).map(
        b"".join
    ),
    cuts=st.lists(st.integers(0, 700), max_size=4),
)
def test_random_bytes_never_raise_and_a_good_frame_follows(junk, cuts):
    run(junk_then_good(junk, cuts))


def test_queue_is_bounded_and_callback_replaces_it(monkeypatch):
    monkeypatch.setattr(link_module, "RX_QUEUE_MAX", 5)

    async def main():
        link = await MavLink.open("udpin:127.0.0.1:0", 1, 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for i in range(8):
                sock.sendto(packet(custom_mode=i + 1), link.local_address)
            await until(lambda: link.stats.rx_packets == 8)
            assert [m.custom_mode for m in link.recv_nowait()] == [4, 5, 6, 7, 8]
            assert link.stats.rx_queue_overflow == 3 and link.recv_nowait() == []
            assert await link.recv(timeout=0.05) is None

            seen = []
            link.on_message(lambda msg: seen.append(msg.custom_mode))
            sock.sendto(packet(custom_mode=99), link.local_address)
            await until(lambda: seen == [99])
            assert link.recv_nowait() == []
        await link.close()
        assert await link.recv() is None  # closed: returns at once

    run(main())


# --- signing -------------------------------------------------------------------------------


def test_signing_accepts_same_key_rejects_the_rest():
    async def main():
        server = await MavLink.open("udpin:127.0.0.1:0", 1, 1, signing_key=KEY)
        client = await MavLink.open(
            f"udpout:127.0.0.1:{server.local_address[1]}", 255, 191, signing_key=KEY
        )
        msg = await exchange(client, server, 1)
        assert msg.get_signed()
        server.send(heartbeat(server.mav, 2))
        assert (await next_heartbeat(client, 2)).get_signed()

        s = server.stats
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(packet(custom_mode=3), server.local_address)
            await until(lambda: s.rx_unsigned_rejected == 1)
            sock.sendto(packet(custom_mode=4, key=bytes(32)), server.local_address)
            await until(lambda: s.rx_bad_signature == 1)

            signed = packet(sysid=7, custom_mode=5, key=KEY)
            sock.sendto(signed, server.local_address)
            assert await next_heartbeat(server, 5) is not None
            sock.sendto(signed, server.local_address)  # replay
            await until(lambda: s.rx_bad_signature == 2)

            # A forged packet with a far-future timestamp must not lock out the genuine stream.
            future = signing_now() + 10**9
            sock.sendto(
                packet(sysid=7, custom_mode=6, key=bytes(32), ts=future), server.local_address
            )
            await until(lambda: s.rx_bad_signature == 3)
            sock.sendto(packet(sysid=7, custom_mode=7, key=KEY), server.local_address)
            assert await next_heartbeat(server, 7) is not None
        assert s.rx_packets == 3
        await client.close()
        await server.close()

    run(main())


def test_links_sharing_signature_streams_refuse_each_others_replays():
    """A packet verified on one link of a process is a replay on the others that share its
    replay state; a link with its own state takes it as a new stream (pymavlink's rule)."""

    async def main():
        shared: dict = {}
        links = [
            await MavLink.open("udpin:127.0.0.1:0", 1, 1, signing_key=KEY, signature_streams=s)
            for s in (shared, shared, None)
        ]
        first, second, alone = links
        captured = packet(sysid=7, custom_mode=9, key=KEY)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(captured, first.local_address)
            assert await next_heartbeat(first, 9) is not None
            assert shared == {(0, 7, 1): int.from_bytes(captured[-12:-6], "little")}
            sock.sendto(captured, second.local_address)
            await until(lambda: second.stats.rx_replayed == 1)
            sock.sendto(captured, alone.local_address)
            assert await next_heartbeat(alone, 9) is not None
        assert second.stats.rx_packets == 0 and second.stats.rx_bad_signature == 1
        for link in links:
            await link.close()

    run(main())


def test_only_answers_to_our_own_timesync_requests_time_the_round_trip():
    """TIMESYNC answers the vehicle gives another peer's request on the same link (its ts1 is a
    plausible time of ours, as a second controller on this host would send) are not counted."""
    now = [50.0]
    telemetry = Telemetry(1, clock=lambda: now[0])
    vehicle = mavlink2.MAVLink(None, 1, 1)

    def answer(ts1_ns: int) -> bytes:
        return mavlink2.MAVLink_timesync_message(777, ts1_ns).pack(vehicle)

    async def main():
        link = await MavLink.open("udpin:127.0.0.1:0", 255, 191)
        link.on_message(telemetry.handle)
        ours = telemetry.timesync_request(link.mav).ts1
        now[0] += 0.040
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(answer(ours - 10_000_000), link.local_address)  # someone else's, earlier
            await until(lambda: link.stats.rx_packets == 1)
            assert telemetry.round_trip_s is None
            sock.sendto(answer(ours), link.local_address)
            await until(lambda: link.stats.rx_packets == 2)
        assert telemetry.round_trip_s == pytest.approx(0.040)
        await link.close()

    run(main())


def test_accept_unsigned_callback_and_signing_clock(monkeypatch):
    monkeypatch.setattr(link_module, "FLUSH_PERIOD", 0.05)

    async def main():
        link = await MavLink.open(
            "udpin:127.0.0.1:0",
            1,
            1,
            signing_key=KEY,
            accept_unsigned=lambda msg_id: msg_id == HEARTBEAT,
        )
        mav = mavlink2.MAVLink(None, 9, 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(mav.system_time_encode(1, 2).pack(mav), link.local_address)
            await until(lambda: link.stats.rx_unsigned_rejected == 1)
            sock.sendto(packet(custom_mode=8), link.local_address)
            assert not (await next_heartbeat(link, 8)).get_signed()

        link.mav.signing.timestamp = 0  # pymavlink alone would only count packets from here
        await until(lambda: link.mav.signing.timestamp >= signing_now() - 10**5)
        await link.close()

    run(main())


# --- tlog ----------------------------------------------------------------------------------


def test_tlog_has_both_directions_and_no_key(tmp_path, monkeypatch):
    monkeypatch.setattr(link_module, "FLUSH_PERIOD", 0.1)
    path = tmp_path / "flight.tlog"

    async def main():
        server = await MavLink.open("udpin:127.0.0.1:0", 1, 1, tlog_path=path, signing_key=KEY)
        client = await MavLink.open(
            f"udpout:127.0.0.1:{server.local_address[1]}", 255, 191, signing_key=KEY
        )
        await exchange(client, server, 1)
        server.send(heartbeat(server.mav, 2))
        await next_heartbeat(client, 2)
        server.send(server.mav.setup_signing_encode(255, 191, KEY, 0))
        await until(lambda: path.stat().st_size > 0)  # the periodic flush, before close
        await client.close()
        await server.close()

    t0 = time.time()
    run(main())
    t1 = time.time()
    log = mavutil.mavlink_connection(str(path))
    messages = []
    while (msg := log.recv_msg()) is not None:
        messages.append(msg)
    heartbeats = {
        (m.get_srcSystem(), m.custom_mode) for m in messages if m.get_type() == "HEARTBEAT"
    }
    assert {(255, 1), (1, 2)} <= heartbeats
    assert all(t0 - 1 <= m._timestamp <= t1 + 1 for m in messages)
    assert all(m.get_type() != "SETUP_SIGNING" for m in messages)
    assert KEY not in path.read_bytes()


# --- errors --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:foo", "bad connection string 'udpin:foo': expected udpin:HOST:PORT"),
        ("udpout:127.0.0.1:0", "expected udpout:HOST:PORT"),
        ("tcp:host:99999", "expected tcp:HOST:PORT"),
        ("tcpin::5760", "expected tcpin:HOST:PORT"),
        ("zmq:1.2.3.4:5", "expected udpin:, udp: (as udpin:), udpout:, tcp: or tcpin:HOST:PORT"),
        ("/dev/ttyUSB0,fast", "expected /dev/ttyX[,BAUD]"),
        ("serial:/dev/ttyUSB0:12345", "unsupported baud 12345"),
        ("/dev/does-not-exist", "cannot open /dev/does-not-exist: no such file or directory"),
        ("/dev/null", "cannot open /dev/null: not a serial port"),
    ],
)
def test_bad_url_is_a_one_line_link_error(url, expected):
    with pytest.raises(LinkError, match=r"^[^\n]*$") as info:
        run(MavLink.open(url, 1, 1))
    assert expected in str(info.value)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("scheme", ["udpin", "tcpin"])
def test_port_in_use_is_a_link_error(scheme):
    async def main():
        first = await MavLink.open(f"{scheme}:127.0.0.1:0", 1, 1)
        port = first.local_address[1]
        try:
            with pytest.raises(LinkError) as info:
                await MavLink.open(f"{scheme}:127.0.0.1:{port}", 1, 1)
            assert str(info.value) == f"cannot bind 127.0.0.1:{port}: address already in use"
        finally:
            await first.close()

    run(main())


# --- commands --------------------------------------------------------------------------------


def test_a_command_is_resent_every_half_second_until_answered():
    """A vehicle that hears only the sixth ARM still answers within the arming timeout: the
    resends count confirmation up and come at most MAX_RETRY_S apart."""
    arm = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM

    async def main():
        vehicle = await MavLink.open("udpin:127.0.0.1:0", 1, 1)
        # as `mavquad fly`: the vehicle's own system id, the onboard computer's component
        controller = await MavLink.open(f"udpout:127.0.0.1:{vehicle.local_address[1]}", 1, 191)
        telemetry = Telemetry(1)
        controller.on_message(telemetry.handle)
        heard: list[tuple[int, float]] = []  # (confirmation, when)

        async def answer_the_sixth():
            while True:
                msg = await vehicle.recv(1.0)
                if msg is not None and msg.get_type() == "COMMAND_LONG":
                    heard.append((msg.confirmation, time.monotonic()))
                    if len(heard) == 6:
                        vehicle.send(vehicle.mav.command_ack_encode(arm, 0, 0, 0, 1, 191))

        answering = asyncio.create_task(answer_the_sixth())
        result = await command_long(controller, telemetry, arm, (1,), ARM_TIMEOUT_S)
        answering.cancel()
        for link in (vehicle, controller):
            await link.close()
        return result, heard

    result, heard = run(main())
    assert result == mavlink2.MAV_RESULT_ACCEPTED
    assert [confirmation for confirmation, _ in heard] == list(range(6))
    gaps = [b - a for (_, a), (_, b) in itertools.pairwise(heard)]
    assert gaps[0] > FIRST_RETRY_S - 0.05 and min(gaps[1:]) > MAX_RETRY_S - 0.05  # never early
    assert max(gaps) < 1.5 * MAX_RETRY_S  # a loaded host may be late, never a doubling late
