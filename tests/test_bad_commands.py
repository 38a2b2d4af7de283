"""Bad setpoints, commands and parameters: each refused with the right result and reason; nothing changes.

One real-time flight; a scripted ground station first flies to (1, 2), then sends every case.
Setpoint cases are streamed with a DO_SET_MODE(OFFBOARD) request: the answer must be DENIED
and a STATUSTEXT ``offboard refused: <reason>``. Unknown commands must be UNSUPPORTED, bad
command parameters DENIED with a reason. Bad parameter values must be answered with
PARAM_VALUE carrying the old value. Afterwards POSITION_TARGET_LOCAL_NED still shows (1, 2)
and every parameter reads as before. A few cases also go through ``python -m gcs_cli goto``.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from autopilot.wire import frames, param_table
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.statustext import StatusTextAssembler
from tests.procs import ROOT, GroundStation, Ports, programs

POS = 0b0000_1101_1111_1000  # position only
NAN, INF = math.nan, math.inf
# (label, frame, type_mask, (north, east, down), (vx, vy, vz), words in the reason)
SETPOINTS = [
    *((f"north {v}", M.MAV_FRAME_LOCAL_NED, POS, (v, 0.0, -1.0), (0, 0, 0), "not a finite") for v in (NAN, INF, -INF)),
    *((f"down {v}", M.MAV_FRAME_LOCAL_NED, POS, (1.0, 0.0, v), (0, 0, 0), "not a finite") for v in (NAN, INF, -INF)),
    *((f"x {v}", M.MAV_FRAME_LOCAL_NED, POS, (v, 0.0, -1.0), (0, 0, 0), "outside |x| <= 9.9 m")
      for v in (10.5, 12.0, -12.0, 100.0, 1e6)),
    *((f"y {v}", M.MAV_FRAME_LOCAL_NED, POS, (1.0, 0.0, -v), (0, 0, 0), "outside |y| <= 9.9 m")
      for v in (-10.5, 11.0, 50.0)),
    *((f"frame {f}", f, POS, (1.0, 0.0, -1.0), (0, 0, 0), "not supported")
      for f in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_LOCAL_ENU, 200)),
    ("velocity", M.MAV_FRAME_LOCAL_NED, POS & ~M.POSITION_TARGET_TYPEMASK_VX_IGNORE, (1.0, 0.0, -1.0), (1.0, 0, 0),
     "velocity and acceleration setpoints are not supported"),
    ("velocity nan", M.MAV_FRAME_LOCAL_NED, POS & ~M.POSITION_TARGET_TYPEMASK_VZ_IGNORE, (1.0, 0.0, -1.0),
     (0, 0, NAN), "not supported"),
    ("velocity east", M.MAV_FRAME_LOCAL_NED, POS & ~M.POSITION_TARGET_TYPEMASK_VY_IGNORE, (1.0, 0.0, -1.0),
     (0, 2.0, 0), "vy = 2"),
    ("force", M.MAV_FRAME_LOCAL_NED, POS | M.POSITION_TARGET_TYPEMASK_FORCE_SET, (1.0, 0.0, -1.0), (0, 0, 0),
     "FORCE_SET"),
    ("no position", M.MAV_FRAME_LOCAL_NED, POS | 0b111, (1.0, 0.0, -1.0), (0, 0, 0), "no position to track"),
    ("east", M.MAV_FRAME_LOCAL_NED, POS, (1.0, 0.5, -1.0), (0, 0, 0), "cannot move east"),
    ("offset out of box", M.MAV_FRAME_LOCAL_OFFSET_NED, POS, (20.0, 0.0, 0.0), (0, 0, 0), "outside |x| <= 9.9 m"),
]
UNKNOWN_COMMANDS = [31000, 65535, 12345, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND]
HOME = frames.Home()
NORTH_12_M = HOME.lat_deg + math.degrees(12.0 / frames.EARTH_RADIUS_M)  # planar x = 12 m
# (command, params, words in the reason)
DENIED_COMMANDS = [
    (M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99, 0), "is not flown here"),
    (M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 99), "is not flown here"),
    (M.MAV_CMD_DO_SET_MODE, (0, 6, 0), "must enable custom modes"),
    (M.MAV_CMD_DO_SET_MODE, (NAN, 6, 0), "must enable custom modes"),
    (M.MAV_CMD_COMPONENT_ARM_DISARM, (0,), "disarm refused"),
    (M.MAV_CMD_REQUEST_MESSAGE, (99999,), "is not available"),
    (M.MAV_CMD_SET_MESSAGE_INTERVAL, (12345, 100000), "is not streamed here"),
    (M.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, HOME.lat_deg, HOME.lon_deg + 2e-4, HOME.alt_m + 2), "planar"),
    (M.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, NAN, HOME.lon_deg, HOME.alt_m + 2), "both be given"),
    (M.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, NORTH_12_M, HOME.lon_deg, HOME.alt_m + 2), "outside |x| <= 9.9 m"),
    (M.MAV_CMD_MISSION_START, (0, 0), "no mission uploaded"),
    (M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4), "no mission uploaded"),
    (M.MAV_CMD_SET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_ATTITUDE, NAN), "is not streamed here"),
]
BAD_PARAMS = [("MPC_Q_X", v) for v in (-1.0, 1e5, NAN, INF)] + [
    ("MPC_R_U1", 0.0), ("MPC_R_U2", 1e4), ("MPC_HORIZON", 4.0), ("MPC_HORIZON", 101.0), ("MPC_HORIZON", 7.5),
    ("MPC_DIST_ALPHA", 1.0), ("MPC_DIST_ALPHA", -0.1), ("MPC_DEADLINE_MS", 0.5), ("MPC_DEADLINE_MS", 95.0),
    ("MPC_LIM_STATE", 0.1), ("MPC_LIM_STATE", 11.0), ("MPC_LIM_PSI_DEG", 0.0), ("MPC_LIM_PSI_DEG", 46.0),
    ("MPC_LIM_REL_DEG", 50.0), ("MPC_LIM_U_N", 5.0), ("MPC_LIM_U_N", 21.0), ("MPC_Q_THETA", -INF),
    ("MPC_KF_VEL_NOISE", 0.0), ("MPC_KF_F_DRIFT", -1.0), ("MPC_KF_F_DRIFT", 101.0), ("MPC_LIM_PSID_DEG", 4.0),
    ("MPC_LIM_PSID_DEG", 600.0), ("MPC_LIM_STATE", 1.5)]  # the last in range, but the target (1, 2) m is not


class Station:
    """The scripted ground station plus joined STATUSTEXTs."""

    def __init__(self, port: int) -> None:
        self.gs = GroundStation(port)
        self.mav = self.gs.mav
        self.texts: list[str] = []
        self._joiner = StatusTextAssembler()

    def _collect(self, rec) -> None:  # noqa: ANN001 - a Received
        if rec.msg.get_type() == "STATUSTEXT":
            text = self._joiner.add(1, 1, rec.msg.text, rec.msg.id, rec.msg.chunk_seq)
            if text is not None:
                self.texts.append(text)

    def wait(self, predicate, timeout_s: float, tick=None, tick_s: float = 0.3):  # noqa: ANN001
        def seen(rec) -> bool:  # noqa: ANN001
            self._collect(rec)
            return predicate(rec)
        return self.gs.wait_for(seen, timeout_s, tick=tick, tick_s=tick_s)

    def text_with(self, words: str, timeout_s: float = 1.0) -> str | None:
        found = [t for t in self.texts if words in t]
        if found:
            return found[-1]
        self.wait(lambda r: any(words in t for t in self.texts), timeout_s)
        found = [t for t in self.texts if words in t]
        return found[-1] if found else None

    def command(self, command: int, params: tuple[float, ...], tick=None):  # noqa: ANN001
        full = (tuple(params) + (0.0,) * 7)[:7]
        msg = self.mav.command_long_encode(1, 1, command, 0, *full)
        rec = self.wait(lambda r: r.msg.get_type() == "COMMAND_ACK" and r.msg.command == command, 3.0,
                        tick=lambda: ((tick() if tick else None), self.gs.send(msg)))
        return None if rec is None else rec.msg.result

    def param(self, name: str, value: float | None = None) -> float | None:
        if value is None:
            msg = self.mav.param_request_read_encode(1, 1, name.encode(), -1)
        else:
            msg = self.mav.param_set_encode(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
        rec = self.wait(lambda r: r.msg.get_type() == "PARAM_VALUE" and r.msg.param_id == name, 2.0,
                        tick=lambda: self.gs.send(msg))
        return None if rec is None else float(rec.msg.param_value)

    def target(self) -> tuple[float, float] | None:
        rec = self.wait(lambda r: r.msg.get_type() == "POSITION_TARGET_LOCAL_NED", 2.0)
        return None if rec is None else (rec.msg.x, -rec.msg.z)


def _setpoint_msg(mav, frame: int, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float]):  # noqa: ANN001
    return mav.set_position_target_local_ned_encode(0, 1, 1, frame, mask, *pos, *vel, 0, 0, 0, 0, 0)


@pytest.mark.timeout(120)
def test_bad_setpoints_commands_and_params_are_refused_and_change_nothing(tmp_path: Path) -> None:
    ports = Ports()
    tried = refused = 0
    failures: list[str] = []
    with programs(tmp_path) as start:
        start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh")
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh")
        st = Station(ports.gcs)
        try:
            assert st.gs.heartbeat() is not None, ap.stderr()  # the autopilot is up (bounded wait)
            good = _setpoint_msg(st.mav, M.MAV_FRAME_LOCAL_NED, POS, (1.0, 0.0, -2.0), (0, 0, 0))
            assert st.command(M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0),
                              tick=lambda: st.gs.send(good)) == M.MAV_RESULT_ACCEPTED, ap.stderr()
            params_before = {p.name: st.param(p.name) for p in param_table.PARAMS}
            assert None not in params_before.values()
            for label, frame, mask, pos, vel, words in SETPOINTS:
                tried += 1
                bad = _setpoint_msg(st.mav, frame, mask, pos, vel)
                st.texts.clear()
                result = st.command(M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0),
                                    tick=lambda bad=bad: st.gs.send(bad))
                text = st.text_with("offboard refused")
                if result == M.MAV_RESULT_DENIED and text is not None and words in text:
                    refused += 1
                else:
                    failures.append(f"setpoint {label}: result {result}, text {text!r}")
            for command in UNKNOWN_COMMANDS:
                tried += 1
                result = st.command(command, ())
                refused += result == M.MAV_RESULT_UNSUPPORTED
                if result != M.MAV_RESULT_UNSUPPORTED:
                    failures.append(f"command {command}: result {result}")
            for command, params, words in DENIED_COMMANDS:
                tried += 1
                st.texts.clear()
                result = st.command(command, params)
                text = st.text_with(words)
                if result == M.MAV_RESULT_DENIED and text is not None:
                    refused += 1
                else:
                    failures.append(f"command {command} {params}: result {result}, text {text!r}")
            for name, value in BAD_PARAMS:
                tried += 1
                answer = st.param(name, value)
                if answer is not None and answer == pytest.approx(params_before[name]):
                    refused += 1
                else:
                    failures.append(f"param {name} = {value}: answered {answer}, before {params_before[name]}")
            tried += 1
            st.texts.clear()
            st.gs.send(st.mav.param_set_encode(1, 1, b"MPC_BOGUS", 1.0, M.MAV_PARAM_TYPE_REAL32))
            if st.text_with("unknown parameter 'MPC_BOGUS'") is not None:
                refused += 1
            else:
                failures.append("param MPC_BOGUS: no refusal text")
            param_texts = [t for t in st.texts if t.startswith("param set refused")]
            target = st.target()
            params_after = {p.name: st.param(p.name) for p in param_table.PARAMS}
        finally:
            st.gs.close()
        codes = []
        # gcs goto shows the first 50-byte STATUSTEXT chunk of the reason (gcs_cli.goto does not join chunks)
        for args, words in ((["12", "0"], "x = 12 m"), (["0", "-10.5"], "y = -10.5 m"), (["3", "11"], "y = 11 m")):
            tried += 1
            gcs = subprocess.run([sys.executable, "-m", "gcs_cli", "goto", *args, "--link",
                                  f"udpout:127.0.0.1:{ports.gcs}", "--timeout", "10"], cwd=ROOT,
                                 capture_output=True, text=True, timeout=30)
            codes.append(gcs.returncode)
            if gcs.returncode == 3 and "refused by the autopilot" in gcs.stderr and words in gcs.stderr:
                refused += 1
            else:
                failures.append(f"gcs goto {args}: exit {gcs.returncode}, {gcs.stderr.strip()!r}")
        tried += 1
        gcs = subprocess.run([sys.executable, "-m", "gcs_cli", "goto", "nan", "1", "--link",
                              f"udpout:127.0.0.1:{ports.gcs}"], cwd=ROOT, capture_output=True, text=True, timeout=30)
        codes.append(gcs.returncode)
        refused += gcs.returncode == 2 and "not a finite number" in gcs.stderr
        assert ap.popen.poll() is None
        assert ap.stop() == 0, ap.stderr()
    print(f"\nbad commands: {tried} tried, {refused} refused correctly; target after {target}; "
          f"param refusal texts {len(param_texts)}; gcs goto exit codes {codes}")
    assert not failures, failures
    assert tried >= 50 and refused == tried
    assert target == pytest.approx((1.0, 2.0))
    assert params_after == params_before
    assert "Traceback" not in ap.stderr()
