"""The conditions a benchmark ran in: when, on which CPU, how much of it the host took, and
which commit of each tree it measured (:func:`tree_commit`).

On a shared virtual machine a latency figure means little without the time the hypervisor
took away while it was measured. Linux counts it as *steal* (the eighth field of the ``cpu``
line of ``/proc/stat``: time this machine's CPUs were ready to run while the host ran
something else). A cycle preempted that way is late on the wall clock although its own CPU
time is short, which is how ``controller_wcet.py`` tells the two apart. Each benchmark that
records its conditions starts a :class:`RunConditions` before it measures and stores
:meth:`RunConditions.finish` under ``"conditions"`` in its JSON; ``render_docs.py`` writes
them under the benchmark's table.
"""

from __future__ import annotations

import datetime
import os
import subprocess
import time
from pathlib import Path
from typing import Any

__all__ = ["RunConditions", "cpu_model", "steal_s", "tree_commit"]

_PROC_STAT = Path("/proc/stat")
_CPUINFO = Path("/proc/cpuinfo")


def steal_s(stat_text: str, ticks_per_s: float) -> float | None:
    """Seconds of steal, summed over the CPUs, in a ``/proc/stat`` text (None if it has none)."""
    for line in stat_text.splitlines():
        fields = line.split()
        if fields and fields[0] == "cpu":
            return int(fields[8]) / ticks_per_s if len(fields) > 8 else None
    return None


def cpu_model(cpuinfo_text: str) -> str:
    """The first ``model name`` of a ``/proc/cpuinfo`` text ("unknown" without one)."""
    for line in cpuinfo_text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name":
            return value.strip()
    return "unknown"


def _read_steal() -> float | None:
    try:
        return steal_s(_PROC_STAT.read_text(), os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError):  # not Linux
        return None


class RunConditions:
    """Date, CPU, wall time, stolen time and load of one benchmark run, from its start to :meth:`finish`."""

    def __init__(self) -> None:
        self._wall_start = time.monotonic()
        self._steal_start = _read_steal()
        self._load_start = os.getloadavg()[0]
        self._date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")

    def finish(self) -> dict[str, Any]:
        """The conditions from the start until now (``steal_s`` None where the system does not count it)."""
        wall_s = time.monotonic() - self._wall_start
        steal_end = _read_steal()
        stolen = None if self._steal_start is None or steal_end is None else steal_end - self._steal_start
        try:
            cpu = cpu_model(_CPUINFO.read_text())
        except OSError:
            cpu = "unknown"
        cores = os.cpu_count() or 1
        return {"date": self._date, "cpu": cpu, "cores": cores, "wall_s": wall_s, "steal_s": stolen,
                "steal_share": None if stolen is None else stolen / (wall_s * cores),
                "loadavg_1min": [self._load_start, os.getloadavg()[0]]}


def tree_commit(tree: Path) -> str:
    """The short commit of the checkout at ``tree``, with " (modified)" when tracked files changed."""
    done = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return (done.stdout.strip() or "unknown") + (" (modified)" if dirty else "")
