"""MAVLink 2 link shared by the SITL and the offboard controller.

A MavLink is one pymavlink codec over one transport (UDP, TCP or serial, see transports.py),
with counters and an optional tlog. Malformed or rejected input is counted, never raised.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import logging
import re
import struct
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.dialects.v20.common import MAVLink_message

from mavquad.mavlink.signing import KEY_BYTES, SignatureStreams, signing_now
from mavquad.mavlink.stats import LinkStats
from mavquad.mavlink.transports import LinkError, Transport, open_transport, os_error, parse_url

__all__ = ["LinkError", "LinkStats", "MavLink"]

logger = logging.getLogger(__name__)

RX_QUEUE_MAX = 10_000  # received messages kept for recv(); the oldest is dropped beyond this
FLUSH_PERIOD = 0.5  # s between tlog flushes (the most a kill -9 can lose)
MAX_RESYNCS = 64  # failed frame candidates tried per datagram; the rest of it counts as junk

_V1, _V2 = 0xFE, 0xFD  # start-of-frame markers
_MAGIC = re.compile(rb"[\xfd\xfe]")
_MAX_FRAME = 280  # MAVLink 2: 10 header + 255 payload + 2 crc + 13 signature
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_SETUP_SIGNING = mavlink2.MAVLINK_MSG_ID_SETUP_SIGNING  # carries the key: never logged
_MESSAGES = mavlink2.mavlink_map  # message id -> class (crc_extra)

# pymavlink logs every signature check at INFO ("new stream", "old timestamp"): per-packet noise
# that an attacker controls; LinkStats counts the same events.
logging.getLogger("pymavlink").setLevel(logging.WARNING)


def _frame_size(buf: bytearray, pos: int) -> int:
    """Length of the frame starting at buf[pos] (_MAX_FRAME while its header is incomplete)."""
    if len(buf) - pos < 3:
        return _MAX_FRAME
    if buf[pos] == _V1:
        return 8 + buf[pos + 1]
    return 12 + buf[pos + 1] + (13 if buf[pos + 2] & _SIGNED else 0)


class _Codec(mavlink2.MAVLink):
    """pymavlink's codec, but a packet's timestamp only counts once its signature is verified.

    pymavlink 2.4.50 records the timestamp before comparing signatures, so a single forged packet
    with a future timestamp would make every genuine packet of that stream look like a replay.
    `replayed` tells whether the last signature checked was ours but its timestamp not new.
    """

    replayed = False

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        digest = hashlib.sha256(self.signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        genuine = hmac.compare_digest(digest, bytes(msgbuf[-6:]))
        verified = genuine and super().check_signature(msgbuf, srcSystem, srcComponent)
        self.replayed = genuine and not verified
        return verified


class MavLink:
    """A MAVLink 2 endpoint; create it with `await MavLink.open(url, sysid, compid)`."""

    def __init__(self, source_system: int, source_component: int) -> None:
        self.mav = _Codec(SimpleNamespace(write=self._write), source_system, source_component)
        self.stats = LinkStats()
        self._queue: deque[MAVLink_message] = deque(maxlen=RX_QUEUE_MAX)
        self._ready = asyncio.Event()
        self._callback: Callable[[MAVLink_message], None] | None = None
        # the first exception the callback raised and not yet taken (`take_callback_error`):
        # its owner must act on it (the flight hands back), not fly on with stale state
        self._callback_error: Exception | None = None
        self._peer: tuple | None = None
        self._transport: Transport | None = None
        self._tlog = None
        self._flusher: asyncio.Task | None = None
        self._closed = False

    @classmethod
    async def open(
        cls,
        url: str,
        source_system: int,
        source_component: int,
        *,
        tlog_path: str | Path | None = None,
        signing_key: bytes | None = None,
        accept_unsigned: Callable[[int], bool] | None = None,
        source_port: int | None = None,
        answer_senders: bool = False,
        signing_link_id: int = 0,
        signature_streams: SignatureStreams | None = None,
        refused_fails: bool = False,
    ) -> MavLink:
        """Open the endpoint named by url; raise LinkError if it cannot be used.

        A udpout with answer_senders=True also replies to the last sender of a good message
        (as PX4 SITL's links do), not only to its fixed target. With a signing key, only a
        verified signed message moves that reply address, and signing_link_id (0..255) tells
        this link's signature stream apart from others of the same system and component.
        signature_streams is the replay state to share with this process's other links (a new
        one of its own if None): a packet verified on any of them is then a replay on all.
        refused_fails: a tcp: whose first connection is refused raises LinkError at once.
        """
        endpoint = parse_url(url)
        if not 1 <= source_system <= 255 or not 0 <= source_component <= 255:
            raise LinkError("source_system must be 1..255 and source_component 0..255")
        if signing_key is not None and len(signing_key) != KEY_BYTES:
            raise LinkError(f"signing_key must be {KEY_BYTES} bytes")
        if not 0 <= signing_link_id <= 255:
            raise LinkError("signing_link_id must be 0..255")
        if source_port is not None and endpoint.kind != "udpout":
            raise LinkError("source_port only applies to udpout:")
        link = cls(source_system, source_component)
        if signing_key is not None:
            link._setup_signing(
                bytes(signing_key), accept_unsigned, signing_link_id, signature_streams
            )
        link._transport = await open_transport(
            endpoint, link._feed, link.stats, source_port, answer_senders, refused_fails
        )
        if tlog_path is not None:
            try:
                link.start_tlog(tlog_path)
            except LinkError:
                await link.close()
                raise
        link._flusher = asyncio.create_task(link._housekeeping())
        return link

    def _setup_signing(
        self,
        key: bytes,
        accept_unsigned: Callable[[int], bool] | None,
        link_id: int,
        streams: SignatureStreams | None,
    ) -> None:
        signing = self.mav.signing
        if streams is not None:
            signing.stream_timestamps = streams
        signing.secret_key, signing.link_id, signing.timestamp = key, link_id, signing_now()
        signing.sign_outgoing = True
        signing.allow_unsigned_callback = lambda _mav, msg_id: bool(
            accept_unsigned is not None and accept_unsigned(msg_id)
        )

    @property
    def signing(self) -> bool:
        """Whether this link signs what it sends and verifies what it receives."""
        return self.mav.signing.secret_key is not None

    def change_signing_key(self, key: bytes, initial_timestamp: int = 0) -> None:
        """Sign and verify with key from now on (SETUP_SIGNING); replay protection carries over.

        initial_timestamp (signing units, 10 us since 2015) only ever moves our clock forward.
        """
        if not self.signing or len(key) != KEY_BYTES:
            raise LinkError("change_signing_key needs a signing link and a 32-byte key")
        signing = self.mav.signing
        signing.secret_key = bytes(key)
        signing.timestamp = max(signing.timestamp, initial_timestamp, signing_now())

    def send(self, msg: MAVLink_message) -> None:
        """Pack msg with our ids (signed if enabled) and send it; transport errors are counted."""
        self.mav.send(msg)

    def _write(self, packet: bytes) -> None:
        """The codec's file.write: hand one packet to the transport and the tlog; never raises."""
        if self._closed or self._transport is None:
            self.stats.tx_dropped_no_peer += 1
        elif self._transport.write(packet, self._peer):
            self.stats.tx_packets += 1
            self._log(packet)

    def _feed(self, buf: bytearray, data: bytes, source: tuple | None, final: bool) -> None:
        """Frame and decode received bytes; buf keeps a partial frame between stream chunks.

        On a frame that fails its CRC we resynchronise one byte after its start marker rather
        than skipping its claimed length (as pymavlink's parser does), so junk that looks like
        a header cannot swallow the good frame behind it. A datagram gets MAX_RESYNCS tries:
        junk made of start markers would otherwise cost a decode attempt per byte.
        """
        stats = self.stats
        stats.rx_bytes += len(data)
        buf += data
        size = len(buf)
        pos, resyncs = 0, 0
        while pos < size:
            match = _MAGIC.search(buf, pos)
            start = match.start() if match else size
            stats.rx_junk_bytes += start - pos
            pos = start
            if pos == size:
                break
            end = pos + _frame_size(buf, pos)
            if end > size and not final:
                break  # wait for the rest of this frame
            if end <= size and self._decode(buf, pos, end, source):
                pos = end
            elif final and (resyncs := resyncs + 1) >= MAX_RESYNCS:
                stats.rx_junk_bytes += size - pos
                pos = size
            else:
                stats.rx_junk_bytes += 1
                pos += 1
        del buf[:pos]

    def _decode(self, buf: bytearray, pos: int, end: int, source: tuple | None) -> bool:
        """Decode the candidate frame buf[pos:end], deliver or count it; False if it was not a
        real frame. The header and the checksum are checked in place, before anything is
        copied or handed to pymavlink (which is slower to say no)."""
        stats = self.stats
        v1 = buf[pos] == _V1
        if not v1 and buf[pos + 2] & ~_SIGNED:
            stats.rx_other_errors += 1  # unknown incompat flag
            return False
        kind = _MESSAGES.get(
            buf[pos + 5] if v1 else buf[pos + 7] | buf[pos + 8] << 8 | buf[pos + 9] << 16
        )
        if kind is None:
            stats.rx_unknown_id += 1
            return False  # no CRC extra to check it with: rescan its bytes
        crc_end = end - 2 - (0 if v1 or not buf[pos + 2] & _SIGNED else 13)
        crc = mcrf4xx(kind.crc_extra.to_bytes(1), mcrf4xx(buf[pos + 1 : crc_end], 0xFFFF))
        if crc != buf[crc_end] | buf[crc_end + 1] << 8:
            stats.rx_bad_crc += 1
            return False
        frame = buf[pos:end]
        try:
            msg = self.mav.decode(frame)
        except mavlink2.MAVError as exc:
            if exc.message != "Invalid signature":  # the CRC passed above: something else
                stats.rx_other_errors += 1
                return False
            if v1:
                stats.rx_mavlink1 += 1
            elif frame[2] & _SIGNED:
                stats.rx_bad_signature += 1
                stats.rx_replayed += self.mav.replayed
            else:
                stats.rx_unsigned_rejected += 1
            return True
        except Exception:
            stats.rx_other_errors += 1
            return False
        if v1:
            stats.rx_mavlink1 += 1
            return True
        stats.rx_packets += 1
        if source is not None and (msg.get_signed() or not self.signing):
            self._peer = source
        self._log(frame)
        if self._callback is not None:
            try:
                self._callback(msg)
            except Exception as exc:
                logger.exception("on_message callback failed on %s", msg.get_type())
                self.stats.callback_errors += 1
                if self._callback_error is None:
                    self._callback_error = exc
            return True
        if len(self._queue) == self._queue.maxlen:
            stats.rx_queue_overflow += 1
        self._queue.append(msg)
        self._ready.set()
        return True

    async def recv(self, timeout: float | None = None) -> MAVLink_message | None:
        """Next good message, or None after timeout seconds (or once the link is closed)."""
        try:
            async with asyncio.timeout(timeout):
                while not self._queue:
                    if self._closed:
                        return None
                    self._ready.clear()
                    await self._ready.wait()
        except TimeoutError:
            return None
        return self._queue.popleft()

    def recv_nowait(self) -> list[MAVLink_message]:
        """All good messages queued now, oldest first."""
        messages = list(self._queue)
        self._queue.clear()
        return messages

    def on_message(self, callback: Callable[[MAVLink_message], None] | None) -> None:
        """Call callback(msg) for each good message as it is parsed, instead of queueing it."""
        self._callback = callback

    def start_tlog(self, tlog_path: str | Path) -> None:
        """Log every packet from now on to tlog_path (appended); LinkError if it cannot be
        opened.  Later than `open`: a controller makes no log before a vehicle answers."""
        try:
            self._tlog = open(tlog_path, "ab")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise os_error("open tlog", str(tlog_path), exc) from None

    def take_callback_error(self) -> Exception | None:
        """The first exception the on_message callback raised since the last call, or None:
        the link only counts and logs it, its owner decides what it means."""
        error, self._callback_error = self._callback_error, None
        return error

    @property
    def peer(self) -> tuple | None:
        """Address of the last sender of a good message (udp, tcp)."""
        return self._peer

    @property
    def local_address(self) -> tuple | None:
        """Bound (host, port) of a udp or tcpin endpoint, e.g. to learn an ephemeral port."""
        return self._transport.local_address if self._transport else None

    def _log(self, packet: bytes | bytearray) -> None:
        if self._tlog is None or int.from_bytes(packet[7:10], "little") == _SETUP_SIGNING:
            return
        try:
            self._tlog.write(struct.pack(">Q", time.time_ns() // 1000) + packet)
        except OSError as exc:
            self._drop_tlog(exc)

    def _drop_tlog(self, exc: OSError) -> None:
        logger.error("tlog disabled: %s", exc)
        with contextlib.suppress(OSError):
            self._tlog.close()
        self._tlog = None

    async def _housekeeping(self) -> None:
        """Flush the tlog to the OS and keep the signing clock at wall time, every FLUSH_PERIOD."""
        signing = self.mav.signing
        while True:
            await asyncio.sleep(FLUSH_PERIOD)
            if self._tlog is not None:
                try:
                    self._tlog.flush()
                except OSError as exc:
                    self._drop_tlog(exc)
            if signing.secret_key is not None:  # pymavlink only adds 1 per packet sent
                signing.timestamp = max(signing.timestamp, signing_now())

    async def close(self) -> None:
        """Stop the flusher, close the transport, flush and close the tlog."""
        if self._closed:
            return
        self._closed = True
        self._ready.set()
        if self._flusher is not None:
            self._flusher.cancel()
            await asyncio.gather(self._flusher, return_exceptions=True)
        if self._transport is not None:
            await self._transport.close()
        if self._tlog is not None:
            try:
                self._tlog.close()
            except OSError as exc:
                logger.error("tlog close failed: %s", exc)
            self._tlog = None
