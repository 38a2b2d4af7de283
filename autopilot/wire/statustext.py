"""STATUSTEXT longer than 50 bytes, split and joined as MAVLink 2 specifies.

A text of up to 50 bytes goes in one message with ``id`` 0. A longer one is split into
50-byte chunks that share a non-zero ``id`` and count up in ``chunk_seq``; the text ends
with the first chunk shorter than 50 bytes (an empty chunk follows a text whose length is
a multiple of 50). Ground stations that predate chunking show each chunk as a line. Text
is sent as ASCII (other characters become ``?``), so no chunk splits a character.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["CHUNK_BYTES", "OFFBOARD_REFUSED", "PARAM_SET_REFUSED", "REFUSAL_PREFIXES", "SETPOINT_REFUSED",
           "TARGET_REFUSED", "StatusTextAssembler", "split"]

CHUNK_BYTES = 50

# How the autopilot's refusals begin ("<prefix>: <reason naming the limit>"); ground stations
# read these to tell a refusal from other news.
TARGET_REFUSED = "target refused"
SETPOINT_REFUSED = "setpoint refused"
OFFBOARD_REFUSED = "offboard refused"
PARAM_SET_REFUSED = "param set refused"
REFUSAL_PREFIXES = (TARGET_REFUSED, SETPOINT_REFUSED, OFFBOARD_REFUSED)  # what refuses a goto


def split(text: str, text_id: int) -> list[tuple[bytes, int, int]]:
    """``(chunk, id, chunk_seq)`` triples for ``text``; ``text_id`` (1..65535) is used if it needs chunks."""
    data = text.encode("ascii", "replace")
    if len(data) <= CHUNK_BYTES:
        return [(data, 0, 0)]
    chunks = [data[i:i + CHUNK_BYTES] for i in range(0, len(data), CHUNK_BYTES)]
    if len(chunks[-1]) == CHUNK_BYTES:
        chunks.append(b"")
    return [(chunk, text_id, seq) for seq, chunk in enumerate(chunks)]


@dataclass
class StatusTextAssembler:
    """Joins chunked STATUSTEXT per (system, component, id); returns each complete text once."""

    _parts: dict[tuple[int, int, int], list[str]] = field(default_factory=dict)

    def add(self, system: int, component: int, text: str, text_id: int, chunk_seq: int) -> str | None:
        text = text.rstrip("\x00")
        if text_id == 0:
            return text
        key = (system, component, text_id)
        parts = self._parts.setdefault(key, [])
        if chunk_seq != len(parts):  # a lost or repeated chunk: start again from this one
            parts.clear()
            if chunk_seq != 0:
                return None
        parts.append(text)
        if len(text.encode("ascii", "replace")) < CHUNK_BYTES:
            del self._parts[key]
            return "".join(parts)
        return None
