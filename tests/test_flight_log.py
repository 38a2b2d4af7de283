"""Flight records: the JSON-lines log reads back; the .tlog is what pymavlink's own reader reads."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from autopilot.links.flight_log import FlightLog, FlightLogError, TlogWriter, read_flight_log
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.wire.mavlink import new_mav


def test_flight_log_round_trips_columns_and_nulls(tmp_path: Path) -> None:
    log = FlightLog(tmp_path / "f.jsonl", VehicleParams(), ControllerConfig())
    for k in range(3):
        log.write({"time_s": 0.1 * k, "u_n": np.array([5.0, 5.0 + k]), "cost": math.nan if k == 1 else 2.0,
                   "source": "qp"})
    log.close()
    header, cols = read_flight_log(tmp_path / "f.jsonl")
    assert header["model"]["load_mass_kg"] == 0.1 and header["controller"]["horizon"] == 40
    np.testing.assert_allclose(cols["time_s"], [0.0, 0.1, 0.2])
    assert cols["u_n"].shape == (3, 2) and cols["u_n"][2, 1] == 7.0
    assert math.isnan(cols["cost"][1])
    assert list(cols["source"]) == ["qp"] * 3


def test_a_file_of_another_format_is_refused(tmp_path: Path) -> None:
    (tmp_path / "x.jsonl").write_text('{"format": "other"}\n')
    with pytest.raises(FlightLogError, match="not a tethered-sitl-flight-log"):
        read_flight_log(tmp_path / "x.jsonl")


def test_tlog_is_read_by_pymavlink(tmp_path: Path) -> None:
    path = tmp_path / "link.tlog"
    tlog = TlogWriter(path, clock=iter([1000.0, 1000.0, 1000.5]).__next__)
    mav = new_mav(1, 1)
    tlog(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
    tlog(mav.attitude_encode(10, 0.0, 0.25, 0.0, 0.0, 0.0, 0.0).pack(mav))
    tlog.close()
    reader = mavutil.mavlink_connection(str(path))
    first, second = reader.recv_match(blocking=False), reader.recv_match(blocking=False)
    assert first.get_type() == "HEARTBEAT" and second.get_type() == "ATTITUDE"
    assert second.pitch == pytest.approx(0.25)
    assert second._timestamp == pytest.approx(1000.5)


def test_tlog_is_flushed_within_its_interval_so_a_killed_writer_leaves_a_readable_log(tmp_path: Path) -> None:
    path, now = tmp_path / "link.tlog", [0.0]
    tlog = TlogWriter(path, clock=lambda: now[0], flush_s=0.5)
    mav = new_mav(1, 1)
    tlog(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
    now[0] = 0.4
    tlog(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
    assert path.stat().st_size == 0  # still buffered
    now[0] = 0.6
    tlog(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
    reader = mavutil.mavlink_connection(str(path))  # read while the writer is still open
    assert [reader.recv_match(blocking=False).get_type() for _ in range(3)] == ["HEARTBEAT"] * 3
    tlog.close()
