"""MCAP recording of the telemetry topics (``autopilot --mcap PATH``), for Foxglove and PlotJuggler.

One MCAP channel per Zenoh topic, named by its key expression (``tethered/<id>/state``, ...),
``message_encoding`` ``json`` with a ``jsonschema`` schema from :data:`SCHEMAS`, so both
tools open the file without plugins. The payloads are exactly what Zenoh carries
(:func:`autopilot.telemetry.to_json`: units in field names, non-finite numbers as null).

Times: a message's log time is the *simulated* time it belongs to (``time_s`` of the state
in force) added to the wall-clock epoch at which the recorder opened, so a lockstep flight
replays at simulated speed and the truth (stamped by the simulator) lines up with the
state. ``publish_time`` is the wall clock when it was recorded.

A metadata record named :data:`METADATA_NAME` carries the parameters in force
(``model`` and ``controller`` as JSON, as the flight log's header does), so a plot of the
file can draw the limits. :func:`read_mcap` reads a file back.

The writer is the ``mcap`` package's (chunked, zstd-compressed, indexed); it is
thread-safe here, since the truth arrives on a Zenoh callback thread.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer

from autopilot.telemetry import key, to_json

__all__ = ["METADATA_NAME", "SCHEMAS", "McapLogError", "McapRecorder", "read_mcap"]

METADATA_NAME = "tethered-sitl"

_NUMBER: dict[str, Any] = {"type": ["number", "null"]}  # non-finite values are written as null
_VECTOR: dict[str, Any] = {"type": "array", "items": _NUMBER}
_MATRIX: dict[str, Any] = {"type": "array", "items": _VECTOR}
_TEXT: dict[str, Any] = {"type": "string"}
_FLAG: dict[str, Any] = {"type": "boolean"}
_STATE_FIELDS = ("time_s", "x_m", "y_m", "psi_rad", "theta_rad", "vx_m_s", "vy_m_s", "psi_dot_rad_s",
                 "theta_dot_rad_s")


def _object(title: str, properties: Mapping[str, dict[str, Any]], open_ended: bool = False) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": dict(properties), "required": list(properties), "additionalProperties": open_ended}


SCHEMAS: dict[str, dict[str, Any]] = {
    "state": _object("tethered.State", {**{n: _NUMBER for n in _STATE_FIELDS}, "u_n": _VECTOR, "mode": _TEXT,
                                        "stale": _FLAG}),
    "truth": _object("tethered.Truth", {**{n: _NUMBER for n in _STATE_FIELDS}, **{n: _NUMBER for n in (
        "load_x_m", "load_y_m", "u1_n", "u2_n", "fx_n", "fy_n")}, "failsafe": _FLAG}),
    "target": _object("tethered.Target", {"reference_x_m": _NUMBER, "reference_y_m": _NUMBER, "x_ref": _VECTOR,
                                          "u_ref_n": _VECTOR, "gamma": _NUMBER, "mode": _TEXT}),
    "d_hat": _object("tethered.DisturbanceEstimate", {"time_s": _NUMBER, "d_hat": _VECTOR}),
    "plan": _object("tethered.Plan", {"time_s": _NUMBER, "dt_s": _NUMBER, "x_plan": _MATRIX, "u_plan_n": _MATRIX,
                                      "cost": _NUMBER}),
    "cycle": _object("tethered.Cycle", {
        **{n: _NUMBER for n in ("time_s", "release_jitter_ms", "state_age_ms", "loop_delay_ms", "estimator_ms",
                                "ots_ms", "mpc_ms", "compute_ms", "response_ms")},
        "iterations": {"type": ["integer", "null"]}, "status": _TEXT, "source": _TEXT,
        "fallback": {"type": ["string", "null"]}, "terminal_active": _FLAG, "gamma": _NUMBER,
        "target_status": _TEXT}),
    "timing": _object("tethered.TimingReport", {"cycles": {"type": "integer"}, "period_ms": _NUMBER,
                                                "deadline_ms": _NUMBER, "misses": {"type": "integer"}},
                      open_ended=True),
    "events": _object("tethered.Event", {"time_s": _NUMBER, "severity": {"type": "integer"}, "text": _TEXT}),
}


class McapRecorder:
    """Writes telemetry payloads as MCAP messages; :meth:`record` takes (topic, payload, simulated time)."""

    def __init__(self, path: str | Path, system_id: int, metadata: Mapping[str, Any] | None = None,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.path = Path(path)
        self.system_id = system_id
        self._wall_ns = wall_ns
        self._epoch_ns = wall_ns()
        self._fh = self.path.open("wb")
        self._writer = Writer(self._fh)
        self._writer.start(profile="", library="tethered-sitl")
        if metadata is not None:
            self._writer.add_metadata(METADATA_NAME, {name: to_json(value) if isinstance(value, Mapping) else
                                                      str(value) for name, value in metadata.items()})
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self._lock = threading.Lock()
        self.messages = 0

    def _channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            schema = SCHEMAS.get(topic)
            if schema is None:
                raise ValueError(f"no MCAP schema for telemetry topic {topic!r} (known: {', '.join(SCHEMAS)})")
            schema_id = self._writer.register_schema(name=schema["title"], encoding="jsonschema",
                                                     data=json.dumps(schema).encode())
            channel = self._writer.register_channel(topic=key(self.system_id, topic), message_encoding="json",
                                                    schema_id=schema_id)
            self._channels[topic] = channel
        return channel

    def record(self, topic: str, payload: Mapping[str, Any] | bytes, time_s: float) -> None:
        """Record one payload (a mapping, or JSON bytes as received from Zenoh) at simulated ``time_s``."""
        data = payload if isinstance(payload, bytes) else to_json(payload).encode()
        with self._lock:
            self._sequence += 1
            self._writer.add_message(self._channel(topic), log_time=self._epoch_ns + int(round(time_s * 1e9)),
                                     data=data, publish_time=self._wall_ns(), sequence=self._sequence)
            self.messages += 1

    def close(self) -> None:
        with self._lock:
            self._writer.finish()
            self._fh.close()


class McapLogError(ValueError):
    """An MCAP file that cannot be read as a tethered-sitl recording."""


def read_mcap(path: str | Path) -> tuple[dict[str, Any], dict[str, list[tuple[int, dict[str, Any]]]]]:
    """(metadata, topic -> [(log time ns, payload)]) of a recording; topics without the key prefix.

    Metadata values are parsed from JSON. Raises :class:`McapLogError` naming the problem.
    """
    path = Path(path)
    metadata: dict[str, Any] = {}
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    try:
        with path.open("rb") as fh:
            reader = make_reader(fh)
            for record in reader.iter_metadata():
                if record.name == METADATA_NAME:
                    metadata = {name: json.loads(value) for name, value in record.metadata.items()}
            for _, channel, message in reader.iter_messages(log_time_order=True):
                topic = channel.topic.split("/", 2)[-1]
                messages.setdefault(topic, []).append((message.log_time, json.loads(message.data)))
    except OSError as exc:
        raise McapLogError(f"cannot read {path}: {exc.strerror}") from exc
    except (McapError, json.JSONDecodeError, UnicodeDecodeError, ValueError) as exc:
        raise McapLogError(f"{path} is not a readable MCAP recording: {exc}") from exc
    return metadata, messages
