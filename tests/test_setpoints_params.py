"""Setpoint decoding (type_mask, frames) and the parameter table's range checks."""

from __future__ import annotations

import math

import pytest

from autopilot.params import ControllerConfig
from autopilot.wire import param_table
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.mavlink import new_mav
from autopilot.wire.setpoints import (
    POSITION_ONLY_MASK,
    Refusal,
    SetpointRequest,
    decode_setpoint,
    encode_position_setpoint,
)

POSITION_ONLY = 0b0000_1101_1111_1000  # from the MAVLink POSITION_TARGET_TYPEMASK table, written out
MAV = new_mav(255, 190)


def _sp(n: float, e: float, d: float, mask: int = POSITION_ONLY, frame: int = M.MAV_FRAME_LOCAL_NED,
        vx: float = 0.0):
    return MAV.set_position_target_local_ned_encode(0, 1, 1, frame, mask, n, e, d, vx, 0, 0, 0, 0, 0, 0, 0)


def test_the_encoder_sends_position_only_and_the_decoder_reads_it_back() -> None:
    assert POSITION_ONLY_MASK == POSITION_ONLY
    msg = encode_position_setpoint(MAV, 3.5, -2.25, target_system=7, target_component=3, time_boot_ms=2**32 + 5)
    assert (msg.target_system, msg.target_component, msg.time_boot_ms, msg.type_mask) == (7, 3, 5, POSITION_ONLY)
    assert (msg.x, msg.y, msg.z, msg.coordinate_frame) == (3.5, 0.0, 2.25, M.MAV_FRAME_LOCAL_NED)
    assert decode_setpoint(msg, (0.0, 0.0), None) == SetpointRequest((3.5, -2.25))


def test_north_down_become_planar_x_and_up() -> None:
    assert decode_setpoint(_sp(5.0, 0.0, -5.0), (0.0, 0.0), None) == SetpointRequest((5.0, 5.0))


def test_ignored_components_keep_the_active_reference() -> None:
    mask = POSITION_ONLY | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
    assert decode_setpoint(_sp(3.0, 0.0, math.nan, mask), (1.0, 2.0), None) == SetpointRequest((3.0, 2.0))


def test_offset_frame_is_relative_to_the_position() -> None:
    got = decode_setpoint(_sp(1.0, 0.0, -1.0, frame=M.MAV_FRAME_LOCAL_OFFSET_NED), (0.0, 0.0), (2.0, 3.0))
    assert got == SetpointRequest((3.0, 4.0))


@pytest.mark.parametrize("msg,words", [
    (_sp(math.nan, 0.0, -1.0), "north = nan is not a finite"),
    (_sp(1.0, 0.0, math.inf), "down = inf"),
    (_sp(1.0, 2.0, -1.0), "cannot move east"),
    (_sp(1.0, 0.0, -1.0, frame=M.MAV_FRAME_BODY_FRD), "coordinate frame"),
    (_sp(1.0, 0.0, -1.0, mask=POSITION_ONLY & ~M.POSITION_TARGET_TYPEMASK_VX_IGNORE, vx=1.0), "vx = 1"),
    (_sp(1.0, 0.0, -1.0, mask=POSITION_ONLY | M.POSITION_TARGET_TYPEMASK_FORCE_SET), "force"),
    (_sp(1.0, 0.0, -1.0, mask=POSITION_ONLY | M.POSITION_TARGET_TYPEMASK_X_IGNORE
         | M.POSITION_TARGET_TYPEMASK_Z_IGNORE), "no position"),
])
def test_unusable_setpoints_are_refused_with_the_reason(msg, words: str) -> None:
    got = decode_setpoint(msg, (0.0, 0.0), (0.0, 0.0))
    assert isinstance(got, Refusal) and words in got.reason


def test_parameters_round_trip_in_their_units() -> None:
    cfg = ControllerConfig()
    assert param_table.read(cfg, "MPC_DEADLINE_MS") == pytest.approx(20.0)
    assert param_table.read(cfg, "MPC_LIM_PSI_DEG") == pytest.approx(30.0)
    new = param_table.apply(cfg, "MPC_Q_THETA", 30.0)
    assert new.q_diag[3] == 30.0 and new.q_diag[:3] == cfg.q_diag[:3]
    assert param_table.apply(cfg, "MPC_DEADLINE_MS", 15.0).deadline_s == pytest.approx(0.015)
    assert all(len(p.name) <= 16 for p in param_table.PARAMS)


@pytest.mark.parametrize("name,value,words", [
    ("MPC_DEADLINE_MS", 150.0, "outside [1, 90] ms"),
    ("MPC_HORIZON", 40.5, "whole number"),
    ("MPC_Q_X", math.nan, "not a finite"),
    ("MPC_NOPE", 1.0, "unknown parameter"),
])
def test_out_of_range_parameters_are_refused(name: str, value: float, words: str) -> None:
    with pytest.raises(param_table.ParamRefused, match=words.replace("[", r"\[").replace("]", r"\]")):
        param_table.apply(ControllerConfig(), name, value)
