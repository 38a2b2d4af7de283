"""Runs a campaign's flights on Dask: an embedded LocalCluster by default, or an existing scheduler.

Flights go out in batches (one task flies several, so the scheduler's per-task cost stays
small beside a flight) that shrink towards the end of the campaign, so that the workers
finish together, and come back in any order; each row depends only on the
campaign seed and the flight's index, so the results are the same whatever the engine and
the number of workers. The rows gathered so far are written every ``checkpoint_s`` and on
the way out, so Ctrl-C keeps every finished flight; with ``resume`` the flights already in
the results file are not flown again.

Ctrl-C only sets a flag (:class:`_Interrupt`) that the collecting loop reads between
batches: a ``KeyboardInterrupt`` raised wherever the main thread happened to be could land
inside a lock's release in Dask's or the progress bar's code and escape as ``RuntimeError:
cannot release un-acquired lock``, a traceback and exit status 1 instead of 130.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from campaign.closed_loop import VERDICTS, fly
from campaign.results import RESULTS_FILE, read_rows, summarise, write_meta, write_rows, write_summary
from campaign.spec import CampaignSpec

__all__ = ["RunOutcome", "fly_batch", "run_campaign"]

_SHARE = 4  # each batch is at most 1 / (_SHARE x workers) of the flights not yet batched ...
_MAX_BATCH = 16  # ... and at most this many flights: the progress bar still moves
_POLL_S = 0.05  # the collecting loop's wait between looks for finished batches and Ctrl-C


def fly_batch(spec: CampaignSpec, indices: list[int]) -> list[dict[str, Any]]:
    """Fly flights ``indices`` of ``spec`` one after another (what one Dask task does)."""
    return [fly(spec.flight(i)) for i in indices]


@dataclass
class RunOutcome:
    """What :func:`run_campaign` did: the summary written, and whether it was cut short."""

    summary: dict[str, Any]
    interrupted: bool


def _batches(indices: list[int], workers: int) -> list[list[int]]:
    """Batches that shrink towards the end (guided self-scheduling), down to one flight.

    Dask runs them in the order submitted, so the last ones are short and no worker idles
    long while another flies a large last batch.
    """
    out: list[list[int]] = []
    start = 0
    while start < len(indices):
        size = max(1, min(_MAX_BATCH, math.ceil((len(indices) - start) / max(1, workers * _SHARE))))
        out.append(indices[start:start + size])
        start += size
    return out


class _Interrupt:
    """SIGINT as a flag for the duration of a ``with`` (main thread only; an ignored SIGINT stays ignored)."""

    def __init__(self) -> None:
        self.requested = False
        self._installed = False
        self._previous: Any = None

    def _handle(self, signum: int, frame: Any) -> None:
        del signum, frame
        self.requested = True  # nothing else: the handler may run while this thread holds any lock

    def __enter__(self) -> _Interrupt:
        if threading.current_thread() is threading.main_thread():
            previous = signal.getsignal(signal.SIGINT)
            if previous is not signal.SIG_IGN:
                self._previous = signal.signal(signal.SIGINT, self._handle)
                self._installed = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._installed:  # None: a handler not set from Python, which signal() cannot put back
            signal.signal(signal.SIGINT, signal.SIG_DFL if self._previous is None else self._previous)


def _client(scheduler: str | None, workers: int) -> tuple[Any, Any]:
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        return Client(scheduler, timeout="10s"), None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           host="127.0.0.1", silence_logs=40)
    return Client(cluster), cluster


def run_campaign(spec: CampaignSpec, flights: int, out_dir: Path, *, workers: int | None = None,
                 scheduler: str | None = None, client: Any = None, resume: bool = False,
                 json_path: Path | None = None, progress: bool = True, checkpoint_s: float = 10.0,
                 on_row: Callable[[dict[str, Any]], None] | None = None) -> RunOutcome:
    """Fly flights ``0 .. flights-1`` of ``spec`` and write results, summary and metadata to ``out_dir``.

    The flights run on ``client`` (a ``dask.distributed.Client``, left open) when given,
    else on the scheduler at ``scheduler``, else on a LocalCluster of ``workers`` processes
    (default one per core) started and stopped here.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: dict[int, dict[str, Any]] = {}
    if resume and (out_dir / RESULTS_FILE).exists():
        rows = {int(r["flight"]): r for r in read_rows(out_dir) if int(r["flight"]) < flights}
    write_meta(out_dir, spec)
    todo = [i for i in range(flights) if i not in rows]
    engine = scheduler or ("client" if client is not None else "local")
    with _Interrupt() as interrupt:  # from here a Ctrl-C, even during the cluster's start, is the flag
        own = client is None and bool(todo)
        cluster = None
        if own:
            client, cluster = _client(scheduler, workers or os.cpu_count() or 1)
        n_workers = len(client.scheduler_info()["workers"]) if client is not None else 0
        counts = Counter(r["verdict"] for r in rows.values())
        interrupted = False
        started = time.perf_counter()
        flown = 0
        futures: list[Any] = []

        def save() -> dict[str, Any]:
            wall_s = time.perf_counter() - started
            if rows:
                write_rows(rows.values(), out_dir)
            rate = flown / wall_s if flown and wall_s > 0 else 0.0
            summary = summarise(list(rows.values()), spec, flights_per_s=rate, wall_s=wall_s, workers=n_workers,
                                engine=engine, partial=len(rows) < flights, requested=flights)
            write_summary(summary, out_dir, json_path)
            return summary

        try:
            if todo:
                from dask.distributed import as_completed

                futures = [client.submit(fly_batch, spec, batch, pure=False) for batch in _batches(todo, n_workers)]
                finished = as_completed(futures)
                with _progress(progress, len(todo), counts) as advance:
                    last_write = time.perf_counter()
                    while not finished.is_empty() and not interrupt.requested:
                        batch = finished.next_batch(block=False)
                        if not batch:
                            time.sleep(_POLL_S)
                        for future in batch:
                            batch_rows = future.result()
                            for row in batch_rows:
                                rows[int(row["flight"])] = row
                                counts[row["verdict"]] += 1
                                if on_row is not None:
                                    on_row(row)
                            flown += len(batch_rows)
                            advance(len(batch_rows), counts)
                        if batch and time.perf_counter() - last_write >= checkpoint_s:
                            write_rows(rows.values(), out_dir)
                            last_write = time.perf_counter()
            if interrupt.requested:
                raise KeyboardInterrupt
        except KeyboardInterrupt:  # Ctrl-C (the flag), or raised by on_row
            interrupted = True
            for future in futures:
                future.cancel()
        except BaseException:
            save()  # a failing flight stops the campaign, but the finished ones are kept
            raise
        finally:
            if own:
                client.close()
            if cluster is not None:
                cluster.close()
        summary = save()
        return RunOutcome(summary, interrupted)


class _progress:
    """A rich progress bar with the verdict counts (or nothing, when off)."""

    def __init__(self, enabled: bool, total: int, counts: Counter[str]) -> None:
        self._enabled, self._total, self._counts = enabled, total, counts
        self._bar: Any = None
        self._task: Any = None

    @staticmethod
    def _text(counts: Counter[str]) -> str:
        return "  ".join(f"{v} {counts.get(v, 0)}" for v in VERDICTS)

    def __enter__(self) -> Callable[[int, Counter[str]], None]:
        if self._enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._bar = Progress(TextColumn("flights"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                                 TextColumn("{task.fields[verdicts]}"), transient=False)
            self._bar.__enter__()
            self._task = self._bar.add_task("flights", total=self._total, verdicts=self._text(self._counts))

        def advance(n: int, counts: Counter[str]) -> None:
            if self._bar is not None:
                self._bar.update(self._task, advance=n, verdicts=self._text(counts))

        return advance

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
