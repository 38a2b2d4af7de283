"""The timing report as terminal tables (rich), for the autopilot's exit and `gcs timing`."""

from __future__ import annotations

from typing import Any

from rich.console import Console, Group
from rich.table import Table

__all__ = ["render_report", "print_report"]

_ROWS = (("compute", "compute (estimator + OTS + MPC)"), ("estimator", "  estimator"), ("ots", "  OTS"),
         ("mpc", "  MPC"), ("response", "response (release to command)"), ("release_jitter", "release jitter"),
         ("state_age", "state age"), ("loop_delay", "loop delay compensated"),
         ("receive", "receive (simulator link, before the cycle)"), ("send", "send (encode the command)"),
         ("after_command", "after-command work"))
_BAR_WIDTH = 40


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def render_report(rep: dict[str, Any]) -> Group:
    """Tables for a report produced by :meth:`autopilot.loop.deadline.TimingMonitor.report`."""
    head = Table(title=f"Timing report ({rep.get('mode', '?')}, vehicle {rep.get('system_id', '?')})",
                 show_header=False, box=None)
    head.add_column(style="bold")
    head.add_column()
    summary = [
        ("cycles", rep["cycles"]),
        ("period / deadline", f"{rep['period_ms']:.0f} ms / {rep['deadline_ms']:.1f} ms"),
        ("misses", f"{rep['misses']} (overruns {rep['overruns']}, slips {rep['slips']}, "
                   f"periods lost {rep['periods_lost']}, longest run {rep['max_consecutive_misses']})"),
        ("fallbacks", ", ".join(f"{k} {v}" for k, v in rep["fallbacks"].items()) or "none"),
        ("input sources", ", ".join(f"{k} {v}" for k, v in rep["sources"].items()) or "-"),
        ("solver status", ", ".join(f"{k} {v}" for k, v in rep.get("solver_status", {}).items()) or "-"),
    ]
    if "stale_episodes" in rep:  # the autopilot's own counts (a bare TimingMonitor report has none)
        summary.append(("simulator link", f"stale {rep['stale_episodes']}x, restarts {rep.get('sim_restarts', 0)}, "
                                          f"loop delay over the compensation {rep.get('delay_capped_cycles', 0)}x"))
    if "shed" in rep:
        summary.append(("after-command work shed", ", ".join(f"{k} {v}" for k, v in rep["shed"].items()) or "none"))
    if rep.get("realtime_factor") is not None:
        summary.append(("real-time factor", f"{rep['realtime_factor']:.1f}x ({rep['sim_s']:.1f} s simulated)"))
    for label, value in summary:
        head.add_row(label, str(value))

    stats = Table(title="per cycle, ms")
    stats.add_column("measure")
    for col in ("p50", "p95", "p99", "max"):
        stats.add_column(col, justify="right")
    for key, label in _ROWS:
        row = rep.get(key)
        if row is not None:
            stats.add_row(label, *(_ms(row[c]) for c in ("p50", "p95", "p99", "max")))

    hist = Table(title="response-time histogram", show_header=False, box=None)
    hist.add_column(justify="right")
    hist.add_column(justify="right")
    hist.add_column()
    edges, counts = rep["response_histogram"]["edges_ms"], rep["response_histogram"]["counts"]
    peak = max(counts) if counts and max(counts) > 0 else 1
    deadline = rep["deadline_ms"]
    for i, count in enumerate(counts):
        hi = f"{edges[i + 1]:g}" if i + 1 < len(edges) else "inf"
        style = "red" if edges[i] >= deadline else "green"
        bar = "#" * (0 if count == 0 else max(1, round(_BAR_WIDTH * count / peak)))
        hist.add_row(f"{edges[i]:g}-{hi} ms", str(count), f"[{style}]{bar}[/{style}]")
    return Group(head, stats, hist)


def print_report(rep: dict[str, Any], console: Console | None = None) -> None:
    (console or Console()).print(render_report(rep))
