"""The mission protocol and mission flight: pure policies on a fake clock, and the real loop in-process."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.links.memory import memory_pair
from autopilot.links.transport import MavlinkLink
from autopilot.loop.flight import FlightLoop, FlightOptions
from autopilot.loop.mission import (
    DEFAULT_ACCEPTANCE_M,
    REQUEST_RETRIES,
    REQUEST_TIMEOUT_S,
    MissionExecutor,
    MissionProtocol,
    Refused,
    decode_item,
    planar_point,
)
from autopilot.loop.virtual import VirtualClock, run_virtual
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.wire import frames
from autopilot.wire.mavlink import mavlink2, new_mav
from autopilot.wire.modes import FlightMode
from vehicle_sim.runner import Runner, RunnerConfig
from vehicle_sim.sim import Simulator

M = mavlink2
HOME = frames.Home()
QGC = new_mav(255, 190)  # QGroundControl's system and component ids
PEER = ("127.0.0.1", 14550)


def wire(msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
    """``msg`` as the vehicle decodes it from QGroundControl (packed and parsed, header included)."""
    parser = new_mav(1, 1)
    (decoded,) = parser.parse_buffer(msg.pack(QGC))
    return decoded


def item_msg(seq: int, x_m: float, y_m: float, hold_s: float = 0.0, acceptance_m: float = 0.0,
             frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, east_m: float = 0.0,
             command: int = M.MAV_CMD_NAV_WAYPOINT) -> mavlink2.MAVLink_message:
    """A MISSION_ITEM_INT for planar (x, y) as QGroundControl would send it."""
    if frame == M.MAV_FRAME_LOCAL_NED:
        x, y, z = int(round(x_m * 1e4)), int(round(east_m * 1e4)), -y_m
    else:
        lat, _, alt = frames.global_from_planar(x_m, y_m, HOME)
        lon = HOME.lon_deg + math.degrees(east_m / (frames.EARTH_RADIUS_M * math.cos(math.radians(HOME.lat_deg))))
        x, y = int(round(lat * 1e7)), int(round(lon * 1e7))
        z = alt if frame == M.MAV_FRAME_GLOBAL_INT else y_m
    return wire(QGC.mission_item_int_encode(1, 1, seq, frame, command, 0, 1, hold_s, acceptance_m, 0, math.nan,
                                            x, y, z, M.MAV_MISSION_TYPE_MISSION))


def kinds(reply) -> list[str]:
    return [s.msg.get_type() for s in reply.sends]


def upload(proto: MissionProtocol, items: list[mavlink2.MAVLink_message], now_s: float = 0.0):
    """Run an upload as QGroundControl does; returns the last reply."""
    reply = proto.handle(wire(QGC.mission_count_encode(1, 1, len(items), M.MAV_MISSION_TYPE_MISSION)), PEER, now_s)
    for item in items:
        (send,) = reply.sends
        if send.msg.get_type() != "MISSION_REQUEST_INT":
            return reply
        assert send.msg.seq == item.seq and send.peer == PEER
        assert (send.msg.target_system, send.msg.target_component) == (255, 190)
        reply = proto.handle(item, PEER, now_s)
    return reply


def admit_all(ref: tuple[float, float]) -> str | None:
    return None


def test_planar_point_inverts_the_global_position_the_vehicle_reports() -> None:
    lat, lon, alt = frames.global_from_planar(3.25, 4.5, HOME)
    assert planar_point(M.MAV_FRAME_GLOBAL, lat, lon, alt, HOME, (0, 0)) == pytest.approx((3.25, 4.5), abs=1e-9)
    assert planar_point(M.MAV_FRAME_GLOBAL_RELATIVE_ALT, lat, lon, 4.5, HOME, (0, 0)) == \
        pytest.approx((3.25, 4.5), abs=1e-9)
    assert planar_point(M.MAV_FRAME_LOCAL_NED, 3.25, 0.0, -4.5, HOME, (0, 0)) == (3.25, 4.5)
    # NaN keeps the active reference's coordinate (as PX4 does for DO_REPOSITION)
    assert planar_point(M.MAV_FRAME_GLOBAL, math.nan, math.nan, alt, HOME, (1.0, 2.0)) == \
        pytest.approx((1.0, 4.5))


def test_an_east_offset_is_refused_because_the_vehicle_is_planar() -> None:
    refused = decode_item(item_msg(0, 2.0, 3.0, east_m=1.0), HOME)
    assert isinstance(refused, Refused) and refused.result == M.MAV_MISSION_INVALID_PARAM6_Y
    assert "planar" in refused.reason and "east offset 1.00 m" in refused.reason
    ok = decode_item(item_msg(0, 2.0, 3.0, east_m=0.004), HOME)  # below the integer resolution's noise
    assert not isinstance(ok, Refused) and ok.reference_m == pytest.approx((2.0, 3.0), abs=0.02)


@pytest.mark.parametrize("frame", [M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                   M.MAV_FRAME_LOCAL_NED])
def test_items_in_every_supported_frame_map_to_the_same_planar_point(frame: int) -> None:
    item = decode_item(item_msg(0, -4.0, 6.0, hold_s=2.0, acceptance_m=0.5, frame=frame), HOME)
    assert not isinstance(item, Refused)
    assert item.reference_m == pytest.approx((-4.0, 6.0), abs=0.011)  # 1e-7 degrees of latitude is 1.1 cm
    assert (item.hold_s, item.acceptance_m) == (2.0, 0.5)


def test_unsupported_frames_commands_and_parameters_are_refused_with_a_reason() -> None:
    body = item_msg(0, 1.0, 1.0, frame=M.MAV_FRAME_BODY_FRD)
    assert decode_item(body, HOME).result == M.MAV_MISSION_UNSUPPORTED_FRAME
    land = decode_item(item_msg(0, 1.0, 1.0, command=M.MAV_CMD_NAV_LAND), HOME)
    assert land.result == M.MAV_MISSION_UNSUPPORTED and "NAV_WAYPOINT = 16" in land.reason
    assert decode_item(item_msg(0, 1.0, 1.0, hold_s=-1.0), HOME).result == M.MAV_MISSION_INVALID_PARAM1
    assert decode_item(item_msg(0, 1.0, 1.0, acceptance_m=math.inf), HOME).result == M.MAV_MISSION_INVALID_PARAM2


def test_upload_of_three_waypoints_then_download_returns_them_unchanged() -> None:
    proto = MissionProtocol(HOME, admit_all)
    items = [item_msg(0, 2.0, 2.0), item_msg(1, 4.0, 5.0, hold_s=1.0), item_msg(2, -3.0, 3.0, acceptance_m=0.3)]
    reply = upload(proto, items)
    assert kinds(reply) == ["MISSION_ACK"] and reply.sends[0].msg.type == M.MAV_MISSION_ACCEPTED
    assert reply.mission_changed and len(proto.items) == 3
    listed = proto.handle(wire(QGC.mission_request_list_encode(1, 1, M.MAV_MISSION_TYPE_MISSION)), PEER, 1.0)
    assert kinds(listed) == ["MISSION_COUNT"] and listed.sends[0].msg.count == 3
    fields = ("seq", "frame", "command", "autocontinue", "param1", "param2", "param3", "x", "y", "z")
    for sent in items:
        got = proto.handle(wire(QGC.mission_request_int_encode(1, 1, sent.seq, M.MAV_MISSION_TYPE_MISSION)),
                           PEER, 1.0).sends[0].msg
        assert [getattr(got, f) for f in fields] == [getattr(sent, f) for f in fields]
        assert math.isnan(got.param4) and math.isnan(sent.param4)
    beyond = proto.handle(wire(QGC.mission_request_int_encode(1, 1, 3, M.MAV_MISSION_TYPE_MISSION)), PEER, 1.0)
    assert beyond.sends[0].msg.type == M.MAV_MISSION_INVALID_SEQUENCE


def test_an_inadmissible_item_is_refused_and_the_stored_mission_stays() -> None:
    def check(ref: tuple[float, float]) -> str | None:
        return "x 9.50 m is outside the state box |x| <= 9 m" if abs(ref[0]) > 9 else None

    proto = MissionProtocol(HOME, check)
    upload(proto, [item_msg(0, 1.0, 1.0)])
    before = proto.items
    reply = upload(proto, [item_msg(0, 2.0, 2.0), item_msg(1, 9.5, 2.0), item_msg(2, 0.0, 1.0)])
    assert kinds(reply) == ["MISSION_ACK"] and reply.sends[0].msg.type == M.MAV_MISSION_INVALID
    (severity, text), = reply.texts
    assert severity == M.MAV_SEVERITY_WARNING and "item 1 refused" in text and "|x| <= 9 m" in text
    assert proto.items == before and not reply.mission_changed and not proto.uploading


def test_a_missing_item_is_requested_again_then_the_upload_is_cancelled() -> None:
    proto = MissionProtocol(HOME, admit_all)
    upload(proto, [item_msg(0, 1.0, 1.0)])
    before = proto.items
    proto.handle(wire(QGC.mission_count_encode(1, 1, 2, M.MAV_MISSION_TYPE_MISSION)), PEER, 10.0)
    assert kinds(proto.tick(10.0 + REQUEST_TIMEOUT_S * 0.9)) == []
    now = 10.0
    for _ in range(REQUEST_RETRIES):
        now += REQUEST_TIMEOUT_S
        again = proto.tick(now)
        assert kinds(again) == ["MISSION_REQUEST_INT"] and again.sends[0].msg.seq == 0
    cancelled = proto.tick(now + REQUEST_TIMEOUT_S)
    assert cancelled.sends[0].msg.type == M.MAV_MISSION_OPERATION_CANCELLED and "unchanged" in cancelled.texts[0][1]
    assert proto.items == before and not proto.uploading


def test_an_item_out_of_order_is_answered_with_the_expected_request() -> None:
    proto = MissionProtocol(HOME, admit_all)
    proto.handle(wire(QGC.mission_count_encode(1, 1, 2, M.MAV_MISSION_TYPE_MISSION)), PEER, 0.0)
    reply = proto.handle(item_msg(1, 1.0, 1.0), PEER, 0.1)
    assert kinds(reply) == ["MISSION_REQUEST_INT"] and reply.sends[0].msg.seq == 0
    other = proto.handle(wire(new_mav(254, 1).mission_count_encode(1, 1, 1, 0)), ("127.0.0.1", 9), 0.2)
    assert other.sends[0].msg.type == M.MAV_MISSION_DENIED  # one upload at a time


def test_fence_and_rally_are_empty() -> None:
    proto = MissionProtocol(HOME, admit_all)
    for mission_type in (M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY):
        listed = proto.handle(wire(QGC.mission_request_list_encode(1, 1, mission_type)), PEER, 0.0)
        assert listed.sends[0].msg.count == 0 and listed.sends[0].msg.mission_type == mission_type
        empty = proto.handle(wire(QGC.mission_count_encode(1, 1, 0, mission_type)), PEER, 0.0)
        assert empty.sends[0].msg.type == M.MAV_MISSION_ACCEPTED
        one = proto.handle(wire(QGC.mission_count_encode(1, 1, 1, mission_type)), PEER, 0.0)
        assert one.sends[0].msg.type == M.MAV_MISSION_UNSUPPORTED and "planar vehicle" in one.texts[0][1]


def test_clear_all_empties_the_mission() -> None:
    proto = MissionProtocol(HOME, admit_all)
    upload(proto, [item_msg(0, 1.0, 1.0)])
    reply = proto.handle(wire(QGC.mission_clear_all_encode(1, 1, M.MAV_MISSION_TYPE_MISSION)), PEER, 0.0)
    assert reply.sends[0].msg.type == M.MAV_MISSION_ACCEPTED and reply.mission_changed and proto.items == ()


def _items(*msgs: mavlink2.MAVLink_message):
    return tuple(decode_item(m, HOME) for m in msgs)


def test_executor_reaches_items_in_order_with_hold_time_and_acceptance_radius() -> None:
    items = _items(item_msg(0, 2.0, 2.0, hold_s=1.5), item_msg(1, 4.0, 2.0, acceptance_m=0.5),
                   item_msg(2, 4.0, 5.0))
    ex = MissionExecutor(items)
    step = ex.update((0.0, 0.0), 0.0)
    assert step.reference_m == items[0].reference_m and step.reached == () and step.current == 0
    assert ex.update((2.0 + 0.9 * DEFAULT_ACCEPTANCE_M, 2.0), 1.0).reached == (0,)
    assert ex.update((2.0, 2.0), 2.4).current == 0  # held 1.4 s of 1.5 s
    step = ex.update((2.0, 2.0), 2.5)
    assert step.current == 1 and step.reference_m == items[1].reference_m
    assert ex.update((3.45, 2.0), 3.0).reached == ()  # 0.55 m off: outside 0.5 m
    step = ex.update((3.6, 2.0), 3.1)
    assert step.reached == (1,) and step.current == 2  # no hold: on to the next at once
    step = ex.update((4.0, 5.0), 9.0)
    assert step.reached == (2,) and step.finished and step.current == 3 and not step.returned_home


def test_executor_rtl_item_flies_home_and_finishes_there() -> None:
    rtl = wire(QGC.mission_item_int_encode(1, 1, 1, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 1,
                                           0, 0, 0, 0, 0, 0, 0, M.MAV_MISSION_TYPE_MISSION))
    ex = MissionExecutor(_items(item_msg(0, 3.0, 3.0), rtl, item_msg(2, 5.0, 5.0)))
    step = ex.update((3.0, 3.0), 0.0)
    assert step.reached == (0,) and step.reference_m == (0.0, 0.0)
    step = ex.update((0.05, 0.0), 5.0)
    assert step.reached == (1,) and step.finished and step.returned_home and step.reference_m == (0.0, 0.0)
    assert ex.update((0.05, 0.0), 6.0).reached == ()  # the item after RTL is never flown


def test_executor_refuses_an_empty_mission_or_a_start_beyond_it() -> None:
    with pytest.raises(ValueError, match="at least one item"):
        MissionExecutor(())
    with pytest.raises(ValueError, match="outside 0 .. 0"):
        MissionExecutor(_items(item_msg(0, 1.0, 1.0)), start=1)


def test_a_takeoff_item_climbs_at_its_position_or_above_home() -> None:
    at = decode_item(item_msg(0, 1.5, 3.0, hold_s=15.0, command=M.MAV_CMD_NAV_TAKEOFF), HOME)  # param1: pitch
    assert at.reference_m == pytest.approx((1.5, 3.0), abs=0.011) and at.hold_s == 0.0
    bare = wire(QGC.mission_item_int_encode(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_TAKEOFF, 0,
                                            1, 0, 0, 0, math.nan, 0, 0, 2.5, M.MAV_MISSION_TYPE_MISSION))
    item = decode_item(bare, HOME)
    assert item.reference_m == pytest.approx((0.0, 2.5), abs=1e-9) and (item.x, item.y) == (0, 0)  # stored as sent


# ---- the real flight loop against the real simulator loop, in-process on a virtual clock ------

def _mission_flight():  # noqa: ANN202 - (loop, runner, clock, endpoints, station)
    """Lockstep closed loop with an in-memory ground-station link (QGroundControl's ids)."""
    clock = VirtualClock()
    sim_ours, sim_theirs = memory_pair()
    gcs_ours, gcs_theirs = memory_pair(("memory", 10), ("memory", 11))
    runner = Runner(Simulator(VehicleParams(), (0.0,) * 8, np.random.default_rng(0)), MavlinkLink(sim_theirs, 1, 200),
                    RunnerConfig(lockstep=True), clock=clock, wait=lambda _s: None)
    loop = FlightLoop(FlightOptions(lockstep=True), VehicleParams(), ControllerConfig(),
                      sim_link=MavlinkLink(sim_ours, 1, 1), gcs_links=[MavlinkLink(gcs_ours, 1, 1)], clock=clock,
                      wait=lambda _s: None, log=lambda _line: None)
    station = MavlinkLink(gcs_theirs, 255, 190)
    return loop, runner, clock, [sim_ours, sim_theirs, gcs_ours, gcs_theirs], station


def _ask(loop: FlightLoop, station: MavlinkLink, msg: mavlink2.MAVLink_message) -> list:
    station.send(msg)
    loop.wake()
    return [r.msg for r in station.poll()]


def test_the_flight_loop_flies_a_mission_in_order_hold_and_offboard_interrupt_and_rtl_flies_home() -> None:
    loop, runner, clock, endpoints, station = _mission_flight()
    runner.start()
    loop.start()
    mav = station.mav
    replies = _ask(loop, station, mav.mission_count_encode(1, 1, 3, M.MAV_MISSION_TYPE_MISSION))
    for seq, (x, y) in enumerate(((2.0, 2.0), (4.0, 3.0), (1.0, 4.0))):
        (request,) = [m for m in replies if m.get_type() == "MISSION_REQUEST_INT"]
        assert request.seq == seq
        lat, lon, _ = frames.global_from_planar(x, y, HOME)
        replies = _ask(loop, station, mav.mission_item_int_encode(
            1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 1.0 if seq == 0 else 0.0,
            0, 0, math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)), y, M.MAV_MISSION_TYPE_MISSION))
    assert [m.type for m in replies if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_ACCEPTED]
    assert loop.request_mode(FlightMode.MISSION) is None and loop.mode is FlightMode.MISSION
    seen: list = []

    def reached() -> list[int]:
        seen.extend(r.msg for r in station.poll())
        return [m.seq for m in seen if m.get_type() == "MISSION_ITEM_REACHED"]

    run_virtual(clock, [runner, loop], endpoints, until=lambda: reached() == [0], max_s=60.0)
    t_reached = runner.sim.time_s
    run_virtual(clock, [runner, loop], endpoints, until=lambda: runner.sim.time_s >= t_reached + 0.5, max_s=60.0)
    assert loop.request_mode(FlightMode.HOLD) is None  # HOLD interrupts during item 0's 1 s hold
    assert loop.mission_status() == (0, 3, M.MISSION_STATE_PAUSED)
    run_virtual(clock, [runner, loop], endpoints, until=lambda: runner.sim.time_s >= t_reached + 3.0, max_s=60.0)
    assert reached() == [0] and loop.mode is FlightMode.HOLD  # nothing advanced while holding
    assert loop.request_mode(FlightMode.MISSION) is None  # resumes: the hold is already over
    run_virtual(clock, [runner, loop], endpoints, until=lambda: reached() == [0, 1], max_s=60.0)
    loop.offer_setpoint((2.5, 3.5), clock.now_s)  # OFFBOARD interrupts too
    assert loop.request_mode(FlightMode.OFFBOARD) is None and loop.controller.reference_m == (2.5, 3.5)
    assert loop.mission_status() == (2, 3, M.MISSION_STATE_PAUSED)
    assert loop.request_mode(FlightMode.MISSION) is None  # and MISSION resumes at item 2
    assert loop.controller.reference_m == pytest.approx((1.0, 4.0), abs=0.011)
    run_virtual(clock, [runner, loop], endpoints, until=lambda: loop.mode is not FlightMode.MISSION, max_s=120.0)
    assert reached() == [0, 1, 2] and loop.mode is FlightMode.HOLD
    assert loop.mission_status() == (2, 3, M.MISSION_STATE_COMPLETE)
    assert math.dist(runner.sim.state[:2], (1.0, 4.0)) < DEFAULT_ACCEPTANCE_M
    assert loop.controller.reference_m == pytest.approx((1.0, 4.0), abs=0.011)
    currents = [m for m in seen if m.get_type() == "MISSION_CURRENT"]
    assert currents[-1].mission_state == M.MISSION_STATE_COMPLETE and currents[-1].total == 3
    # RTL flies home and holds there
    assert loop.request_mode(FlightMode.RTL) is None
    run_virtual(clock, [runner, loop], endpoints, until=lambda: runner.sim.time_s >= t_reached + 40.0, max_s=120.0)
    assert math.hypot(*runner.sim.state[:2]) < 0.05 and loop.mode is FlightMode.RTL
