"""Flight records: a per-cycle JSON-lines log and a MAVLink telemetry log (``.tlog``).

**Flight log** (``autopilot --flight-log PATH``): UTF-8 JSON lines. The first line is a
header ``{"format": "tethered-sitl-flight-log", "version": 1, "model": {...},
"controller": {...}}`` with the parameters in force; every further line is one control
cycle::

    {"time_s": 12.3,              # simulated time of the state used (s)
     "state": [8 floats],         # x_m, y_m, psi_rad, theta_rad, vx_m_s, vy_m_s, psi_dot, theta_dot
     "reference_m": [x, y], "x_ref": [8], "u_ref_n": [2], "d_hat": [8],
     "u_n": [2], "cost": 1.2, "gamma": 0.8, "terminal_active": false,
     "estimator_ms": .., "ots_ms": .., "mpc_ms": .., "compute_ms": .., "response_ms": ..,
     "loop_delay_ms": ..,         # measurement-to-actuation delay compensated
     "deadline_ms": 20.0, "source": "qp", "fallback": null, "status": "solved",
     "mode": "OFFBOARD", "stale": false}

Non-finite numbers are written as ``null``. :func:`read_flight_log` returns the header
and the cycles as column arrays (what ``gcs plot`` uses).

**Telemetry log** (``autopilot --tlog PATH``): every MAVLink message the vehicle sends to
its ground stations, recorded once (not once per link) in one sequence stream, and every
message it receives from them, each preceded by its wall-clock time as a big-endian uint64
of microseconds since the Unix epoch: the ``.tlog`` format that MAVProxy writes and
pymavlink's ``mavlogdump.py`` reads. ``--tlog-sim PATH`` records the simulator link the
same way. The file is flushed at least every :data:`TLOG_FLUSH_S` while frames come, so a
killed autopilot leaves a readable log.
"""

from __future__ import annotations

import dataclasses
import json
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from autopilot.errors import TetheredError
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.wire.zenoh_keys import to_json

__all__ = ["FlightLog", "FlightLogError", "TlogWriter", "read_flight_log"]

FORMAT = "tethered-sitl-flight-log"
VERSION = 1
TLOG_FLUSH_S = 0.5  # the .tlog is flushed at least this often while frames come


class FlightLogError(TetheredError, ValueError):
    """A flight log cannot be read: wrong format, version or a malformed line."""


class FlightLog:
    """Appends one JSON line per cycle; flushes every ``flush_every`` lines."""

    def __init__(self, path: str | Path, model: VehicleParams, config: ControllerConfig,
                 flush_every: int = 10) -> None:
        self.path = Path(path)
        self._fh: IO[str] = _open_for_writing(self.path, "w", "flight log")
        self._flush_every = flush_every
        self._pending = 0
        self.lines = 0
        self._fh.write(to_json({"format": FORMAT, "version": VERSION, "model": dataclasses.asdict(model),
                                "controller": dataclasses.asdict(config)}) + "\n")

    def write(self, record: dict[str, Any]) -> None:
        self._fh.write(to_json(record) + "\n")
        self.lines += 1
        self._pending += 1
        if self._pending >= self._flush_every:
            self._fh.flush()
            self._pending = 0

    def close(self) -> None:
        self._fh.close()


def read_flight_log(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Header and per-cycle columns (numeric columns as float arrays, null as NaN)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise FlightLogError(f"cannot read flight log {path}: {exc.strerror}") from exc
    if not lines:
        raise FlightLogError(f"{path} is empty")
    try:
        header = json.loads(lines[0])
        rows = [json.loads(line) for line in lines[1:] if line.strip()]
    except json.JSONDecodeError as exc:
        raise FlightLogError(f"{path}: malformed JSON line ({exc})") from exc
    if header.get("format") != FORMAT or header.get("version") != VERSION:
        raise FlightLogError(f"{path} is not a {FORMAT} version {VERSION} file")
    columns: dict[str, np.ndarray] = {}
    for name in (rows[0].keys() if rows else ()):
        values = [row.get(name) for row in rows]
        if all(v is None or isinstance(v, (int, float, list)) and not isinstance(v, bool) for v in values):
            try:
                columns[name] = np.array([np.nan if v is None else v for v in values], dtype=float)
                continue
            except ValueError:
                pass  # ragged lists: keep as objects
        columns[name] = np.array(values, dtype=object)
    return header, columns


class TlogWriter:
    """Writes MAVLink frames in ``.tlog`` format (timestamp, then the raw frame), flushed every ``flush_s``."""

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time, flush_s: float = TLOG_FLUSH_S) -> None:
        self.path = Path(path)
        self._fh = _open_for_writing(self.path, "wb", "tlog")
        self._clock = clock
        self._flush_s = flush_s
        self._flushed_s = clock()
        self.frames = 0

    def __call__(self, frame: bytes) -> None:
        now = self._clock()
        self._fh.write(struct.pack(">Q", int(now * 1e6)) + frame)
        self.frames += 1
        if now - self._flushed_s >= self._flush_s:
            self._fh.flush()
            self._flushed_s = now

    def close(self) -> None:
        self._fh.close()


def _open_for_writing(path: Path, mode: str, what: str) -> Any:
    """``path`` opened with ``mode``; FlightLogError naming the file when the system refuses."""
    try:
        return path.open(mode, encoding="utf-8") if "b" not in mode else path.open(mode)
    except OSError as exc:
        raise FlightLogError(f"cannot write {what} {path}: {exc.strerror}") from exc
