"""MAVLink 2 signing: key files, the check's reasons, and a signed flight over three processes."""

from __future__ import annotations

import json
import secrets
import time
from pathlib import Path

import pytest

from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.mavlink import new_mav
from autopilot.wire.setpoints import encode_position_setpoint
from autopilot.wire.signing import STALE_WINDOW_S, Signing, SigningError, load_key
from tests.procs import GroundStation, Ports, programs

SYSID = 1
BAD_EACH = 100
GOOD = 100


def _key_file(path: Path, key: bytes, hex_text: bool = True) -> Path:
    path.write_bytes((key.hex() + "\n").encode() if hex_text else key)
    return path


def test_key_files_raw_or_hex_and_bad_ones_named(tmp_path: Path) -> None:
    key = secrets.token_bytes(32)
    assert load_key(_key_file(tmp_path / "hex", key)) == key
    assert load_key(_key_file(tmp_path / "raw", key, hex_text=False)) == key
    (tmp_path / "short").write_text("abcd\n")
    with pytest.raises(SigningError, match="expected 32 raw bytes or 64 hex characters"):
        load_key(tmp_path / "short")
    with pytest.raises(SigningError, match="cannot read"):
        load_key(tmp_path / "missing")


def _frame(signing: Signing | None, system: int = 255, component: int = 190) -> bytes:
    mav = new_mav(system, component)
    if signing is not None:
        signing.attach(mav)
        signing.before_pack(mav)
    return bytes(mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav))


def test_check_names_each_reason_and_accepts_fresh_frames() -> None:
    key, other = secrets.token_bytes(32), secrets.token_bytes(32)
    receiver = Signing(key)
    good = _frame(Signing(key))
    assert receiver.check(good) is None
    assert receiver.check(good) == "replay"
    assert receiver.check(_frame(None)) == "unsigned"
    assert receiver.check(_frame(Signing(other))) == "bad_signature"
    old = Signing(key, wall_clock=lambda: time.time() - 2 * STALE_WINDOW_S)
    assert receiver.check(_frame(old, component=191)) == "stale_timestamp"
    tampered = bytearray(_frame(Signing(key), component=192))
    tampered[12] ^= 0x01  # one payload bit
    assert receiver.check(bytes(tampered)) == "bad_signature"
    assert receiver.check(_frame(Signing(key), component=192)) is None  # the forgery locked nobody out


def _setpoint(mav: M.MAVLink, x_m: float, y_m: float) -> M.MAVLink_message:
    return encode_position_setpoint(mav, x_m, y_m, target_system=SYSID)


@pytest.mark.timeout(90)
def test_signed_links_refuse_and_count_unsigned_forged_replayed_and_stale(tmp_path: Path) -> None:
    gcs_key, sim_key = secrets.token_bytes(32), secrets.token_bytes(32)
    gcs_file, sim_file = _key_file(tmp_path / "gcs.key", gcs_key), _key_file(tmp_path / "sim.key", sim_key)
    ports = Ports()
    report_path = tmp_path / "report.json"
    with programs(tmp_path) as start:
        start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh", "--signing-key", str(sim_file))
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh", "--report", str(report_path),
                   "--signing-key", str(gcs_file), "--sim-signing-key", str(sim_file))
        gs = GroundStation(ports.gcs, signing=Signing(gcs_key))
        sent_frames: list[bytes] = []

        def keep_alive(x_m: float = 1.0, y_m: float = 1.0) -> None:
            data = _setpoint(gs.mav, x_m, y_m).pack(gs.mav)  # signed by the link's own encoder
            gs.link.endpoint.send(data)
            sent_frames.append(bytes(data))

        try:
            hb = gs.wait_for(lambda r: r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcSystem() == SYSID, 10.0,
                             tick=lambda: gs.send(gs.mav.heartbeat_encode(6, 8, 0, 0, 0)), tick_s=0.5)
            assert hb is not None, ap.stderr()
            assert hb.msg.get_msgbuf()[2] & 0x01, "the vehicle's HEARTBEAT is not signed"
            # The autopilot beats before the simulator's first state unit; the count below starts from the
            # hold it takes on that unit, so wait for the hold's target (a slow start must not merge the two).
            hold = gs.wait_for(lambda r: r.msg.get_type() == "POSITION_TARGET_LOCAL_NED", 10.0,
                               tick=lambda: gs.send(gs.mav.heartbeat_encode(6, 8, 0, 0, 0)), tick_s=0.5)
            assert hold is not None, ap.stderr()
            offboard = gs.mav.command_long_encode(SYSID, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                  M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
            ack = gs.wait_for(lambda r: r.msg.get_type() == "COMMAND_ACK", 5.0,
                              tick=lambda: (keep_alive(), gs.send(offboard)))
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED, ap.stderr()

            # Each hostile sender asks for a distinct in-box target: any acceptance would move it.
            unsigned = new_mav(255, 190)
            forger = new_mav(255, 190)
            Signing(secrets.token_bytes(32)).attach(forger)
            stale = new_mav(255, 190)
            stale_signing = Signing(gcs_key, wall_clock=lambda: time.time() - 2 * STALE_WINDOW_S)
            stale_signing.attach(stale)
            replays = (sent_frames * BAD_EACH)[:BAD_EACH]  # frames already accepted, sent again
            hostile = []
            for i in range(BAD_EACH):
                hostile.append(bytes(_setpoint(unsigned, 2.0 + 0.01 * i, 2.0).pack(unsigned)))
                hostile.append(bytes(_setpoint(forger, 3.0 + 0.01 * i, 2.0).pack(forger)))
                hostile.append(bytes(_setpoint(stale, 4.0 + 0.01 * i, 2.0).pack(stale)))
                hostile.append(replays[i])
            for i, data in enumerate(hostile):
                gs.link.endpoint.send(data)
                if i % 40 == 0:  # paced so a reader stalled for 0.25 s loses none (a socket holds 256)
                    keep_alive()
                    gs.wait_for(lambda r: False, 0.05)
            for i in range(GOOD):
                keep_alive(1.0 + 0.01 * (i + 1), 1.0)
                gs.wait_for(lambda r: False, 0.02)
            target = gs.wait_for(lambda r: r.msg.get_type() == "POSITION_TARGET_LOCAL_NED"
                                 and abs(r.msg.x - (1.0 + 0.01 * GOOD)) < 1e-4, 3.0, tick=lambda: keep_alive(
                                     1.0 + 0.01 * GOOD, 1.0))
            assert target is not None, "the last signed setpoint never became the target"
            received_rejects = dict(gs.link.rejected)
        finally:
            gs.close()
        assert ap.stop() == 0, ap.stderr()
    report = json.loads(report_path.read_text())
    rejected = report["rejected_frames"]
    # targets: the initial hold, the first offboard target (1, 1), then one per distinct signed setpoint
    changes = report["targets_accepted"] - 2
    print(f"\nsigning: gcs rejects {rejected['gcs']}, sim rejects {rejected['sim']}, "
          f"signed distinct setpoints accepted {changes}/{GOOD}, ground station rejects {received_rejects}")
    assert rejected["gcs"] == {"unsigned": BAD_EACH, "bad_signature": BAD_EACH, "replay": BAD_EACH,
                               "stale_timestamp": BAD_EACH}
    assert changes == GOOD
    assert rejected["sim"] == {}
    assert received_rejects == {}
