"""Ground-station messages packed once and framed per link: pymavlink's own bytes are the oracle."""

from __future__ import annotations

import numpy as np

from autopilot.links.memory import memory_pair
from autopilot.links.transport import MavlinkLink, broadcast
from autopilot.loop.ground_link import GroundLink
from autopilot.loop.stream_clock import StreamClock
from autopilot.wire import frames
from autopilot.wire.mavlink import frame, new_mav, payload_of
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.signing import Signing
from autopilot.wire.sim_link import encode_actuator, encode_state
from tests.fake_autopilot import FakeVehicle


def _messages(mav: M.MAVLink, rng: np.random.Generator) -> list[M.MAVLink_message]:
    f = [float(v) for v in rng.normal(size=8)]
    return [
        mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0),  # mostly zeros: stripped
        mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 157, 393216, M.MAV_STATE_ACTIVE),
        mav.attitude_encode(int(rng.integers(0, 2**32)), *f[:6]),
        mav.local_position_ned_encode(12, *f[:6]),
        mav.global_position_int_encode(5, 473977418, 85455939, 488000, 1000, -3, 0, 7, 0),
        mav.position_target_local_ned_encode(9, M.MAV_FRAME_LOCAL_NED, 0b0000_1101_1111_1000, *f[:3],
                                             0, 0, 0, 0, 0, 0, 0, 0),
        mav.sys_status_encode(1, 1, 1, 250, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0),
        mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, M.MAV_LANDED_STATE_IN_AIR),
        mav.debug_vect_encode(b"LOAD", 123456, *f[:3]),  # a string field: packed by pymavlink
        mav.named_value_float_encode(77, b"SOLVE_MS", f[0]),
        mav.statustext_encode(M.MAV_SEVERITY_INFO, b"target accepted", 0, 0),
        mav.command_ack_encode(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED, 0, 0, 255, 190),
        mav.param_value_encode(b"MPC_HORIZON", 40.0, M.MAV_PARAM_TYPE_REAL32, 9, 3),
        encode_actuator(mav, 10**6, np.array(f[:2]), 20.0, lockstep=True),  # an array field
        *encode_state(mav, 2 * 10**6, np.array(f), 0.012),  # the state unit: a quaternion array, a string
    ]


def test_frames_built_from_a_packed_payload_are_pymavlinks_bytes() -> None:
    rng = np.random.default_rng(7)
    for trial in range(30):
        oracle = new_mav(3, 1)
        oracle.seq = int(rng.integers(0, 256))
        for msg in _messages(oracle, rng):
            seq = oracle.seq
            payload = payload_of(msg)
            expected = msg.pack(oracle)  # pymavlink's frame
            oracle.seq = (oracle.seq + 1) % 256
            assert frame(msg, payload, seq, 3, 1) == expected, (trial, msg.get_type())
            assert payload == msg.get_payload()


def test_each_link_keeps_its_own_sequence_and_signs_with_its_own_id() -> None:
    """Link B also answers a parameter read; link A's peer must still see no gap in its sequence."""
    ends = [memory_pair(("memory", 2 * i), ("memory", 2 * i + 1)) for i in range(3)]
    key = bytes(range(32))
    links = [MavlinkLink(ours, 1, 1, signing=Signing(key, link_id=3) if i == 2 else None)
             for i, (ours, _) in enumerate(ends)]
    peers = [MavlinkLink(theirs, 255, 190, signing=Signing(key, link_id=9) if i == 2 else None)
             for i, (_, theirs) in enumerate(ends)]
    rng = np.random.default_rng(1)
    for round_ in range(40):
        msgs = _messages(links[0].mav, rng)[:8]  # the streams' kinds
        broadcast(links, msgs[:3])  # one datagram per link
        broadcast(links, msgs[3:] * 40)  # 200 frames: several datagrams
        if round_ % 3 == 0:
            links[1].send(links[1].mav.param_value_encode(b"MPC_HORIZON", 40.0, M.MAV_PARAM_TYPE_REAL32, 9, 3))
    for i, peer in enumerate(peers):
        got = peer.poll()
        seqs = [r.msg.get_seq() for r in got]
        # Every frame arrived and passed its checks (on link 2, the signature with that link's id).
        assert len(got) == 40 * 203 + (14 if i == 1 else 0) and peer.rejected == {}, (i, peer.rejected)
        assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:], strict=False)), i  # no gap, no repeat


def test_ground_link_streams_reach_every_link_whole() -> None:
    ends = [memory_pair(("memory", 2 * i), ("memory", 2 * i + 1)) for i in range(3)]
    links = [MavlinkLink(ours, 1, 1) for ours, _ in ends]
    vehicle = FakeVehicle(boot_s=0.0, position_m=[1.5, 2.5])
    ground = GroundLink(links, vehicle, frames.Home(), clock=lambda: 0.0)
    streams = StreamClock(0.0, idle_s=0.05)
    for k in range(30):  # 3 simulated seconds of units at 10 Hz, all at one instant of the loop's clock
        streams.on_unit(k * 100_000, 0.0)
        ground.tick(streams.now_s)
    for _, theirs in ends:
        got = [r.msg for r in MavlinkLink(theirs, 255, 190).poll()]
        kinds = [m.get_type() for m in got]
        assert kinds.count("ATTITUDE") == 30 and kinds.count("HEARTBEAT") == 3, kinds
        pos = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"][-1]
        assert (pos.x, -pos.z) == (np.float32(vehicle.state()[0]), np.float32(vehicle.state()[1]))


def test_stream_clock_follows_units_and_the_loop_clock_only_when_they_stop() -> None:
    c = StreamClock(10.0, idle_s=0.05)
    c.on_unit(1_000_000, 10.0)
    c.on_unit(1_100_000, 10.001)  # 100x: 0.1 s simulated in 1 ms
    assert c.now_s == 10.1 and c.on_wall(10.04) == 10.1  # within the idle window: no wall time counts
    assert c.on_wall(10.3) == 10.1 + (10.3 - 10.051)  # the simulator stopped: the loop's clock counts
    c.on_unit(500_000, 10.31)  # a restart (its clock went back) moves nothing back
    c.on_unit(600_000, 10.32)
    assert abs(c.now_s - (10.1 + 0.249 + 0.01 + 0.1)) < 1e-9  # idle until the unit at 10.31, then 0.1 s simulated
