"""The MAVLink 2 common dialect as every room uses it, and a socket-free encoder/parser.

The one place that imports pymavlink's dialect: importing it here first sets ``MAVLINK20``,
so pymavlink frames everything as MAVLink 2 whichever module is loaded first.
"""

from __future__ import annotations

import operator
import os
import struct
from collections.abc import Callable, Sequence
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

__all__ = ["frame", "mavlink2", "new_mav", "payload_of"]

_HEADER = struct.Struct("<BBBBBBBHB")  # magic, length, incompat, compat, seq, system, component, id (24 bits)
_CRC = struct.Struct("<H")
_SCRATCH = mavlink2.MAVLink(None)  # packs the messages whose payload is not packed here


def new_mav(system_id: int, component_id: int) -> mavlink2.MAVLink:
    """A MAVLink 2 encoder/parser with no file attached (the caller owns the socket)."""
    mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True  # skip garbage instead of raising
    return mav


def frame(msg: mavlink2.MAVLink_message, payload: bytes, seq: int, system_id: int, component_id: int) -> bytes:
    """The unsigned MAVLink 2 frame of ``msg`` around ``payload`` (as packed, trailing zeros stripped).

    What ``msg.pack`` gives for a MAVLink with this ``seq`` and these ids, without packing the
    fields again: a payload packed once can go out on several links, each with its own sequence.
    """
    msg_id = msg.get_msgId()
    header = _HEADER.pack(mavlink2.PROTOCOL_MARKER_V2, len(payload), 0, 0, seq, system_id, component_id,
                          msg_id & 0xFFFF, msg_id >> 16)
    crc = mavlink2.x25crc(header[1:] + payload + bytes((msg.crc_extra,))).crc
    return header + payload + _CRC.pack(crc)


_Getter = Callable[[Any], Sequence[Any]]
_GETTERS: dict[type, _Getter | None] = {}


def _field_getter(cls: type) -> _Getter | None:
    """The wire-order values of a message class's fields, arrays spread (None: it has a string field)."""
    if cls not in _GETTERS:
        _GETTERS[cls] = _make_getter(cls)
    return _GETTERS[cls]


def _make_getter(cls: Any) -> _Getter | None:
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    arrays = {name for name, n in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True) if n}
    if any(types[name] == "char" for name in arrays):
        return None
    names = tuple(cls.ordered_fieldnames)
    if not arrays:
        getter = operator.attrgetter(*names)
        return (lambda msg: (getter(msg),)) if len(names) == 1 else getter

    def values(msg: Any) -> list[Any]:
        out: list[Any] = []
        for name in names:
            if name in arrays:
                out.extend(getattr(msg, name))
            else:
                out.append(getattr(msg, name))
        return out
    return values


def payload_of(msg: mavlink2.MAVLink_message) -> bytes:
    """The MAVLink 2 payload of ``msg`` (trailing zeros stripped), as ``msg.pack`` would frame it.

    Packed straight from the fields, without pymavlink's framing objects; a message with a
    string field (DEBUG_VECT, STATUSTEXT, PARAM_VALUE) goes through ``msg.pack``.
    """
    getter = _field_getter(type(msg))
    if getter is None:
        msg.pack(_SCRATCH)
        return bytes(msg.get_payload())
    payload: bytes = msg.unpacker.pack(*getter(msg))
    return payload[:max(1, len(payload.rstrip(b"\0")))]
