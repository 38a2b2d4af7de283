"""``gcs param list`` and ``gcs param set NAME VALUE`` over the MAVLink parameter protocol.

Values travel as REAL32. A PARAM_SET is answered by a PARAM_VALUE carrying the value now
in force: the old one when the autopilot refused, which then also says why in a STATUSTEXT
``param set refused: ...`` (an unknown name gets only the STATUSTEXT).
"""

from __future__ import annotations

import json
import math
import struct

from rich.console import Console
from rich.table import Table

from autopilot.wire.mavlink import mavlink2
from autopilot.wire.statustext import PARAM_SET_REFUSED
from gcs_cli.exit_codes import Refused, TimedOut, UsageError
from gcs_cli.link import VehicleLink, text_of

__all__ = ["MAX_NAME_LENGTH", "param_list", "param_set"]

M = mavlink2
MAX_NAME_LENGTH = 16  # PARAM_SET.param_id is char[16]
REASON_WAIT_S = 0.5
ATTEMPTS = 3
RETRY_INTERVAL_S = 1.0


def _float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


def param_list(link: VehicleLink, console: Console, wait_s: float, as_json: bool) -> None:
    """Ask for every parameter and print them; TimedOut if some index never came within ``wait_s``."""
    link.send(link.mav.param_request_list_encode(link.system_id, link.component_id))
    values: dict[int, tuple[str, float]] = {}
    count: int | None = None
    deadline = link.clock() + wait_s
    while (count is None or len(values) < count) and (now := link.clock()) < deadline:
        for msg in link.receive(deadline - now):
            if msg.get_type() == "PARAM_VALUE":
                count = int(msg.param_count)
                values[int(msg.param_index)] = (text_of(msg.param_id), float(msg.param_value))
    rows = [values[i] for i in sorted(values)]
    if as_json:
        console.file.write(json.dumps({name: value for name, value in rows}, indent=2) + "\n")
    else:
        table = Table(title=f"vehicle {link.system_id}: {len(rows)} parameters")
        table.add_column("name")
        table.add_column("value", justify="right")
        for name, value in rows:
            table.add_row(name, f"{value:g}")
        console.print(table)
    if count is None or len(values) < count:
        raise TimedOut(f"parameter list incomplete after {wait_s:g} s: {len(values)} of {count or '?'}")


def _await_value(link: VehicleLink, name: str, timeout_s: float) -> float | None:
    """The value of the first PARAM_VALUE for ``name`` within ``timeout_s``, else None."""
    deadline = link.clock() + timeout_s
    while (now := link.clock()) < deadline:
        for msg in link.receive(deadline - now):
            if msg.get_type() == "PARAM_VALUE" and text_of(msg.param_id) == name:
                return float(msg.param_value)
    return None


def param_set(link: VehicleLink, console: Console, name: str, value: float) -> None:
    """Set one parameter; raises Refused (with the autopilot's reason) or TimedOut."""
    if not name or len(name) > MAX_NAME_LENGTH or not name.isascii():
        raise UsageError(f"parameter name {name!r} must be 1..{MAX_NAME_LENGTH} ASCII characters")
    if not math.isfinite(value):
        raise UsageError(f"parameter value {value} is not a finite number")
    wanted = _float32(value)
    reason: str | None = None
    answer: float | None = None
    for _ in range(ATTEMPTS):
        link.send(link.mav.param_set_encode(link.system_id, link.component_id, name.encode("ascii"), value,
                                            M.MAV_PARAM_TYPE_REAL32))
        deadline = link.clock() + RETRY_INTERVAL_S
        while answer is None and reason is None and (now := link.clock()) < deadline:
            for msg in link.receive(deadline - now):
                kind = msg.get_type()
                if kind == "STATUSTEXT" and text_of(msg.text).startswith(PARAM_SET_REFUSED):
                    reason = text_of(msg.text)
                elif kind == "PARAM_VALUE" and text_of(msg.param_id) == name:
                    answer = float(msg.param_value)
        if answer is not None or reason is not None:
            break
    if reason is not None and answer is None:
        answer = _await_value(link, name, REASON_WAIT_S)
    elif reason is None and answer is not None and not math.isclose(answer, wanted, rel_tol=1e-6, abs_tol=1e-12):
        reason = link.await_statustext(lambda text: text.startswith(PARAM_SET_REFUSED), REASON_WAIT_S)
        reason = reason or f"{name} kept: no reason given"
    if reason is not None:
        kept = "" if answer is None else f" ({name} is still {answer:g})"
        raise Refused(f"{reason}{kept}")
    if answer is None:
        raise TimedOut(f"no PARAM_VALUE for {name} after {ATTEMPTS} attempts")
    console.print(f"{name} = {answer:g}")
