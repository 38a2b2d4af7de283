"""MCAP recording of the telemetry topics (``autopilot --mcap PATH``), for Foxglove and PlotJuggler.

One MCAP channel per Zenoh topic, named by its key expression (``tethered/<id>/state``, ...),
``message_encoding`` ``json`` with a ``jsonschema`` schema from
:data:`autopilot.wire.zenoh_keys.SCHEMAS`, so both tools open the file without plugins. The
payloads are exactly what Zenoh carries (:func:`autopilot.wire.zenoh_keys.to_json`: units in
field names, non-finite numbers as null).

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
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer

from autopilot.wire.zenoh_keys import SCHEMAS, key, to_json

__all__ = ["METADATA_NAME", "McapLogError", "McapRecorder", "read_mcap"]

METADATA_NAME = "tethered-sitl"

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
