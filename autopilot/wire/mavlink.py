"""The MAVLink 2 common dialect as every room uses it, and a socket-free encoder/parser.

The one place that imports pymavlink's dialect: importing it here first sets ``MAVLINK20``,
so pymavlink frames everything as MAVLink 2 whichever module is loaded first.
"""

from __future__ import annotations

import os
import struct

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

__all__ = ["frame", "mavlink2", "new_mav"]

_HEADER = struct.Struct("<BBBBBBBHB")  # magic, length, incompat, compat, seq, system, component, id (24 bits)
_CRC = struct.Struct("<H")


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
