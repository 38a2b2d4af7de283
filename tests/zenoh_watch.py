"""Test support: a Zenoh session that records one vehicle's telemetry and liveliness, with bounded waits."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from autopilot.wire.zenoh_keys import key


@dataclass(frozen=True)
class Seen:
    """One sample as it arrived: ``topic`` is the key after ``tethered/<id>/`` (``state``, ``alive/autopilot``)."""

    t: float  # time.monotonic() at arrival
    topic: str
    kind: str  # "PUT" or "DELETE"
    data: dict[str, Any]  # the JSON payload; {} for liveliness samples


class Watch:
    """Records every ``tethered/<id>/**`` sample and every liveliness change of ``alive/**``.

    Liveliness is subscribed with ``history=True``, so tokens alive before the watch opened
    are reported as PUTs too. Use as a context manager.
    """

    def __init__(self, config: zenoh.Config, system_id: int = 1) -> None:
        self.samples: list[Seen] = []
        self._cond = threading.Condition()
        self._prefix_len = len(key(system_id, ""))
        self.session = zenoh.open(config)
        self._subs = [
            self.session.declare_subscriber(key(system_id, "**"), self._on_data),
            self.session.liveliness().declare_subscriber(key(system_id, "alive/**"), self._on_alive, history=True),
        ]

    def _record(self, sample: zenoh.Sample, data: dict[str, Any]) -> None:
        seen = Seen(time.monotonic(), str(sample.key_expr)[self._prefix_len:], str(sample.kind).rsplit(".", 1)[-1],
                    data)
        with self._cond:
            self.samples.append(seen)
            self._cond.notify_all()

    def _on_data(self, sample: zenoh.Sample) -> None:
        self._record(sample, json.loads(sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._record(sample, {})

    def mark(self) -> int:
        """The index of the next sample to arrive, for ``wait(..., since=mark)``."""
        with self._cond:
            return len(self.samples)

    def wait(self, predicate: Callable[[Seen], bool], timeout_s: float, since: int = 0) -> Seen | None:
        """The first sample from index ``since`` on that satisfies ``predicate``, waiting at most ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        i = since
        with self._cond:
            while True:
                for seen in self.samples[i:]:
                    if predicate(seen):
                        return seen
                i = len(self.samples)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()

    def __enter__(self) -> Watch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def topic_is(topic: str, kind: str = "PUT") -> Callable[[Seen], bool]:
    """A predicate: a sample of ``topic`` of ``kind``."""
    return lambda s: s.topic == topic and s.kind == kind


def event_has(words: str) -> Callable[[Seen], bool]:
    """A predicate: an ``events`` sample whose text contains ``words``."""
    return lambda s: s.topic == "events" and words in s.data.get("text", "")
