"""Cutting a UDP datagram into MAVLink frames by their headers, before any parser sees it.

A datagram of junk then costs one header check instead of pymavlink's byte-by-byte resync.
"""

from __future__ import annotations

__all__ = ["split_datagram"]

_V1_MAGIC, _V2_MAGIC = 0xFE, 0xFD
_V1_OVERHEAD = 8  # magic, len, seq, sysid, compid, msgid; CRC
_V2_OVERHEAD = 12  # magic, len, incompat, compat, seq, sysid, compid, 3-byte msgid; CRC
_V2_SIGNATURE = 13
_V2_SIGNED = 0x01


def split_datagram(data: bytes) -> tuple[list[bytes], str | None]:
    """The whole MAVLink frames one datagram holds, by their headers (no CRC check here).

    Returns the frames and why the rest was dropped: ``None`` when the frames fill the
    datagram exactly, ``"bad_prefix"`` when a byte that should start a frame does not, and
    ``"truncated"`` when the last frame runs past the end.
    """
    frames: list[bytes] = []
    i, end = 0, len(data)
    while i < end:
        magic = data[i]
        if magic == _V2_MAGIC:
            if end - i < 3:
                return frames, "truncated"
            size = _V2_OVERHEAD + data[i + 1] + (_V2_SIGNATURE if data[i + 2] & _V2_SIGNED else 0)
        elif magic == _V1_MAGIC:
            if end - i < 2:
                return frames, "truncated"
            size = _V1_OVERHEAD + data[i + 1]
        else:
            return frames, "bad_prefix"
        if i + size > end:
            return frames, "truncated"
        frames.append(data[i:i + size])
        i += size
    return frames, None
