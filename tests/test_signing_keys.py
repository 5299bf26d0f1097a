"""Signing key files: loaded when private, refused with a reason otherwise."""

import os

import pytest

from mavquad.mavlink.signing import SigningKeyError, create_key, load_key


def test_created_key_is_private_and_loads(tmp_path):
    path = create_key(tmp_path / "key")
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert len(load_key(path)) == 32
    with pytest.raises(SigningKeyError, match="exists already"):
        create_key(path)


def test_raw_key_loads(tmp_path):
    path = tmp_path / "raw"
    path.write_bytes(bytes(range(32)))
    path.chmod(0o600)
    assert load_key(path) == bytes(range(32))


@pytest.mark.parametrize(
    ("content", "mode", "message"),
    [
        (b"00" * 32, 0o644, "accessible by group or others"),
        (b"short", 0o600, "expected 32 raw bytes or 64 hex digits"),
        (b"zz" * 32, 0o600, "expected 32 raw bytes"),
    ],
)
def test_bad_key_files_are_refused(tmp_path, content, mode, message):
    path = tmp_path / "key"
    path.write_bytes(content)
    path.chmod(mode)
    with pytest.raises(SigningKeyError, match=message) as info:
        load_key(path)
    assert "\n" not in str(info.value) and "00" * 8 not in str(info.value)


def test_missing_key(tmp_path):
    with pytest.raises(SigningKeyError, match="No such file"):
        load_key(tmp_path / "nope")
