"""``gcs mission upload FILE`` (a QGroundControl ``.plan``) and ``gcs mission start``.

A ``.plan`` file is JSON: ``{"fileType": "Plan", "version": 1, "mission": {"items": [...],
...}, "geoFence": {...}, "rallyPoints": {...}}``. Each mission item of ``"type":
"SimpleItem"`` has ``command``, ``frame``, ``params`` (seven numbers or null, MAVLink's
param1..7: latitude and longitude in degrees, altitude in m) and ``autoContinue``; it goes up
as a MISSION_ITEM_INT. Complex items (surveys, corridor scans) are refused: QGroundControl
expands them into many waypoints, which a planar vehicle cannot fly. Geofence polygons and
rally points are refused too (the autopilot has neither).

The upload runs the MAVLink mission protocol from the ground station's side: MISSION_COUNT
(re-sent until the first request comes), then each MISSION_REQUEST_INT is answered with its
item until the MISSION_ACK. A refusal prints the autopilot's STATUSTEXT reason (exit 3).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console

from autopilot.wire.mavlink import mavlink2
from gcs_cli.exit_codes import Refused, TimedOut, UsageError
from gcs_cli.link import VehicleLink, text_of

__all__ = ["PlanItem", "load_plan", "start", "upload"]

M = mavlink2
COUNT_INTERVAL_S = 0.5  # MISSION_COUNT re-sent this often until the first request
IDLE_TIMEOUT_S = 3.0  # no request or ack from the vehicle for this long: give up
REASON_WAIT_S = 0.5
_LOCAL_FRAMES = (M.MAV_FRAME_LOCAL_NED,)


@dataclass(frozen=True)
class PlanItem:
    """One mission item as MISSION_ITEM_INT carries it."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    autocontinue: int


def _number(value: Any, where: str) -> float:
    if value is None:
        return math.nan  # QGroundControl writes null for "no value"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UsageError(f"{where}: {value!r} is not a number")
    return float(value)


def load_plan(path: Path) -> list[PlanItem]:
    """The mission items of a QGroundControl ``.plan`` file; UsageError naming the problem."""
    try:
        plan = json.loads(path.read_text())
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path} is not JSON: {exc}") from exc
    if not isinstance(plan, dict) or plan.get("fileType") != "Plan":
        raise UsageError(f"{path} is not a QGroundControl plan (no \"fileType\": \"Plan\")")
    mission = plan.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise UsageError(f"{path}: no mission.items list")
    if (plan.get("geoFence") or {}).get("polygons") or (plan.get("geoFence") or {}).get("circles"):
        raise UsageError(f"{path}: geofences are not supported (the planar vehicle has none)")
    if (plan.get("rallyPoints") or {}).get("points"):
        raise UsageError(f"{path}: rally points are not supported (the planar vehicle has none)")
    items = []
    for i, raw in enumerate(mission["items"]):
        where = f"{path}: mission item {i}"
        if not isinstance(raw, dict) or raw.get("type") != "SimpleItem":
            kind = raw.get("type") if isinstance(raw, dict) else raw
            raise UsageError(f"{where}: type {kind!r} is not supported (SimpleItem only; complex items expand "
                             "into many waypoints a planar vehicle cannot fly)")
        params = raw.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise UsageError(f"{where}: params must be a list of 7 numbers")
        p = [_number(v, f"{where} param{k + 1}") for k, v in enumerate(params)]
        command, frame = int(_number(raw.get("command"), f"{where} command")), \
            int(_number(raw.get("frame"), f"{where} frame"))
        scale = 1e4 if frame in _LOCAL_FRAMES else 1e7
        if not (math.isfinite(p[4]) and math.isfinite(p[5])):
            p[4] = p[5] = 0.0  # no position (RTL): zero, as QGroundControl sends it
        items.append(PlanItem(command, frame, (p[0], p[1], p[2], p[3]), int(round(p[4] * scale)),
                              int(round(p[5] * scale)), p[6], int(bool(raw.get("autoContinue", True)))))
    if not items:
        raise UsageError(f"{path}: the mission has no items")
    return items


def upload(link: VehicleLink, items: list[PlanItem], console: Console) -> None:
    """Upload ``items`` with the mission protocol; raises Refused or TimedOut."""
    target = (link.system_id, link.component_id)
    count = link.mav.mission_count_encode(*target, len(items), M.MAV_MISSION_TYPE_MISSION)
    link.send(count)
    next_count_s = link.clock() + COUNT_INTERVAL_S
    heard_s = link.clock()
    requested = False
    texts: list[str] = []
    while True:
        now = link.clock()
        if now - heard_s > IDLE_TIMEOUT_S:
            raise TimedOut(f"mission upload: no answer from the vehicle for {IDLE_TIMEOUT_S:g} s")
        if not requested and now >= next_count_s:
            link.send(count)
            next_count_s = now + COUNT_INTERVAL_S
        for msg in link.receive(0.1):
            kind = msg.get_type()
            if kind == "STATUSTEXT" and "mission" in text_of(msg.text):
                texts.append(text_of(msg.text))
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and msg.mission_type == M.MAV_MISSION_TYPE_MISSION:
                requested, heard_s = True, link.clock()
                if not 0 <= msg.seq < len(items):
                    continue
                it = items[msg.seq]
                link.send(link.mav.mission_item_int_encode(*target, msg.seq, it.frame, it.command, 0,
                                                           it.autocontinue, *it.params, it.x, it.y, it.z,
                                                           M.MAV_MISSION_TYPE_MISSION))
            elif kind == "MISSION_ACK" and msg.mission_type == M.MAV_MISSION_TYPE_MISSION:
                if msg.type == M.MAV_MISSION_ACCEPTED:
                    console.print(f"vehicle {link.system_id}: mission of {len(items)} items accepted")
                    return
                reason = texts[-1] if texts else link.await_statustext(lambda text: "mission" in text, REASON_WAIT_S)
                raise Refused(f"mission refused (MAV_MISSION_RESULT {msg.type}): {reason or 'no reason given'}")


def start(link: VehicleLink, console: Console, first: int) -> None:
    """MAV_CMD_MISSION_START from item ``first``; raises Refused or TimedOut."""
    texts: list[str] = []
    result = link.run_command(M.MAV_CMD_MISSION_START, (float(first), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                              on_message=lambda m: texts.append(text_of(m.text)) if m.get_type() == "STATUSTEXT"
                              else None)
    if result != M.MAV_RESULT_ACCEPTED:
        reason = next((t for t in texts if "mission" in t), None) or \
            link.await_statustext(lambda text: "mission" in text, REASON_WAIT_S)
        raise Refused(f"mission start refused (MAV_RESULT {result}): {reason or 'no reason given'}")
    console.print(f"vehicle {link.system_id}: mission started from item {first}")
