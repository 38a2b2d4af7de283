"""The Zenoh session of each program: loopback-only set-up by default, JSON publishers, liveliness.

Key names and payload encoding are :mod:`autopilot.wire.zenoh_keys`.

By default the autopilot's session is a Zenoh *router* listening on
``tcp/127.0.0.1:<7447 + instance>``; the other programs are *peers* that connect to it and
listen on an ephemeral loopback port of their own, so that the peers can also reach each
other (the simulator's ``truth`` reaches a monitor) whichever program starts first.
Multicast scouting is off, so nothing leaves the host. A Zenoh JSON5 config file
(``--zenoh-config``) replaces those defaults wholesale, which is how telemetry joins routers
on other hosts, with TLS or access control as the file says.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from autopilot.errors import TetheredError
from autopilot.wire.zenoh_keys import key, to_json

__all__ = ["Telemetry", "TelemetryError", "make_config"]


class TelemetryError(TetheredError, ValueError):
    """A Zenoh config cannot be loaded or a session cannot be opened."""


def make_config(
    *,
    listen: Sequence[str] = ("tcp/127.0.0.1:0",),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    mode: str = "peer",
) -> zenoh.Config:
    """A session config: from ``config_file`` when given, else loopback-only defaults.

    ``mode`` is ``"router"`` for the autopilot's hub session, ``"peer"`` for the others.
    """
    if config_file is not None:
        try:
            return zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own ZError; re-raised as ours
            reason = str(exc).split(" at /", 1)[0]  # drop the Rust source location
            raise TelemetryError(f"cannot load Zenoh config {config_file}: {reason}") from exc
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


class Telemetry:
    """One Zenoh session of one program: JSON publishers per topic plus a liveliness token.

    Use as a context manager; :meth:`publish` never raises on a Zenoh fault (telemetry
    must not stop a flight), it counts the failure in :attr:`errors` instead.
    """

    def __init__(self, config: zenoh.Config, system_id: int, program: str) -> None:
        self.system_id = system_id
        self.session = zenoh.open(config)
        self._publishers: dict[str, Any] = {}
        self._token = self.session.liveliness().declare_token(key(system_id, f"alive/{program}"))
        self.errors = 0

    def publish(self, topic: str, payload: Mapping[str, Any]) -> None:
        try:
            pub = self._publishers.get(topic)
            if pub is None:
                pub = self._publishers[topic] = self.session.declare_publisher(key(self.system_id, topic))
            pub.put(to_json(payload))
        except Exception:  # noqa: BLE001 - any Zenoh or encoding fault is counted, not raised
            self.errors += 1

    def close(self) -> None:
        try:
            self._token.undeclare()
            for pub in self._publishers.values():
                pub.undeclare()
        finally:
            self.session.close()

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
