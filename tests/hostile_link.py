"""A man-in-the-middle on the simulator link that floods both of its ends and the ground port.

Run as ``python -m tests.hostile_link --json OUT ...``. It binds ``--listen`` (the port
the autopilot's ``--sim udpout:`` sends to) and relays every datagram between the
autopilot and the simulator's ``udpin`` port ``--sim``, so each side sees the other's
frames from the address it expects. On SIGUSR1 it starts the flood: ``--count`` hostile
datagrams to each of three targets, at ``--rate`` per target per second:

* the autopilot's simulator socket, from the relay's own address (what the autopilot
  believes is the simulator: a ``udpout`` link accepts datagrams from its peer only);
* the simulator's ``udpin`` port, from the relay's simulator-side socket (the address the
  simulator serves as its autopilot);
* the autopilot's ground-station port ``--gcs``, from a socket of its own.

It sniffs every HIL_ACTUATOR_CONTROLS the autopilot sends and counts non-finite controls,
and counts the state units (ODOMETRY) it hands to the autopilot's socket.
On SIGINT it writes the counts (sent by kind and target, commands seen) to ``--json``.
Every hostile frame is drawn from a seeded :class:`random.Random` (see :func:`hostile_frame`)
before ``ready`` is printed (``--pool`` per target, sent in turn; all distinct by default),
so the flood itself costs one ``sendto`` per datagram: the relay shares a core with the
simulator, and making frames on the fly at this rate would starve it.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import select
import signal
import socket
import struct
import time

from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.mavlink import new_mav
from autopilot.wire.setpoints import POSITION_ONLY_MASK
from autopilot.wire.sim_link import LOAD_VECT_NAME

KINDS = ("random_bytes", "truncated", "oversized", "random_payload", "mavlink1", "unknown_id", "extreme",
         "wrong_target")
_EXTREMES = (math.nan, math.inf, -math.inf, 1e38, -1e38)
_NON_FINITE = (math.nan, math.inf, -math.inf)
_MSG_IDS = sorted(M.mavlink_map)
_TARGETS = ("autopilot_sim", "sim", "autopilot_gcs")


def _raw_v2(msg_id: int, payload: bytes, rng: random.Random) -> bytes:
    """A MAVLink 2 frame with a valid CRC around ``payload`` (random seq and source ids)."""
    seq, sysid, compid = rng.randrange(256), rng.randrange(256), rng.randrange(256)
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    extra = M.mavlink_map[msg_id].crc_extra if msg_id in M.mavlink_map else 0
    crc = M.x25crc(header[1:] + payload)
    crc.accumulate(bytes([extra]))
    return header + payload + struct.pack("<H", crc.crc)


def _random_payload_frame(rng: random.Random) -> bytes:
    msg_id = rng.choice(_MSG_IDS)
    size = M.mavlink_map[msg_id].unpacker.size
    return _raw_v2(msg_id, rng.randbytes(size), rng)


def _extreme_message(mav: M.MAVLink, rng: random.Random, target_system: int) -> M.MAVLink_message:
    """A well-formed message for this project with non-finite or absurd field values."""
    which = rng.randrange(7)
    nf = lambda: rng.choice(_NON_FINITE)  # noqa: E731
    ex = lambda: rng.choice(_EXTREMES)  # noqa: E731
    if which == 0:  # a state half that must be rejected: at least one non-finite field
        values = [ex() for _ in range(6)]
        values[rng.randrange(6)] = nf()
        x, z, vx, vz, rate, qw = values
        return mav.odometry_encode(rng.randrange(2**62), M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED,
                                   x, 0.0, z, [qw, 0.0, 0.0, 0.0], vx, 0.0, vz, 0.0, rate, 0.0,
                                   [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
    if which == 1:
        return mav.debug_vect_encode(LOAD_VECT_NAME.encode(), rng.randrange(2**62), nf(), ex(), ex())
    if which == 2:
        controls = [ex() for _ in range(16)]
        return mav.hil_actuator_controls_encode(rng.randrange(2**40, 2**62), controls,
                                                M.MAV_MODE_FLAG_SAFETY_ARMED, rng.randrange(2))
    if which == 3:
        return mav.set_position_target_local_ned_encode(0, target_system, 1, M.MAV_FRAME_LOCAL_NED,
                                                        POSITION_ONLY_MASK, nf(), ex(), nf(), ex(), ex(), ex(),
                                                        ex(), ex(), ex(), ex(), ex())
    if which == 4:
        command = (M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_REQUEST_MESSAGE,
                   M.MAV_CMD_SET_MESSAGE_INTERVAL, 65000)[rng.randrange(5)]
        return mav.command_long_encode(target_system, 1, command, 0, *(ex() for _ in range(7)))
    if which == 5:
        return mav.command_int_encode(target_system, 1, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_DO_SET_MODE, 0, 0,
                                      ex(), ex(), ex(), ex(), rng.randrange(-2**31, 2**31),
                                      rng.randrange(-2**31, 2**31), ex())
    return mav.param_set_encode(target_system, 1, b"MPC_Q_X", ex(), M.MAV_PARAM_TYPE_REAL32)


def _wrong_target_message(mav: M.MAVLink, rng: random.Random, system_id: int) -> M.MAVLink_message:
    """A plausible command or setpoint addressed to another system or component."""
    other = rng.choice([s for s in range(2, 256) if s != system_id])
    system, component = (other, 1) if rng.random() < 0.5 else (system_id, rng.randrange(2, 256))
    which = rng.randrange(3)
    if which == 0:
        return mav.set_position_target_local_ned_encode(0, system, component, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
                                                        rng.uniform(-5, 5), 0.0, rng.uniform(-5, 5),
                                                        0, 0, 0, 0, 0, 0, 0, 0)
    if which == 1:
        return mav.command_long_encode(system, component, M.MAV_CMD_DO_SET_MODE, 0,
                                       M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 0, 0, 0, 0)
    return mav.param_set_encode(system, component, b"MPC_HORIZON", 7.0, M.MAV_PARAM_TYPE_REAL32)


def hostile_frame(kind: str, rng: random.Random, mav: M.MAVLink, system_id: int = 1) -> bytes:
    """One hostile datagram of ``kind`` (one of :data:`KINDS`)."""
    if kind == "random_bytes":
        return rng.randbytes(rng.randrange(1, 300))
    if kind == "truncated":
        frame = _random_payload_frame(rng)
        return frame[:rng.randrange(1, len(frame))]
    if kind == "oversized":  # a frame start claiming more than it has, or a valid frame plus junk
        if rng.random() < 0.5:
            return bytes([0xFD, 255]) + rng.randbytes(rng.randrange(300, 4000))
        return _random_payload_frame(rng) + rng.randbytes(rng.randrange(300, 4000))
    if kind == "random_payload":
        return _random_payload_frame(rng)
    if kind == "mavlink1":
        msg_id = rng.randrange(256)
        payload = rng.randbytes(rng.randrange(256))
        seq, sysid, compid = rng.randrange(256), rng.randrange(256), rng.randrange(256)
        header = struct.pack("<BBBBBB", 0xFE, len(payload), seq, sysid, compid, msg_id)
        return header + payload + rng.randbytes(2)
    if kind == "unknown_id":
        return _raw_v2(rng.randrange(1 << 20, 1 << 24), rng.randbytes(rng.randrange(256)), rng)
    if kind == "extreme":
        return bytes(_extreme_message(mav, rng, system_id).pack(mav))
    return bytes(_wrong_target_message(mav, rng, system_id).pack(mav))


class Relay:
    """The relay and flood loop (single thread, ``select``); see the module docstring."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.rng = random.Random(args.seed)
        self.mav = new_mav(200, 1)
        self.to_ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to_ap.bind(("127.0.0.1", args.listen))
        self.to_sim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to_sim.bind(("127.0.0.1", 0))
        self.to_gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to_gcs.bind(("127.0.0.1", 0))
        for sock in (self.to_ap, self.to_sim, self.to_gcs):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.setblocking(False)
        self.sim_addr = ("127.0.0.1", args.sim)
        self.gcs_addr = ("127.0.0.1", args.gcs)
        self.ap_addr: tuple[str, int] | None = None
        self.sniffer = new_mav(0, 0)
        self.unit_sniffer = new_mav(0, 0)
        self.flood_started_s: float | None = None
        self.rounds = 0  # flood rounds sent (one datagram to each target per round)
        self.stop = False
        pool = min(args.pool, args.count) if args.pool else args.count
        self.frames = {target: [self._draw() for _ in range(pool)] for target in _TARGETS}
        self.counts = {"sent": {t: dict.fromkeys(KINDS, 0) for t in _TARGETS},
                       "relayed_up": 0, "relayed_down": 0, "units_down": 0, "commands": 0, "non_finite_commands": 0,
                       "flood_s": 0.0, "rate_per_target_hz": args.rate}

    def _draw(self) -> tuple[str, bytes]:
        kind = self.rng.choice(KINDS)
        return kind, hostile_frame(kind, self.rng, self.mav)

    def _sniff(self, data: bytes) -> None:
        for msg in self.sniffer.parse_buffer(data) or []:
            if msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                self.counts["commands"] += 1
                if not all(math.isfinite(c) for c in msg.controls):
                    self.counts["non_finite_commands"] += 1

    def _relay(self, ready: list[socket.socket]) -> None:
        if self.to_ap in ready:
            while True:
                try:
                    data, addr = self.to_ap.recvfrom(65535)
                except BlockingIOError:
                    break
                self.ap_addr = addr
                self._sniff(data)
                self.to_sim.sendto(data, self.sim_addr)
                self.counts["relayed_up"] += 1
        if self.to_sim in ready:
            while True:
                try:
                    data, addr = self.to_sim.recvfrom(65535)
                except BlockingIOError:
                    break
                if self.ap_addr is not None and addr == self.sim_addr:
                    self.to_ap.sendto(data, self.ap_addr)
                    self.counts["relayed_down"] += 1
                    self.counts["units_down"] += sum(1 for msg in self.unit_sniffer.parse_buffer(data) or []
                                                     if msg.get_type() == "ODOMETRY")
        if self.to_gcs in ready:  # the autopilot streams to us once we sent a valid frame: drain it
            while True:
                try:
                    self.to_gcs.recvfrom(65535)
                except BlockingIOError:
                    break

    def _flood(self, started_s: float, now_s: float) -> bool:
        """Send what the schedule says is due; False once every target got ``count``."""
        due = min(self.args.count, int((now_s - started_s) * self.args.rate) + 1)
        sent = self.counts["sent"]
        for _ in range(due - self.rounds):
            self.rounds += 1
            for target in _TARGETS:
                frames = self.frames[target]
                kind, data = frames[(self.rounds - 1) % len(frames)]
                addr = {"autopilot_sim": self.ap_addr, "sim": self.sim_addr, "autopilot_gcs": self.gcs_addr}[target]
                sock = {"autopilot_sim": self.to_ap, "sim": self.to_sim, "autopilot_gcs": self.to_gcs}[target]
                if addr is None:
                    continue
                try:
                    sock.sendto(data, addr)
                except OSError:
                    continue  # e.g. a full buffer: not delivered, not counted
                sent[target][kind] += 1
        return due < self.args.count

    def run(self) -> None:
        socks = [self.to_ap, self.to_sim, self.to_gcs]
        done = False
        while not self.stop:
            started = self.flood_started_s
            flooding = started is not None and not done
            ready, _, _ = select.select(socks, [], [], 0.001 if flooding else 0.05)
            self._relay(ready)
            if flooding and started is not None and not self._flood(started, time.monotonic()):
                done = True
                self.counts["flood_s"] = time.monotonic() - started
        with open(self.args.json, "w") as fh:
            json.dump(self.counts, fh)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--listen", type=int, required=True, help="port the autopilot's --sim udpout sends to")
    p.add_argument("--sim", type=int, required=True, help="the simulator's udpin port")
    p.add_argument("--gcs", type=int, required=True, help="the autopilot's ground-station udpin port")
    p.add_argument("--count", type=int, default=100_000, help="hostile datagrams per target")
    p.add_argument("--pool", type=int, default=0,
                   help="distinct datagrams drawn per target and sent in turn (default: --count)")
    p.add_argument("--rate", type=float, default=4000.0, help="hostile datagrams per target per second")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", required=True)
    relay = Relay(p.parse_args())

    def start_flood(*_: object) -> None:
        if relay.flood_started_s is None:
            relay.flood_started_s = time.monotonic()

    def request_stop(*_: object) -> None:
        relay.stop = True

    signal.signal(signal.SIGUSR1, start_flood)
    signal.signal(signal.SIGINT, request_stop)
    print("ready", flush=True)
    relay.run()


if __name__ == "__main__":
    main()
