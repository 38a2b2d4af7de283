"""The ground station's Zenoh session: connect to the autopilot's (or a router), with a liveliness token."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from autopilot.links.telemetry import Telemetry, make_config
from gcs_cli.exit_codes import UsageError

__all__ = ["open_telemetry"]


def open_telemetry(system_id: int, connect: Sequence[str], config_file: Path | None) -> Telemetry:
    """A session declared alive as ``tethered/<id>/alive/gcs-<pid>``; a config file replaces ``connect``."""
    try:
        return Telemetry(make_config(connect=connect, config_file=config_file), system_id, f"gcs-{os.getpid()}")
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError, e.g. a malformed endpoint
        raise UsageError(f"cannot open Zenoh session (connect {', '.join(connect) or '-'}): {exc}") from exc
