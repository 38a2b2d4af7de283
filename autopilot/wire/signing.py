"""MAVLink 2 message signing with a shared key: the key file, outgoing set-up, incoming checks.

Key file: 32 raw bytes, or 64 hexadecimal characters (surrounding whitespace ignored).
Make one with ``python -c "import secrets; print(secrets.token_hex(32))" > mavlink.key``
and give the same file to both ends of a link.

Timestamps count 10 us units since 2015-01-01 00:00:00 UTC, as the MAVLink spec says.
Outgoing frames carry ``max(wall clock, previous + 1)``, so they increase across restarts.

An incoming frame is checked in this order; the first failure is its reason:

``unsigned``         no signature (a MAVLink 1 frame, or MAVLink 2 without the signed flag)
``bad_signature``    the 48-bit SHA-256 signature does not match the key
``stale_timestamp``  older than :data:`STALE_WINDOW_S` behind the local clock
``replay``           not newer than the last accepted frame of its stream
                     (link id, system id, component id)

Only an accepted frame advances its stream's timestamp. (pymavlink's own check advances it
before comparing the signature, so one forged frame with a far-future timestamp would lock
the real sender out; it is not used here: parsers run without the key.)
"""

from __future__ import annotations

import hashlib
import hmac
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

from autopilot.errors import TetheredError
from autopilot.wire.mavlink import mavlink2

__all__ = ["KEY_BYTES", "STALE_WINDOW_S", "Signing", "SigningError", "load_key", "mavlink_timestamp"]

KEY_BYTES = 32
STALE_WINDOW_S = 60.0
_EPOCH_2015_S = 1420070400.0
_UNITS_PER_S = 100_000  # 10 us
_SIGNATURE_BLOCK = 13  # link id (1), timestamp (6), signature (6)
_MAX_STREAMS = 256


class SigningError(TetheredError, ValueError):
    """A signing key file is missing or malformed."""


def load_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path`` (raw bytes or 64 hex characters); raises SigningError."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningError(f"cannot read signing key {path}: {exc.strerror}") from exc
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningError(f"signing key {path}: expected {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex characters, "
                       f"got {len(data)} bytes")


def mavlink_timestamp(wall_s: float) -> int:
    """The signing timestamp (10 us units since 2015) of Unix time ``wall_s``."""
    return int((wall_s - _EPOCH_2015_S) * _UNITS_PER_S)


class Signing:
    """One link's signing state: signs what its encoder packs, checks what its parsers decode."""

    def __init__(self, key: bytes, link_id: int = 0, wall_clock: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_BYTES:
            raise SigningError(f"a signing key has {KEY_BYTES} bytes, not {len(key)}")
        if not 0 <= link_id <= 255:
            raise SigningError(f"link id {link_id} is outside 0..255")
        self.key = key
        self.link_id = link_id
        self._wall_clock = wall_clock
        self._streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()

    def now(self) -> int:
        return mavlink_timestamp(self._wall_clock())

    def attach(self, mav: mavlink2.MAVLink) -> None:
        """Make ``mav`` sign every frame it packs."""
        mav.signing.secret_key = self.key
        mav.signing.link_id = self.link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = self.now()

    def before_pack(self, mav: mavlink2.MAVLink) -> None:
        """Keep ``mav``'s outgoing timestamp at or after the wall clock (pymavlink adds 1 per frame)."""
        mav.signing.timestamp = max(mav.signing.timestamp, self.now())

    def check(self, frame: bytes | bytearray) -> str | None:
        """None if ``frame`` (one whole MAVLink frame) is properly signed and fresh, else the reason."""
        if len(frame) < 10 + 2 + _SIGNATURE_BLOCK or frame[0] != 0xFD or not frame[2] & 0x01:
            return "unsigned"
        block = frame[-_SIGNATURE_BLOCK:]
        expected = hashlib.sha256(self.key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(block[7:])):
            return "bad_signature"
        timestamp = int.from_bytes(block[1:7], "little")
        if timestamp + STALE_WINDOW_S * _UNITS_PER_S < self.now():
            return "stale_timestamp"
        stream = (block[0], frame[5], frame[6])  # link id, system id, component id
        last = self._streams.get(stream)
        if last is not None and timestamp <= last:
            return "replay"
        self._streams[stream] = timestamp
        self._streams.move_to_end(stream)
        while len(self._streams) > _MAX_STREAMS:
            self._streams.popitem(last=False)
        return None
