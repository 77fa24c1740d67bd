"""MAVLink 2 signing keys: loading a key file (32 raw bytes or 64 hex chars)."""

from __future__ import annotations

import string
import time
from pathlib import Path

__all__ = ["SigningKeyError", "load_signing_key", "parse_signing_key", "SIGNING_EPOCH_S", "signing_timestamp_now",
           "enable_signing"]

SIGNING_EPOCH_S = 1420070400
"""MAVLink 2 signing timestamps count 10 µs since 2015-01-01 UTC."""


def signing_timestamp_now() -> int:
    """Current MAVLink 2 signing timestamp (10 µs units since 2015-01-01 UTC)."""
    return int((time.time() - SIGNING_EPOCH_S) * 100_000)


class SigningKeyError(ValueError):
    """A signing key file is missing or malformed."""


def parse_signing_key(data: bytes, source: str = "<key>") -> bytes:
    """32 raw bytes, or 64 hex characters (surrounding whitespace allowed) -> the 32-byte key."""
    if len(data) == 32:
        return bytes(data)
    text = data.strip()
    if len(text) == 64 and all(chr(c) in string.hexdigits for c in text):
        return bytes.fromhex(text.decode("ascii"))
    raise SigningKeyError(f"{source}: expected 32 raw bytes or 64 hex characters, got {len(data)} bytes")


def load_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing key file; :class:`SigningKeyError` with a one-line message."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise SigningKeyError(f"{p}: cannot read signing key: {e.strerror or e}") from None
    return parse_signing_key(data, str(p))


def enable_signing(key: bytes, signer, *verifiers) -> None:
    """MAVLink 2 signing on pymavlink ``MAVLink`` objects: ``signer`` signs what it packs, and
    it and every one of ``verifiers`` accept only frames signed with ``key`` (link id 0,
    timestamps from now)."""
    for m in (signer, *verifiers):
        m.signing.secret_key = key
        m.signing.link_id = 0
        m.signing.timestamp = signing_timestamp_now()
        m.signing.allow_unsigned_callback = None
    signer.signing.sign_outgoing = True
