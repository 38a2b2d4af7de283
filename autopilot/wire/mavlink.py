"""The MAVLink 2 common dialect as every room uses it, and a socket-free encoder/parser.

The one place that imports pymavlink's dialect: importing it here first sets ``MAVLINK20``,
so pymavlink frames everything as MAVLink 2 whichever module is loaded first.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

__all__ = ["mavlink2", "new_mav"]


def new_mav(system_id: int, component_id: int) -> mavlink2.MAVLink:
    """A MAVLink 2 encoder/parser with no file attached (the caller owns the socket)."""
    mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True  # skip garbage instead of raising
    return mav
