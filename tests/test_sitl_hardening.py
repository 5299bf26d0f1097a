"""mavquad-sitl against a radio in the open: junk, hostile messages, lost links, restarts, floods.

The property test drives the SITL's receive path in process (the UDP transport's datagram
callback, the link's framing, the server's dispatch); everything else runs the daemon as a
subprocess on 127.0.0.1, as a controller would meet it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
import socket
import subprocess
import sys
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from sitl_harness import HOVER_THRUST, Client, Sender, Sitl, start, wait_stats

from mavquad.core.vehicle import load_vehicle
from mavquad.loopback import ROOT, cpu_s, free_udp_port, sitl_command, sitl_links, spawn
from mavquad.sim.physics import Plant
from sitl.config import SitlConfig
from sitl.server import SitlServer

ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
ARM, SET_MODE = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_CMD_DO_SET_MODE
ACCEPTED, DENIED = mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_DENIED
TEMPORARILY_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
CRITICAL = mavlink2.MAV_STATE_CRITICAL
GENERIC_EXTERNAL, GENERIC_HOLD = 1, 2
PX4_OFFBOARD, PX4_LOITER = 6 << 16, 4 << 16 | 3 << 24
FAILSAFE_TIMEOUT_S = 1.0  # the default --failsafe-timeout-s
CONTROL_PERIOD_S = 0.01  # the default 1 / --rate-hz
# how late a loaded 2-core machine may run a process: the reaction measures 1.010-1.013 s alone
# and beside a busy process, but 1.239 s once in the two-worker suite (a 0.23 s stall of this
# shared host); one that fires early, 0.3 s late or never still fails
SCHEDULING_MARGIN_S = 0.3
FLOOD = ROOT / "tools" / "flood.py"


def statustexts(messages) -> list[str]:
    """STATUSTEXT texts with their chunks (same id, rising chunk_seq) joined."""
    texts, chunks = [], {}
    for m in messages:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id == 0:
            texts.append(m.text)
            continue
        chunks.setdefault(m.id, []).append(m.text)
        if len(m.text) < 50:
            texts.append("".join(chunks.pop(m.id)))
    return texts


def frame(msg, system: int = 42, component: int = 1) -> bytes:
    """msg packed by a fresh codec (sequence 0), so its bytes hold no stray start marker."""
    return msg.pack(mavlink2.MAVLink(None, system, component))


# --- in process: generated frames through the real receive path -------------------------------

INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
HANDLED = (  # what the SITL acts on, plus one it only relays to nobody
    mavlink2.MAVLink_command_long_message,
    mavlink2.MAVLink_command_int_message,
    mavlink2.MAVLink_set_actuator_control_target_message,
    mavlink2.MAVLink_set_attitude_target_message,
    mavlink2.MAVLink_set_mode_message,
    mavlink2.MAVLink_timesync_message,
    mavlink2.MAVLink_ping_message,
    mavlink2.MAVLink_heartbeat_message,
    mavlink2.MAVLink_setup_signing_message,
    mavlink2.MAVLink_param_set_message,
)
FAVOURITES = {  # values that reach deeper than random ones
    "target_system": [0, 1, 1, 7],
    "target_component": [0, 1, 1, 99],
    "command": [400, 176, 21, 22, 510, 511, 512, 520, 31999],
}


def field_values(name: str, kind: str, length: int):
    if kind in ("float", "double"):
        base = st.sampled_from([0.0, 0.5, 1.0, -1.0]) | st.floats(
            width=32 if kind == "float" else 64
        )
    elif kind == "char":
        return st.binary(max_size=length)
    else:
        base = st.integers(*INT_RANGES[kind])
    if name in FAVOURITES:
        base = st.sampled_from(FAVOURITES[name]) | base
    return st.lists(base, min_size=length, max_size=length) if length else base


def messages_of(cls):
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    fields = [
        field_values(name, kind, lengths[name])
        for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True)
    ]
    return st.tuples(*fields).map(lambda args: cls(*args))


messages = st.sampled_from(HANDLED).flatmap(messages_of)
senders = st.tuples(st.sampled_from([255, 1, 42]), st.sampled_from([191, 1, 0]))
valid = st.tuples(messages, senders).map(lambda t: frame(t[0], *t[1]))


def _flip(data: bytes, bit: int) -> bytes:
    buf = bytearray(data)
    buf[bit // 8 % len(buf)] ^= 1 << bit % 8
    return bytes(buf)


def _mavlink1(msg) -> bytes:
    return msg.pack(mavlink2.MAVLink(None, 42, 1), force_mavlink1=True)


unknown_ids = st.tuples(st.integers(0, 255), st.sampled_from([9999, 42_000, 0xFFFFFF])).map(
    lambda t: bytes([0xFD, t[0], 0, 0, 0, 42, 1]) + t[1].to_bytes(3, "little") + bytes(t[0] + 2)
)
one_frame = st.one_of(
    st.binary(max_size=600),
    valid,
    valid.flatmap(lambda f: st.integers(1, len(f) - 1).map(lambda n: f[:n])),  # truncated
    st.tuples(valid, st.binary(min_size=1, max_size=300)).map(lambda t: t[0] + t[1]),  # long
    st.tuples(valid, st.integers(0, 8 * 300)).map(lambda t: _flip(*t)),  # bit flipped
    valid.map(lambda f: f[:-1] + bytes([f[-1] ^ 0x5A])),  # wrong CRC
    messages.filter(lambda m: m.id < 256).map(_mavlink1),
    unknown_ids,
)
datagrams = st.lists(st.lists(one_frame, min_size=1, max_size=3).map(b"".join), max_size=6)


class _Errors(logging.Handler):
    """Collects ERROR records: the daemon's safety nets log what they caught."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture(scope="module")
def inproc():
    """A generic-profile SitlServer with its links open but its loops not running."""
    loop = asyncio.new_event_loop()
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # where replies go, unread
    sink.bind(("127.0.0.1", 0))
    config = SitlConfig(
        offboard=f"udpout:127.0.0.1:{sink.getsockname()[1]}", offboard_source_port=0, gcs="none"
    )
    server = SitlServer(config, load_vehicle("default"))
    loop.run_until_complete(server.open_links())
    errors = _Errors()
    for name in ("sitl", "mavquad.mavlink.link"):
        logging.getLogger(name).addHandler(errors)
    yield server, errors, sink.getsockname()
    for name in ("sitl", "mavquad.mavlink.link"):
        logging.getLogger(name).removeHandler(errors)
    loop.run_until_complete(server.close())
    loop.close()
    sink.close()


def expected_rotor_command(server, controls) -> list[float]:
    sim = server.sim
    plant = Plant(sim.vehicle)
    plant.command_rotor_thrusts(sim.mixer.saturate(sim.mixer.denormalize(controls))[0])
    return plant.rotor_speed_command_radps


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(data=datagrams)
def test_generated_frames_never_break_the_receive_path(inproc, data):
    server, errors, peer = inproc
    udp = server.links["offboard"]._transport  # the socket's datagram callback
    for datagram in data:
        udp.datagram_received(datagram, peer)
    assert not errors.records, [r.getMessage() for r in errors.records]
    assert "handler_errors" not in server.counters.events
    assert all(math.isfinite(v) for v in server.sim.plant.x)
    assert all(math.isfinite(v) for v in server.sim.plant.rotor_speed_radps)

    # a good controller takes the vehicle back: arm, stream, EXTERNAL, and its setpoint is flown
    owner = mavlink2.MAVLink(None, 255, 191)
    accepted = server.counters.accepted.get("setpoint", 0)
    controls = [0.05, -0.05, 0.0, 0.55]
    for msg in (
        owner.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0),
        owner.set_actuator_control_target_encode(0, 0, 1, 1, [0.0, 0.0, 0.0, 0.5] + [0.0] * 4),
        owner.command_long_encode(1, 1, SET_MODE, 0, 1, GENERIC_EXTERNAL, 0, 0, 0, 0, 0),
        owner.set_actuator_control_target_encode(0, 0, 1, 1, controls + [0.0] * 4),
    ):
        udp.datagram_received(msg.pack(owner), peer)
    commander = server.sim.commander
    assert commander.armed and commander.mode.value == "external"
    assert server.counters.accepted["setpoint"] == accepted + 2
    assert server.sim.plant.rotor_speed_command_radps == pytest.approx(
        expected_rotor_command(server, controls)
    )


# --- one shared SITL: bad input is refused, counted, reported -----------------------------------


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    folder = tmp_path_factory.mktemp("shared")
    stats = folder / "stats.json"
    sitl, client = start(folder, "--stats-file", str(stats), "--summary-period-s", "1")
    yield sitl, client, stats
    client.close()
    assert sitl.stop() == 0, sitl.log()


def test_each_kind_of_bad_input_is_refused_counted_and_reported(shared):
    sitl, client, stats_path = shared
    raw = Sender(client.sitl_address, system=66, component=1)
    mav = raw.mav
    good = frame(mav.command_long_encode(7, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    bad_crc = bytearray(frame(mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)))
    bad_crc[-1] ^= 0xFF
    inputs = [
        b"hello, junk\x00\x01",  # random bytes
        good[:20],  # truncated
        b"\x00" * 5000 + frame(mav.set_actuator_control_target_encode(0, 0, 9, 1, [0.0] * 8)),
        bytes(bad_crc),
        frame(mav.heartbeat_encode(2, 12, 0, 0, 4))[1:],  # its start marker lost
        _mavlink1(mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)),
        bytes([0xFD, 4, 0, 0, 0, 66, 1]) + (9999).to_bytes(3, "little") + b"\x01" * 6,
        good,  # valid, for system 7
        frame(mav.command_long_encode(1, 99, ARM, 0, 1, 0, 0, 0, 0, 0, 0)),  # for component 99
        frame(mav.set_actuator_control_target_encode(0, 0, 7, 1, [0.0] * 8)),
        frame(mav.command_long_encode(1, 1, ARM, 0, math.nan, 0, 0, 0, 0, 0, 0)),
        frame(mav.command_long_encode(1, 1, SET_MODE, 0, math.inf, 1, 0, 0, 0, 0, 0)),
        frame(mav.command_long_encode(1, 1, ARM, 0, 2, 0, 0, 0, 0, 0, 0)),
        frame(mav.command_long_encode(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 1e6)),  # takeoff 1000 km
        frame(mav.set_actuator_control_target_encode(0, 0, 1, 1, [math.nan, 0, 0, 0.5] + [0] * 4)),
        frame(mav.set_actuator_control_target_encode(0, 0, 1, 1, [0, 0, 0, 1.5] + [0] * 4)),
        frame(mav.set_attitude_target_encode(0, 1, 1, 0b111, [2.0, 0, 0, 0], 0, 0, 0, 0.5)),
    ]
    since = client.mark()
    for data in inputs:
        raw.send_raw(data)
    expected = {
        "command": {"nan": 2, "other_target": 2, "range": 2},
        "setpoint": {"nan": 1, "other_target": 2, "range": 1, "wrong_message": 1},
    }
    stats = wait_stats(
        stats_path, lambda s: all(s["rejected"].get(k) == v for k, v in expected.items()), client
    )
    link = stats["links"]["offboard"]
    assert link["rx_bad_crc"] >= 1 and link["rx_mavlink1"] == 1 and link["rx_unknown_id"] >= 1
    assert link["rx_junk_bytes"] >= 5000 + 13
    assert not stats["armed"] and stats["mode"] == "STANDBY" and stats["events"] == {}

    # told: STATUSTEXT per kind, at most once a second; the summary log line has them too
    line = "Rejected commands: nan=2 other_target=2 range=2"
    client.wait("STATUSTEXT", lambda m: line in statustexts(client.history[since:]), since=since)
    texts = statustexts(client.history[since:])
    assert "Rejected setpoints: nan=1 other_target=2 range=1 wrong_message=1" in texts
    assert any(
        t.startswith("Link offboard rejected: bad_crc=") and "mavlink1=1" in t for t in texts
    )
    client.wait("HEARTBEAT", lambda m: "command nan=2 other_target=2 range=2" in sitl.log())
    # and still alive: telemetry flows, commands are answered, nothing was armed
    ack = client.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack.result == ACCEPTED
    hb = client.wait("HEARTBEAT", timeout=3)
    assert not hb.base_mode & ARMED
    client.wait("ATTITUDE", timeout=1)
    raw.close()


def test_timesync_is_answered_as_px4_does(shared):
    _, client, _ = shared
    since = client.mark()
    client.mav.timesync_send(5, 42)  # a response (tc1 != 0): not answered
    client.mav.timesync_send(0, 43)
    reply = client.wait("TIMESYNC", lambda m: m.ts1 == 43, since=since, timeout=2)
    attitude = client.wait("ATTITUDE", since=since)
    assert abs(reply.tc1 / 1e6 - attitude.time_boot_ms) < 50  # ns, the time_boot_ms clock
    client.mav.timesync_send(0, 44)
    later = client.wait("TIMESYNC", lambda m: m.ts1 == 44, since=since, timeout=2)
    assert later.tc1 > reply.tc1
    assert all(m.ts1 != 42 for m in client.history[since:] if m.get_type() == "TIMESYNC")


def test_setup_signing_is_refused_without_a_key(shared):
    _, client, stats_path = shared
    since = client.mark()
    client.mav.setup_signing_send(1, 1, list(range(32)), 0)
    text = "SETUP_SIGNING refused: this vehicle has no signing key"
    client.wait("STATUSTEXT", lambda m: text in statustexts(client.history[since:]), since=since)
    stats = wait_stats(stats_path, lambda s: "setup_signing" in s["rejected"], client)
    assert stats["rejected"]["setup_signing"] == {"no_key": 1} and not stats["signing"]


# --- failsafe: on time, visible, and resumable as documented -------------------------------------


def bad_setpoints(client: Client) -> None:
    """What a confused controller might send: none of it may refresh the stream."""
    mav = client.mav
    mav.set_actuator_control_target_send(0, 0, 1, 1, [math.nan, 0, 0, 0.6] + [0] * 4)
    mav.set_actuator_control_target_send(0, 0, 1, 1, [0, 0, 0, 1.5] + [0] * 4)


def test_failsafe_fires_on_time_while_bad_setpoints_keep_coming(tmp_path):
    sitl, client = start(tmp_path)
    last_good = [0.0]

    def good() -> None:
        client.mav.set_actuator_control_target_send(
            0, 0, 1, 1, [0, 0, 0, HOVER_THRUST + 0.1] + [0] * 4
        )
        last_good[0] = time.monotonic()

    try:
        assert client.command(ARM, 1).result == ACCEPTED
        client.wait("LOCAL_POSITION_NED", lambda m: m.z < -0.2, timeout=4, every=good)
        climbing = client.wait("LOCAL_POSITION_NED", every=good)
        since = client.mark()
        hold = client.wait(
            "HEARTBEAT",
            lambda m: m.system_status == CRITICAL,
            timeout=3,
            every=lambda: bad_setpoints(client),
        )
        reaction_s = time.monotonic() - last_good[0]
        assert hold.custom_mode == GENERIC_HOLD and hold.base_mode & ARMED
        assert (
            FAILSAFE_TIMEOUT_S - 0.05
            < reaction_s
            < FAILSAFE_TIMEOUT_S + CONTROL_PERIOD_S + SCHEDULING_MARGIN_S
        )
        # the last good setpoint held meanwhile: it kept climbing on it
        before = [m for m in client.history[since:] if m.get_type() == "LOCAL_POSITION_NED"]
        assert before[-1].z < climbing.z - 0.1
        text = next(t for t in statustexts(client.history[since:]) if t.startswith("Failsafe"))
        assert text == "Failsafe: setpoint stream lost, holding position"
        # generic: a valid stream takes over again
        back = client.wait("HEARTBEAT", lambda m: m.custom_mode == GENERIC_EXTERNAL, every=good)
        assert back.system_status == mavlink2.MAV_STATE_ACTIVE
        assert "Setpoints are back: external control resumed" in statustexts(client.history[since:])
    finally:
        client.close()
        assert sitl.stop() == 0, sitl.log()
    print(f"real-time failsafe after {reaction_s:.3f} s without a valid setpoint")


def test_lockstep_failsafe_runs_on_the_wall_clock(tmp_path):
    sitl, client = start(tmp_path, "--lockstep")
    sent = [0.0]

    def echo() -> None:
        tick = max(
            (m.time_boot_ms for m in client.history[-50:] if m.get_type() == "ATTITUDE"), default=0
        )
        client.mav.set_actuator_control_target_send(
            tick * 1000, 0, 1, 1, [0, 0, 0, HOVER_THRUST + 0.05] + [0] * 4
        )
        sent[0] = time.monotonic()

    try:
        assert client.command(ARM, 1).result == ACCEPTED
        client.wait(
            "LOCAL_POSITION_NED", lambda m: m.z < -0.1, timeout=5, every=echo, every_s=0.005
        )
        since = client.mark()
        hold = client.wait("HEARTBEAT", lambda m: m.system_status == CRITICAL, timeout=3)
        reaction_s = time.monotonic() - sent[0]
        assert hold.custom_mode == GENERIC_HOLD
        assert (
            FAILSAFE_TIMEOUT_S - 0.05
            < reaction_s
            < FAILSAFE_TIMEOUT_S + CONTROL_PERIOD_S + SCHEDULING_MARGIN_S
        )
        assert any(t.startswith("Failsafe") for t in statustexts(client.history[since:]))
        client.wait(
            "HEARTBEAT", lambda m: m.custom_mode == GENERIC_EXTERNAL, every=echo, every_s=0.005
        )
    finally:
        client.close()
        assert sitl.stop() == 0, sitl.log()
    print(f"lockstep failsafe after {reaction_s:.3f} s of wall time without a setpoint")


def test_lockstep_time_runs_for_a_controller_that_heartbeats_but_streams_nothing_yet(tmp_path):
    """A controller that heartbeats from the SITL's first second but sends no setpoint yet
    waits for the vehicle's estimate: time runs on after the lockstep timeout (it stood still,
    and `mavquad fly` waited 120 s for a position estimate under load in CI)."""
    sitl, client = start(tmp_path, "--lockstep")

    def heartbeat() -> None:
        client.mav.heartbeat_send(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4)

    try:
        heartbeat()
        first = client.wait("ATTITUDE", every=heartbeat, every_s=0.5)
        # time runs on: over a second of it within 10 s of wall time (stood still: none)
        later = first.time_boot_ms + 1000
        client.wait("ATTITUDE", lambda m: m.time_boot_ms > later, 10.0, None, heartbeat, 0.5)
    finally:
        client.close()
        assert sitl.stop() == 0, sitl.log()


def test_lockstep_waits_for_a_controller_whose_heartbeats_still_come(tmp_path):
    """Issue 15: in EXTERNAL, a 2.5 s pause in the setpoints of a controller that still sends
    its HEARTBEAT (a loaded host) neither runs time on nor fails safe; once its heartbeats stop
    too, the vehicle fails safe (CONTROLLER_ALIVE_S, 3 s, after the last one)."""
    sitl, client = start(tmp_path, "--lockstep")
    last_tick = [0]

    def echo() -> None:
        ticks = [m.time_boot_ms for m in client.history[-50:] if m.get_type() == "ATTITUDE"]
        last_tick[0] = max(ticks, default=0)
        client.mav.set_actuator_control_target_send(
            last_tick[0] * 1000, 0, 1, 1, [0, 0, 0, HOVER_THRUST + 0.05] + [0] * 4
        )

    def heartbeat() -> None:
        client.mav.heartbeat_send(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4)

    try:
        assert client.command(ARM, 1).result == ACCEPTED
        client.wait(
            "LOCAL_POSITION_NED", lambda m: m.z < -0.1, timeout=5, every=echo, every_s=0.005
        )
        heartbeat()
        paused = client.collect(2.5, every=heartbeat, every_s=0.5)  # no setpoints
        ticks = [m.time_boot_ms for m in paused if m.get_type() == "ATTITUDE"]
        assert all(t <= last_tick[0] + 10 for t in ticks), ticks[-3:]  # time waited
        beats = [m for m in paused if m.get_type() == "HEARTBEAT"]
        assert beats and not [m for m in beats if m.system_status == CRITICAL]
        since = client.mark()
        started = time.monotonic()
        hold = client.wait("HEARTBEAT", lambda m: m.system_status == CRITICAL, timeout=6)
        assert hold.custom_mode == GENERIC_HOLD
        assert time.monotonic() - started < 4.0  # 3 s after the last heartbeat, 0.5 s before
        assert any(t.startswith("Failsafe") for t in statustexts(client.history[since:]))
    finally:
        client.close()
        assert sitl.stop() == 0, sitl.log()


def test_px4_needs_a_new_offboard_switch_after_a_failsafe(tmp_path):
    sitl, client = start(tmp_path, "--profile", "px4")
    mav = client.mav

    def level(thrust: float = HOVER_THRUST + 0.1, q=(1.0, 0.0, 0.0, 0.0)) -> None:
        mav.set_attitude_target_send(0, 1, 1, 0b111, list(q), 0, 0, 0, thrust)

    try:
        client.collect(1.2, every=level)
        assert client.command(SET_MODE, 1, 6).result == ACCEPTED
        assert client.command(ARM, 1).result == ACCEPTED
        client.wait("LOCAL_POSITION_NED", lambda m: m.z < -0.3, timeout=4, every=level)
        since = client.mark()
        level(q=(0.9, 0.0, 0.0, 0.0))  # not a unit quaternion
        client.wait("HEARTBEAT", lambda m: m.custom_mode == PX4_LOITER, timeout=3)
        assert "Rejected setpoints: quaternion=1" in statustexts(client.history[since:])
        messages = client.collect(1.5, every=level)  # streaming again is not enough on px4
        assert {m.custom_mode for m in messages if m.get_type() == "HEARTBEAT"} == {PX4_LOITER}
        # the switch, once the stream is a second old on the SITL's clock (which a loaded host
        # can hold back: a two-worker suite run was refused at 1.5 s of wall time once)
        deadline = time.monotonic() + 5.0
        while (result := client.command(SET_MODE, 1, 6).result) != ACCEPTED:
            assert result == TEMPORARILY_REJECTED and time.monotonic() < deadline
            client.collect(0.2, every=level)
        client.wait("HEARTBEAT", lambda m: m.custom_mode == PX4_OFFBOARD, every=level)
    finally:
        client.close()
        assert sitl.stop() == 0, sitl.log()


# --- a restart looks like one --------------------------------------------------------------------


def test_a_restarted_sitl_starts_from_zero_and_goes_quiet_meanwhile(tmp_path):
    client = Client(free_udp_port())
    source_port = free_udp_port()
    args = sitl_links(client.conn.port.getsockname()[1], source_port)
    first = Sitl(args, tmp_path / "first.log")
    try:
        client.wait("ATTITUDE", lambda m: m.time_boot_ms >= 1500, timeout=15)
        assert first.stop(signal.SIGKILL) == -signal.SIGKILL
        client.drain()  # what it sent before it died, still queued here on a loaded host
        quiet = client.collect(1.2)
        assert not quiet, {m.get_type() for m in quiet}  # no heartbeat, nothing
        since = client.mark()
        second = Sitl(args, tmp_path / "second.log")
        try:
            attitude = client.wait("ATTITUDE", timeout=15, since=since)
            assert attitude.time_boot_ms < 200
            client.wait("HEARTBEAT", since=since)
            assert client.sitl_address[1] == source_port
        finally:
            assert second.stop() == 0
    finally:
        client.close()


# --- under a flood -------------------------------------------------------------------------------


@pytest.mark.alone  # the flood and the SITL parsing it take both cores
def test_a_flood_of_junk_leaves_telemetry_and_commands_working(tmp_path):
    stats_path = tmp_path / "stats.json"
    sitl, client = start(tmp_path, "--stats-file", str(stats_path), "--log-level", "warning")
    duration_s, rate = 3.0, 12_000
    try:
        host, port = client.sitl_address
        flood = subprocess.Popen(
            [sys.executable, str(FLOOD), f"{host}:{port}", "--rate", str(rate)]
            + ["--seconds", str(duration_s), "--json"],
            stdout=subprocess.PIPE,
            text=True,
        )
        cpu0, wall0 = cpu_s(sitl.proc.pid), time.monotonic()
        requests = []

        def probe() -> None:
            requests.append(time.monotonic_ns())
            client.mav.timesync_send(0, requests[-1])

        messages = client.collect(duration_s, every=probe, every_s=0.1)
        cpu_share = (cpu_s(sitl.proc.pid) - cpu0) / (time.monotonic() - wall0)
        while flood.poll() is None:  # keep receiving until the flood is over
            client.pump(0.05)
        flooded = json.loads(flood.communicate(timeout=30)[0])
        assert flooded["rate_achieved"] >= 10_000
        attitude = sum(m.get_type() == "ATTITUDE" for m in messages) / duration_s
        assert attitude > 70  # of 100 per second
        answered = {m.ts1 for m in messages if m.get_type() == "TIMESYNC"} & set(requests)
        # The SITL gets 80-88 % of a core here (the flooder takes the other), short of the
        # flood's pace: the kernel drops what it cannot read in time, good datagrams with the
        # junk. 80-93 % of the requests were answered, 60-93 % before the link checked frames
        # in place (CI saw 67 %).
        assert len(answered) >= 0.6 * len(requests)
        assert client.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 148).result == ACCEPTED
        stats = wait_stats(stats_path, lambda s: s["accepted"].get("command") == 1, client)
        assert stats["accepted"] == {"command": 1} and not stats["armed"]
        assert stats["links"]["offboard"]["rx_bad_crc"] > 0
        assert stats["mode"] == "STANDBY" and set(stats["events"]) <= {"texts_suppressed"}
    finally:
        client.close()
        assert sitl.stop() == 0, sitl.log()
    print(
        f"flood {flooded['rate_achieved']:.0f}/s: SITL cpu {100 * cpu_share:.0f}% of a core, "
        f"ATTITUDE {attitude:.0f}/s, TIMESYNC answered {len(answered)}/{len(requests)}"
    )


# --- bad configuration: one line, non-zero, no traceback ------------------------------------------

BAD_CONFIGURATIONS = {
    "unresolvable": (["--offboard", "udpout:no-such-host.invalid:14540"], "cannot resolve"),
    "unreachable": (["--offboard", "udpout:255.255.255.255:14540"], "cannot reach"),
    "tcp unresolvable": (["--gcs", "tcp:no-such-host.invalid:5760"], "cannot resolve"),
    "short key": (["--signing-key", "{short}"], "expected 32 raw bytes or 64 hex digits"),
    "readable key": (["--signing-key", "{readable}"], "accessible by group or others"),
    "missing key": (["--signing-key", "{missing}"], "No such file or directory"),
    "setup signing without key": (["--allow-setup-signing"], "allow_setup_signing needs"),
    "stats file": (["--stats-file", "{missing}/stats.json"], "cannot write stats file"),
}


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory):
    """Every bad configuration started at once (they only import and exit): name -> result."""
    folder = tmp_path_factory.mktemp("bad")
    (folder / "short.key").write_bytes(b"0123456789")
    (folder / "readable.key").write_bytes(bytes(32))
    (folder / "short.key").chmod(0o600)
    (folder / "readable.key").chmod(0o644)
    paths = {name: str(folder / f"{name}.key") for name in ("short", "readable", "missing")}
    procs = {}
    for name, (args, _) in BAD_CONFIGURATIONS.items():
        argv = [a.format(**paths) for a in args]
        procs[name] = spawn(
            sitl_command(*sitl_links(free_udp_port()), *argv), stderr=subprocess.PIPE, text=True
        )
    return {name: (p.wait(30), p.stderr.read()) for name, p in procs.items()}


@pytest.mark.parametrize("name", list(BAD_CONFIGURATIONS))
def test_bad_configuration_is_one_line_and_a_nonzero_exit(bad_runs, name):
    code, stderr = bad_runs[name]
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    assert lines[0].startswith("mavquad-sitl: error: ")
    assert BAD_CONFIGURATIONS[name][1] in lines[0]
