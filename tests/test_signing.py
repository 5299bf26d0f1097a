"""MAVLink 2 signing on `mavquad-sitl --signing-key`: real subprocesses and sockets on 127.0.0.1.

An owner holds the key; attackers send from other sockets with the owner's own ids, unsigned,
signed with a wrong key, or replaying the owner's captured packets. Only the owner may arm,
disarm, change the mode or steer, and the key is in nothing the SITL writes.
"""

from __future__ import annotations

from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2
from sitl_harness import HOVER_THRUST, Client, Sender, start, wait_stats

from mavquad.loopback import free_udp_port
from mavquad.mavlink.signing import signing_now

KEY = bytes.fromhex("3a7f0c9e51d24b86a0e7f3c2195d8b64e2a90f1c7b3d5e8a46c1f09b2d7e3a58")
WRONG = bytes.fromhex("c41e8a2f7b9d03e65a1c8f4b2e7d90a36f5b1c8e2d4a7f90b3c6e1d5a8f27b4c")
NEW = bytes.fromhex("9b2e4d7a1c3f5e8b0a6d2c9f4e1b7a3d5c8e0f2a4b6d9c1e3f5a7b8d0c2e4f6a")
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
ARM, SET_MODE = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_CMD_DO_SET_MODE
ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
FORCE = 21196
EXTERNAL, HOLD, LAND = 1, 2, 3  # generic custom_mode


def key_file(folder: Path, key: bytes) -> Path:
    path = folder / f"{key[:4].hex()}.key"
    path.write_text(key.hex() + "\n")
    path.chmod(0o600)
    return path


def signed_by(msg, key: bytes) -> bool:
    """msg, as received, carries a valid MAVLink 2 signature made with key."""
    buf = bytearray(msg.get_msgbuf())
    if buf[0] != 0xFD or not buf[2] & mavlink2.MAVLINK_IFLAG_SIGNED:
        return False
    codec = mavlink2.MAVLink(None)
    codec.signing.secret_key = key
    try:
        codec.decode(buf)
    except mavlink2.MAVError:
        return False
    return True


def attack(sender: Sender) -> int:
    """Everything that would command the vehicle, from sender; returns how many packets."""
    mav = sender.mav
    sender.command(ARM, 1)
    sender.command(ARM, 0, FORCE)
    sender.command(SET_MODE, 1, LAND)
    sender.send(mav.set_mode_encode(1, 1, HOLD))
    sender.actuator(0.0, roll=1.0)
    sender.send(mav.setup_signing_encode(1, 1, list(WRONG), signing_now()))
    sender.send(mav.timesync_encode(0, 1))
    return 7


def offboard(stats: dict) -> dict:
    return stats["links"]["offboard"]


def rejected(stats: dict) -> int:
    """Packets the offboard link dropped for their signature (or the lack of one)."""
    return offboard(stats)["rx_unsigned_rejected"] + offboard(stats)["rx_bad_signature"]


def assert_keys_not_written(paths: list[Path], *keys: bytes) -> None:
    for path in paths:
        data = path.read_bytes()
        for key in keys:
            for form in (key, key.hex().encode(), key.hex().upper().encode()):
                assert form not in data, f"a key is in {path.name}"


def start_signed(tmp_path: Path, *args: str):
    """A SITL signing with KEY and writing tmp_path/stats.json: (sitl, client, stats path)."""
    stats_path = tmp_path / "stats.json"
    key = ("--signing-key", str(key_file(tmp_path, KEY)))
    sitl, client = start(tmp_path, *key, "--stats-file", str(stats_path), *args)
    return sitl, client, stats_path


def test_only_the_key_holder_commands_the_vehicle(tmp_path):
    tlogs = tmp_path / "tlogs"
    sitl, client, stats_path = start_signed(
        tmp_path, "--tlog-dir", str(tlogs), "--log-level", "debug", "--summary-period-s", "1"
    )
    address = client.sitl_address
    owner, unsigned = Sender(address, KEY), Sender(address)
    wrong, replayer = Sender(address, WRONG), Sender(address)
    senders = (owner, unsigned, wrong, replayer)
    try:
        hb = client.wait("HEARTBEAT", timeout=3)
        assert signed_by(hb, KEY) and not signed_by(hb, WRONG)

        # attackers alone: nothing is answered, nothing changes
        since = client.mark()
        sent = attack(unsigned) + attack(wrong)
        stats = wait_stats(stats_path, lambda s: rejected(s) >= sent, client)
        assert offboard(stats)["rx_unsigned_rejected"] == offboard(stats)["rx_bad_signature"] == 7
        assert not stats["armed"] and stats["mode"] == "STANDBY" and stats["accepted"] == {}
        assert "COMMAND_ACK" not in {m.get_type() for m in client.history[since:]}

        # the owner arms and disarms; a replay of its captured ARM does nothing
        since = client.mark()
        arm_packet = owner.command(ARM, 1)
        ack = client.wait("COMMAND_ACK", lambda m: m.command == ARM, since=since)
        assert ack.result == ACCEPTED and signed_by(ack, KEY)
        client.wait("HEARTBEAT", lambda m: m.base_mode & ARMED, since=since)
        since = client.mark()
        owner.command(ARM, 0)
        assert client.wait("COMMAND_ACK", lambda m: m.command == ARM, since=since).result == 0
        client.wait("HEARTBEAT", lambda m: not m.base_mode & ARMED, since=since)
        since = client.mark()
        replayer.send_raw(arm_packet)
        stats = wait_stats(stats_path, lambda s: offboard(s)["rx_replayed"] >= 1, client)
        assert not stats["armed"]
        assert "COMMAND_ACK" not in {m.get_type() for m in client.history[since:]}

        # the owner flies; the attackers try to steer, disarm, land and replay meanwhile
        owner.command(ARM, 1)
        captured: list[bytes] = []

        def fly() -> None:
            captured.append(owner.actuator(HOVER_THRUST + 0.1))
            attack(unsigned)
            attack(wrong)
            replayer.send_raw(captured[max(0, len(captured) - 3)])

        since = client.mark()
        client.wait("LOCAL_POSITION_NED", lambda m: m.z < -0.5, timeout=6, every=fly)
        hb = client.wait("HEARTBEAT", timeout=3, every=fly)
        assert hb.base_mode & ARMED and hb.custom_mode == EXTERNAL
        rolls = [abs(m.roll) for m in client.history[since:] if m.get_type() == "ATTITUDE"]
        assert rolls and max(rolls) < 0.02  # roll=1 setpoints would tip it over at once

        # the owner changes the mode; its SETUP_SIGNING is refused without the flag
        since = client.mark()
        owner.command(SET_MODE, 1, HOLD)
        assert client.wait("COMMAND_ACK", lambda m: m.command == SET_MODE).result == ACCEPTED
        client.wait("HEARTBEAT", lambda m: m.custom_mode == HOLD, since=since)
        owner.send(owner.mav.setup_signing_encode(1, 1, list(NEW), signing_now()))
        text = client.wait("STATUSTEXT", lambda m: "SETUP_SIGNING refused" in m.text)
        assert signed_by(text, KEY)
        stats = wait_stats(stats_path, lambda s: "setup_signing" in s["rejected"], client)
        assert stats["rejected"]["setup_signing"] == {"not_allowed": 1}
        assert stats["accepted"]["command"] == 4 and stats["signing"] is True
        assert offboard(stats)["rx_replayed"] >= 2
    finally:
        for sender in senders:
            sender.close()
        client.close()
        code = sitl.stop()
    assert code == 0, sitl.log()
    assert "Traceback" not in sitl.log()
    assert_keys_not_written([sitl.log_path, stats_path, *tlogs.iterdir()], KEY, WRONG, NEW)


def test_setup_signing_changes_the_key_only_when_allowed(tmp_path):
    tlogs = tmp_path / "tlogs"
    sitl, client, stats_path = start_signed(
        tmp_path, "--allow-setup-signing", "--tlog-dir", str(tlogs)
    )
    address = client.sitl_address
    owner, unsigned, stale = Sender(address, KEY), Sender(address), None
    try:
        unsigned.send(unsigned.mav.setup_signing_encode(1, 1, list(NEW), signing_now()))
        owner.send(owner.mav.setup_signing_encode(1, 1, [0] * 32, signing_now()))
        client.wait("STATUSTEXT", lambda m: "zero key" in m.text)
        owner.send(owner.mav.setup_signing_encode(1, 1, list(NEW), signing_now()))
        client.wait("STATUSTEXT", lambda m: m.text == "Signing key changed")
        client.wait("ATTITUDE", lambda m: signed_by(m, NEW), timeout=2)

        since = client.mark()
        stale = Sender(address, KEY)  # a sender still on the old key
        stale.command(ARM, 1)
        stats = wait_stats(stats_path, lambda s: offboard(s)["rx_bad_signature"] >= 1, client)
        assert not stats["armed"] and offboard(stats)["rx_unsigned_rejected"] == 1
        assert stats["accepted"] == {"setup_signing": 1}
        assert stats["rejected"] == {"setup_signing": {"zero_key": 1}}
        owner.mav.signing.secret_key = NEW  # the owner moves on, its timestamps still rising
        owner.command(ARM, 1)
        ack = client.wait("COMMAND_ACK", lambda m: m.command == ARM, since=since)
        assert ack.result == ACCEPTED and signed_by(ack, NEW)
    finally:
        for sender in (owner, unsigned, stale):
            if sender is not None:
                sender.close()
        client.close()
        code = sitl.stop()
    assert code == 0, sitl.log()
    assert_keys_not_written([sitl.log_path, stats_path, *tlogs.iterdir()], KEY, NEW)


def test_a_packet_captured_on_one_link_is_a_replay_on_the_other(tmp_path):
    """The ground station's signed ARM, captured off the air and sent to the offboard link,
    meets the same replay state there (one per sender's link id, system and component)."""
    gcs_port = free_udp_port()
    gcs_client = Client(gcs_port)
    gcs = ("--gcs", f"udpout:127.0.0.1:{gcs_port}", "--gcs-source-port", "0")
    sitl, client, stats_path = start_signed(tmp_path, *gcs)
    senders = []
    try:
        gcs_client.wait("HEARTBEAT", timeout=3)
        ground_station = Sender(gcs_client.sitl_address, KEY)
        replayer = Sender(client.sitl_address)
        senders += (ground_station, replayer)
        since = client.mark()
        captured = ground_station.command(ARM, 1)
        client.wait("HEARTBEAT", lambda m: m.base_mode & ARMED, since=since)
        ground_station.command(ARM, 0)
        client.wait("HEARTBEAT", lambda m: not m.base_mode & ARMED, since=since)
        since = client.mark()
        replayer.send_raw(captured)
        stats = wait_stats(stats_path, lambda s: offboard(s)["rx_bad_signature"] >= 1, client)
        assert offboard(stats)["rx_replayed"] == 1 and offboard(stats)["rx_packets"] == 0
        assert stats["links"]["gcs"]["rx_packets"] == 2 and stats["accepted"]["command"] == 2
        assert not stats["armed"]
        assert "COMMAND_ACK" not in {m.get_type() for m in client.history[since:]}
    finally:
        for sender in senders:
            sender.close()
        gcs_client.close()
        client.close()
        code = sitl.stop()
    assert code == 0, sitl.log()
