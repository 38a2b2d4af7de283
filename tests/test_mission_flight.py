"""QGroundControl's mission exchange, DO_REPOSITION and `gcs mission` against the real autopilot over loopback."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from autopilot.wire import frames, modes
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.statustext import StatusTextAssembler
from tests.procs import GroundStation, Ports, programs

HOME = frames.Home()
WAYPOINTS_M = ((2.0, 2.0, 0.5), (4.0, 3.0, 0.0), (1.0, 4.0, 0.0))  # x, y, hold s
ITEM_FIELDS = ("seq", "frame", "command", "autocontinue", "param1", "param2", "param3", "x", "y", "z")


def qgc_item(gs: GroundStation, seq: int, x_m: float, y_m: float, hold_s: float = 0.0):  # noqa: ANN201
    """A NAV_WAYPOINT as QGroundControl's Plan view sends it: GLOBAL_RELATIVE_ALT_INT, yaw NaN."""
    lat, lon, _ = frames.global_from_planar(x_m, y_m, HOME)
    return gs.mav.mission_item_int_encode(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                          0, 1, hold_s, 0.0, 0.0, math.nan, int(round(lat * 1e7)),
                                          int(round(lon * 1e7)), y_m, M.MAV_MISSION_TYPE_MISSION)


def of_type(kind: str, **fields):  # noqa: ANN201 - a predicate on Received
    return lambda r: r.msg.get_type() == kind and all(getattr(r.msg, k) == v for k, v in fields.items())


def statustext(gs: GroundStation, needle: str, timeout_s: float = 5.0) -> str | None:
    """The first whole STATUSTEXT (chunks joined) containing ``needle``: already received, or within ``timeout_s``."""
    texts, found = StatusTextAssembler(), []

    def match(r) -> bool:  # noqa: ANN001
        if r.msg.get_type() != "STATUSTEXT":
            return False
        text = texts.add(r.msg.get_srcSystem(), r.msg.get_srcComponent(), r.msg.text, r.msg.id, r.msg.chunk_seq)
        if text is not None and needle in text:
            found.append(text)
        return bool(found)

    if any(match(rec) for rec in list(gs.seen)) or gs.wait_for(match, timeout_s) is not None:
        return found[0]
    return None


def upload(gs: GroundStation, items: list) -> int:
    """Upload as QGroundControl does; returns the MISSION_ACK type."""
    gs.send(gs.mav.mission_count_encode(1, 1, len(items), M.MAV_MISSION_TYPE_MISSION))
    for _ in items:
        rec = gs.wait_for(lambda r: r.msg.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK"), 5.0)
        assert rec is not None
        if rec.msg.get_type() == "MISSION_ACK":
            return rec.msg.type
        gs.send(items[rec.msg.seq])
    ack = gs.wait_for(of_type("MISSION_ACK"), 5.0)
    assert ack is not None
    return ack.msg.type


def command(gs: GroundStation, cmd: int, *params: float) -> int | None:
    """COMMAND_LONG to the vehicle; the COMMAND_ACK's result (None if none came)."""
    gs.send(gs.mav.command_long_encode(1, 1, cmd, 0, *params, *[0.0] * (7 - len(params))))
    ack = gs.wait_for(of_type("COMMAND_ACK", command=cmd), 5.0)
    return None if ack is None else ack.msg.result


def download(gs: GroundStation, mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> list:
    gs.send(gs.mav.mission_request_list_encode(1, 1, mission_type))
    count = gs.wait_for(of_type("MISSION_COUNT", mission_type=mission_type), 5.0)
    assert count is not None
    items = []
    for seq in range(count.msg.count):
        gs.send(gs.mav.mission_request_int_encode(1, 1, seq, mission_type))
        rec = gs.wait_for(of_type("MISSION_ITEM_INT", seq=seq), 5.0)
        assert rec is not None
        items.append(rec.msg)
    gs.send(gs.mav.mission_ack_encode(1, 1, M.MAV_MISSION_ACCEPTED, mission_type))
    return items


def test_qgroundcontrol_uploads_and_flies_a_three_waypoint_mission(tmp_path: Path) -> None:
    ports = Ports()
    with programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--lockstep", "--no-zenoh")
        gs = GroundStation(ports.gcs, system_id=255, component_id=190)  # QGroundControl's ids
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            for mission_type in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY):
                assert download(gs, mission_type) == []  # what QGroundControl asks on connect
            items = [qgc_item(gs, i, x, y, hold) for i, (x, y, hold) in enumerate(WAYPOINTS_M)]
            assert upload(gs, items) == M.MAV_MISSION_ACCEPTED
            # an item beyond the state box is refused with the limit named; the mission stays
            bad = [qgc_item(gs, 0, 1.0, 1.0), qgc_item(gs, 1, 11.0, 1.0)]
            assert upload(gs, bad) == M.MAV_MISSION_INVALID
            text = statustext(gs, "item 1 refused")
            assert text is not None and "|x| <= 9.9 m" in text and "unchanged" in text, text
            got = download(gs)
            assert [[getattr(g, f) for f in ITEM_FIELDS] for g in got] == \
                [[getattr(s, f) for f in ITEM_FIELDS] for s in items]
            assert command(gs, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, modes.PX4_MAIN_AUTO,
                           modes.PX4_AUTO_MISSION) == M.MAV_RESULT_ACCEPTED, ap.stderr()
            sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--lockstep", "--no-zenoh",
                        "--duration", "90")
            first = gs.wait_for(of_type("MISSION_ITEM_REACHED", seq=0), 60.0)
            assert first is not None, ap.stderr()
            # HOLD interrupts the mission; MISSION resumes it at the item it was flying
            assert command(gs, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, modes.PX4_MAIN_AUTO,
                           modes.PX4_AUTO_LOITER) == M.MAV_RESULT_ACCEPTED
            paused = gs.wait_for(of_type("MISSION_CURRENT", mission_state=M.MISSION_STATE_PAUSED), 5.0)
            assert paused is not None and paused.msg.seq in (0, 1) and paused.msg.total == 3, ap.stderr()
            assert command(gs, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, modes.PX4_MAIN_AUTO,
                           modes.PX4_AUTO_MISSION) == M.MAV_RESULT_ACCEPTED
            reached = [0]
            while len(reached) < 3:
                rec = gs.wait_for(lambda r: r.msg.get_type() == "MISSION_ITEM_REACHED", 60.0)
                assert rec is not None, (reached, ap.stderr())
                reached.append(rec.msg.seq)
            assert reached == [0, 1, 2]
            done = gs.wait_for(lambda r: r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcSystem() == 1
                               and modes.mode_from_heartbeat(r.msg.custom_mode) is modes.FlightMode.HOLD, 30.0)
            assert done is not None, ap.stderr()
            current = gs.wait_for(of_type("MISSION_CURRENT", mission_state=M.MISSION_STATE_COMPLETE), 30.0)
            assert current is not None and current.msg.total == 3
            # RTL flies home and holds there
            assert command(gs, M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
            home = gs.wait_for(lambda r: r.msg.get_type() == "LOCAL_POSITION_NED"
                               and math.hypot(r.msg.x, r.msg.z) < 0.1, 60.0)
            assert home is not None, ap.stderr()
            assert sim.wait(timeout_s=60) == 0, sim.stderr()
        finally:
            gs.close()
        seen = [r.msg for r in gs.seen]
        in_mission = [m for m in seen if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
                      and modes.mode_from_heartbeat(m.custom_mode) is modes.FlightMode.MISSION]
        assert in_mission  # the heartbeat showed AUTO.MISSION while it flew
        positions = [(m.x, -m.z) for m in seen if m.get_type() == "LOCAL_POSITION_NED"]
        assert min(math.dist(p, WAYPOINTS_M[-1][:2]) for p in positions) < 0.2  # it went to the last item
        assert math.hypot(*positions[-1]) < 0.1  # and ended at home
        rtl = [m for m in seen if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
               and modes.mode_from_heartbeat(m.custom_mode) is modes.FlightMode.RTL]
        assert rtl
        assert ap.stop() == 0, ap.stderr()


def test_do_reposition_holds_at_the_point_and_an_east_offset_is_refused(tmp_path: Path) -> None:
    ports = Ports()
    with programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--lockstep", "--no-zenoh")
        gs = GroundStation(ports.gcs, system_id=255, component_id=190)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            lat, lon, alt = frames.global_from_planar(3.0, 2.5, HOME)
            # QGroundControl's "Go to location": COMMAND_INT, MAV_FRAME_GLOBAL (altitude above MSL)
            gs.send(gs.mav.command_int_encode(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_REPOSITION, 0, 0, -1,
                                              M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan,
                                              int(round(lat * 1e7)), int(round(lon * 1e7)), alt))
            ack = gs.wait_for(of_type("COMMAND_ACK", command=M.MAV_CMD_DO_REPOSITION), 5.0)
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED, ap.stderr()
            target = gs.wait_for(lambda r: r.msg.get_type() == "POSITION_TARGET_LOCAL_NED"
                                 and abs(r.msg.x - 3.0) < 0.02, 5.0)
            assert target is not None and target.msg.z == pytest.approx(-2.5, abs=1e-3)
            hb = gs.wait_for(lambda r: r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcSystem() == 1, 3.0)
            assert modes.mode_from_heartbeat(hb.msg.custom_mode) is modes.FlightMode.HOLD
            # COMMAND_LONG, 10 m east of the home meridian: refused, the vehicle is planar
            east_lon = lon + math.degrees(10.0 / (frames.EARTH_RADIUS_M * math.cos(math.radians(HOME.lat_deg))))
            assert command(gs, M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, east_lon, alt) == \
                M.MAV_RESULT_DENIED
            why = statustext(gs, "reposition refused: east offset")
            assert why is not None and "planar" in why, why
            # an inadmissible point (beyond the state box) is refused naming the limit
            far_lat, _, _ = frames.global_from_planar(12.0, 2.0, HOME)
            assert command(gs, M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, far_lat, lon, alt) == \
                M.MAV_RESULT_DENIED
            why = statustext(gs, "reposition refused: x = 12")
            assert why is not None and "|x| <= 9.9 m" in why, why
        finally:
            gs.close()
        assert ap.stop() == 0, ap.stderr()


def _plan(path: Path, points_m: list[tuple[float, float]]) -> Path:
    """A QGroundControl .plan with NAV_WAYPOINTs at planar points and an RTL."""
    items = []
    for i, (x, y) in enumerate(points_m):
        lat, lon, _ = frames.global_from_planar(x, y, HOME)
        items.append({"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True, "doJumpId": i + 1,
                      "params": [0, 0, 0, None, lat, lon, y], "AMSLAltAboveTerrain": None, "Altitude": y,
                      "AltitudeMode": 1})
    items.append({"type": "SimpleItem", "command": 20, "frame": 2, "autoContinue": True,
                  "doJumpId": len(items) + 1, "params": [0, 0, 0, 0, 0, 0, 0]})
    path.write_text(json.dumps({
        "fileType": "Plan", "groundStation": "QGroundControl", "version": 1,
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "mission": {"cruiseSpeed": 15, "firmwareType": 12, "hoverSpeed": 5, "vehicleType": 2, "version": 2,
                    "plannedHomePosition": [HOME.lat_deg, HOME.lon_deg, HOME.alt_m], "items": items}}))
    return path


def test_gcs_mission_upload_plan_file_and_start(tmp_path: Path) -> None:
    ports = Ports()
    good = _plan(tmp_path / "good.plan", [(2.0, 3.0), (-1.0, 2.0)])
    bad = _plan(tmp_path / "bad.plan", [(2.0, 3.0), (0.0, 14.0)])
    with programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--lockstep", "--no-zenoh")
        refused_start = start("gcs-start0", "gcs_cli", "mission", "start", *ports.gcs_args(),
                              "--connect-timeout", "30")
        assert refused_start.wait(timeout_s=60) == 3, refused_start.stderr()
        assert "no mission uploaded" in refused_start.stderr()
        up = start("gcs-upload", "gcs_cli", "mission", "upload", str(good), *ports.gcs_args())
        assert up.wait(timeout_s=30) == 0, up.stdout() + up.stderr()
        assert "mission of 3 items accepted" in up.stdout()
        refused = start("gcs-upload-bad", "gcs_cli", "mission", "upload", str(bad), *ports.gcs_args())
        assert refused.wait(timeout_s=30) == 3, refused.stderr()
        assert "item 1 refused" in refused.stderr() and "<= 9.9 m" in refused.stderr()
        go = start("gcs-start", "gcs_cli", "mission", "start", *ports.gcs_args())
        assert go.wait(timeout_s=30) == 0, go.stdout() + go.stderr()
        gs = GroundStation(ports.gcs)
        try:
            hb = gs.wait_for(lambda r: r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcSystem() == 1, 5.0,
                             tick=lambda: gs.send(gs.mav.heartbeat_encode(6, 8, 0, 0, 0)), tick_s=0.5)
            assert hb is not None and modes.mode_from_heartbeat(hb.msg.custom_mode) is modes.FlightMode.MISSION
            target = gs.wait_for(of_type("POSITION_TARGET_LOCAL_NED"), 5.0)
            assert target is not None and (target.msg.x, -target.msg.z) == pytest.approx((2.0, 3.0), abs=0.02)
        finally:
            gs.close()
        assert ap.stop() == 0, ap.stderr()


def test_gcs_mission_upload_refuses_a_bad_plan_file_naming_the_problem(tmp_path: Path) -> None:
    (tmp_path / "survey.plan").write_text(json.dumps({"fileType": "Plan", "mission": {
        "items": [{"type": "ComplexItem", "complexItemType": "survey"}]}}))
    (tmp_path / "nojson.plan").write_text("{not json")
    from gcs_cli import cli
    assert cli.main(["mission", "upload", str(tmp_path / "survey.plan")]) == 2
    assert cli.main(["mission", "upload", str(tmp_path / "nojson.plan")]) == 2
    assert cli.main(["mission", "upload", str(tmp_path / "missing.plan")]) == 2
