"""``gcs monitor``: a live view of one vehicle's Zenoh telemetry.

Subscribes to ``tethered/<id>/**`` (state, target, d_hat, cycle, timing, events; see
:mod:`autopilot.links.telemetry`) and to the liveliness tokens under ``tethered/<id>/alive/**``
(who is alive). On a terminal the view is a rich table redrawn 4 times a second; otherwise
one plain line a second. Runs until Ctrl-C or ``duration_s``.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh
from rich.console import Console
from rich.live import Live
from rich.table import Table

from autopilot.links.telemetry import Telemetry
from autopilot.wire.zenoh_keys import key

__all__ = ["MonitorView", "monitor"]

REDRAW_INTERVAL_S = 0.25
PLAIN_LINE_INTERVAL_S = 1.0
_EVENTS_SHOWN = 3
_MAX_WAIT_S = 0.1  # longest single wait, so a stop request is seen promptly


def _fmt(payload: dict[str, Any] | None, name: str, spec: str = ".3f") -> str:
    value = None if payload is None else payload.get(name)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return format(value, spec)
    return "-" if value is None else str(value)


class MonitorView:
    """The latest payload per topic and the set of live programs; renders without I/O."""

    def __init__(self, system_id: int) -> None:
        self.system_id = system_id
        self.latest: dict[str, dict[str, Any]] = {}
        self.received_s: dict[str, float] = {}
        self.alive: set[str] = set()
        self.events: deque[str] = deque(maxlen=_EVENTS_SHOWN)
        self.bad_samples = 0
        self._prefix = key(system_id, "")

    def on_sample(self, key_expr: str, payload: bytes, now_s: float) -> None:
        topic = key_expr.removeprefix(self._prefix)
        try:
            data = json.loads(payload)
        except (UnicodeDecodeError, ValueError):
            self.bad_samples += 1
            return
        if not isinstance(data, dict):
            self.bad_samples += 1
            return
        self.latest[topic] = data
        self.received_s[topic] = now_s
        if topic == "events" and isinstance(data.get("text"), str):
            self.events.append(data["text"])

    def on_alive(self, key_expr: str, alive: bool) -> None:
        program = key_expr.removeprefix(self._prefix + "alive/")
        if alive:
            self.alive.add(program)
        else:
            self.alive.discard(program)

    def _age(self, topic: str, now_s: float) -> str:
        seen = self.received_s.get(topic)
        return "never" if seen is None else f"{now_s - seen:.1f} s ago"

    def rows(self, now_s: float) -> list[tuple[str, str]]:
        state, target, cycle, timing = (self.latest.get(t) for t in ("state", "target", "cycle", "timing"))
        d_hat = self.latest.get("d_hat", {}).get("d_hat")
        stale = " STALE" if state is not None and state.get("stale") else ""
        return [
            ("alive", ", ".join(sorted(self.alive)) or "nobody"),
            ("mode", _fmt(state, "mode") if state else _fmt(target, "mode")),
            ("state", f"x {_fmt(state, 'x_m')} m, y {_fmt(state, 'y_m')} m, vx {_fmt(state, 'vx_m_s')} m/s, "
                      f"vy {_fmt(state, 'vy_m_s')} m/s, theta {_fmt(state, 'theta_rad', '.4f')} rad"
                      f"{stale} ({self._age('state', now_s)})"),
            ("target", f"x {_fmt(target, 'reference_x_m')} m, y {_fmt(target, 'reference_y_m')} m, "
                       f"gamma {_fmt(target, 'gamma', '.3g')}"),
            ("d_hat", "-" if not isinstance(d_hat, list) else
             " ".join("-" if v is None else f"{v:+.3g}" for v in d_hat)),
            ("solve", f"MPC {_fmt(cycle, 'mpc_ms', '.2f')} ms, response {_fmt(cycle, 'response_ms', '.2f')} ms, "
                      f"{_fmt(cycle, 'status')}, fallback {_fmt(cycle, 'fallback')}"),
            ("deadline", f"misses {_fmt(timing, 'misses', 'd')} in {_fmt(timing, 'cycles', 'd')} cycles, "
                         f"fallback cycles {_fmt(timing, 'fallback_cycles', 'd')}"),
            ("events", " | ".join(self.events) or "-"),
        ]

    def table(self, now_s: float) -> Table:
        table = Table(title=f"vehicle {self.system_id} telemetry", show_header=False)
        table.add_column(style="bold")
        table.add_column()
        for label, value in self.rows(now_s):
            table.add_row(label, value)
        return table

    def line(self, now_s: float) -> str:
        wanted = ("alive", "mode", "state", "target", "solve", "deadline")
        return "; ".join(f"{label} {value}" for label, value in self.rows(now_s) if label in wanted)


def monitor(telemetry: Telemetry, console: Console, duration_s: float | None, stop: threading.Event,
            clock: Callable[[], float] = time.monotonic) -> None:
    """Show the telemetry of ``telemetry.system_id`` until ``stop`` is set or ``duration_s`` passes."""
    view = MonitorView(telemetry.system_id)
    inbox: queue.SimpleQueue[tuple[str, str, Any]] = queue.SimpleQueue()
    session = telemetry.session
    samples = session.declare_subscriber(
        key(telemetry.system_id, "**"),
        lambda s: inbox.put(("sample", str(s.key_expr), s.payload.to_bytes())))
    tokens = session.liveliness().declare_subscriber(
        key(telemetry.system_id, "alive/**"),
        lambda s: inbox.put(("alive", str(s.key_expr), s.kind == zenoh.SampleKind.PUT)), history=True)
    start = clock()
    end = math.inf if duration_s is None else start + duration_s
    live = Live(console=console, auto_refresh=False) if console.is_terminal else None
    next_draw = start
    try:
        if live is not None:
            live.start()
        while not stop.is_set() and (now := clock()) < end:
            try:
                kind, key_expr, value = inbox.get(timeout=max(0.0, min(next_draw - now, end - now, _MAX_WAIT_S)))
                if kind == "sample":
                    view.on_sample(key_expr, value, clock())
                else:
                    view.on_alive(key_expr, value)
            except queue.Empty:
                pass
            now = clock()
            if now >= next_draw:
                if live is not None:
                    live.update(view.table(now), refresh=True)
                    next_draw = now + REDRAW_INTERVAL_S
                else:
                    console.print(view.line(now), soft_wrap=True)
                    console.file.flush()
                    next_draw = now + PLAIN_LINE_INTERVAL_S
    finally:
        if live is not None:
            live.stop()
        samples.undeclare()
        tokens.undeclare()
