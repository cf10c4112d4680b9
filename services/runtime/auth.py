"""Authenticated command path: HMAC-SHA256 tags on ``cmd/safe`` (and operator requests).

Why a signature and not only zenoh's own security: zenoh's TLS/mTLS and user/password
authentication say *who is on a link*, and its access control can deny puts per identity, but
with a router in the path the receiver sees the router's identity, not the sender's
(docs/architecture.md "Zenoh in practice"). A tag over the payload pins the *sender* in
every topology. The tag covers the schema id and the whole payload, which carries ``stamp``
and ``seq``; the bridge refuses a genuine command replayed later because it is stale, older
than, or equal to one it already holds (stamps only move forward).

The key is a file of 32 random bytes in hex (``safefollow keys init DIR``), never in the
repository; services read it from ``runtime.command_key_file``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

from services.runtime.config import ConfigError

TAG_BYTES = 32


def load_key(path: Path) -> bytes:
    try:
        text = path.read_text().strip()
    except OSError as exc:
        raise ConfigError(f"command key file {str(path)!r} cannot be read: {exc}") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ConfigError(f"command key file {str(path)!r} is not hex") from None
    if len(key) < 16:
        raise ConfigError(f"command key file {str(path)!r} holds {len(key)} bytes; need >= 16")
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(
            f"command key file {str(path)!r} is readable by others (mode {oct(mode & 0o777)}); "
            "chmod 600 it"
        )
    return key


def write_key(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_hex(32) + "\n")


class CommandSigner:
    def __init__(self, key: bytes) -> None:
        self._key = key

    def tag(self, schema_id: str, payload: bytes) -> bytes:
        return hmac.new(self._key, schema_id.encode() + b"\x00" + payload, hashlib.sha256).digest()

    def verify(self, schema_id: str, payload: bytes, tag: bytes | None) -> bool:
        if tag is None or len(tag) != TAG_BYTES:
            return False
        return hmac.compare_digest(self.tag(schema_id, payload), tag)
