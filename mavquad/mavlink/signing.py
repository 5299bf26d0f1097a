"""MAVLink 2 signing: keys, read from a file only its owner can read or made anew; the clock;
and the replay state a process keeps across all its links.

A key file holds the 32-byte secret, raw or as 64 hex digits. It is refused when group or
others may read it, as ssh refuses a private key, because whoever holds it can fly the vehicle.
The key is never printed, logged or written to a tlog.
"""

from __future__ import annotations

import os
import secrets
import stat
import time
from pathlib import Path

KEY_BYTES = 32
_EPOCH_US = 1420070400 * 1_000_000  # 2015-01-01T00:00:00Z, origin of signing timestamps


def signing_now() -> int:
    """Current time in MAVLink signing units (10 us since 2015-01-01)."""
    return (time.time_ns() // 1000 - _EPOCH_US) // 10


SignatureStreams = dict[tuple[int, int, int], int]
"""Replay state: the last verified timestamp of each sender's (link id, system, component),
the key pymavlink uses. One per process, shared by all its signing links, as the signing
spec intends: else a packet captured on one link is a "new stream" on another for a minute."""


class SigningKeyError(ValueError):
    """A key file that is missing, malformed or readable by others."""


def load_key(path: str | Path) -> bytes:
    """The 32-byte secret in `path`; raises SigningKeyError with a one-line reason."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(
            f"signing key {path} is accessible by group or others "
            f"(mode {stat.S_IMODE(mode):o}): chmod 600 {path}"
        )
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(
        f"signing key {path}: expected {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits"
    )


def create_key(path: str | Path) -> Path:
    """Write a new random key (hex) readable only by its owner; refuses to overwrite."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"signing key {path} exists already: not overwritten") from None
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: {exc.strerror}") from None
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(KEY_BYTES) + "\n")
    return path
