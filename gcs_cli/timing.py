"""``gcs timing``: the autopilot's deadline report, from Zenoh or from its ``--report`` file.

The report is the JSON of :meth:`autopilot.loop.deadline.TimingMonitor.report` (published on
``tethered/<id>/timing`` once a second, written by ``autopilot --report PATH`` on exit),
printed with :mod:`autopilot.ui.report_view` (tables and the response-time histogram).
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.console import Console

from autopilot.links.telemetry import Telemetry
from autopilot.ui.report_view import print_report
from autopilot.wire.zenoh_keys import key
from gcs_cli.exit_codes import Interrupted, TimedOut, UsageError

__all__ = ["REQUIRED_KEYS", "check_report", "load_report", "show_report", "wait_report"]

REQUIRED_KEYS = ("cycles", "period_ms", "deadline_ms", "misses", "overruns", "slips", "periods_lost",
                 "max_consecutive_misses", "fallbacks", "sources", "response_histogram")
_MAX_WAIT_S = 0.1


def check_report(data: Any, origin: str) -> dict[str, Any]:
    """``data`` if it is a timing report; raises UsageError naming what is missing."""
    if not isinstance(data, dict):
        raise UsageError(f"{origin}: not a timing report (a JSON object is expected)")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise UsageError(f"{origin}: not a timing report, missing {', '.join(missing)}")
    return data


def load_report(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}") from exc
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise UsageError(f"{path}: not JSON ({exc})") from exc
    return check_report(data, str(path))


def wait_report(telemetry: Telemetry, wait_s: float, stop: threading.Event,
                clock: Callable[[], float] = time.monotonic) -> dict[str, Any]:
    """The next report published on ``tethered/<id>/timing`` within ``wait_s``; raises TimedOut."""
    inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    topic = key(telemetry.system_id, "timing")
    sub = telemetry.session.declare_subscriber(topic, lambda s: inbox.put(s.payload.to_bytes()))
    deadline = clock() + wait_s
    try:
        while (now := clock()) < deadline:
            if stop.is_set():
                raise Interrupted("interrupted")
            try:
                payload = inbox.get(timeout=min(deadline - now, _MAX_WAIT_S))
            except queue.Empty:
                continue
            try:
                return check_report(json.loads(payload), topic)
            except (ValueError, UsageError):
                continue  # a malformed sample: wait for the next one
    finally:
        sub.undeclare()
    raise TimedOut(f"no timing report on {topic} within {wait_s:g} s (is the autopilot running with Zenoh?)")


def show_report(report: dict[str, Any], console: Console, as_json: bool) -> None:
    if as_json:
        console.file.write(json.dumps(report, indent=2) + "\n")
    else:
        print_report(report, console)
