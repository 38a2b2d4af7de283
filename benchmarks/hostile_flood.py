"""What a MAVLink flood costs: the parser per datagram, and the 10 Hz loop's compute in flight.

Usage: ``python benchmarks/hostile_flood.py [--json PATH] [--only parse|flight] [--pairs 2]
[--flight-s 60]``

(a) Parse. 2,000 hostile datagrams of each kind of ``tests.hostile_link`` (random bytes,
    truncated and oversized frames, valid-CRC junk, MAVLink 1, unknown ids, extreme values,
    wrong targets) through :class:`autopilot.links.transport.MavlinkLink`, which cuts a datagram
    into frames by their headers, against the baseline of the same link before that change:
    the whole datagram fed to pymavlink's stream parser, which resynchronises byte by byte.
    Figures: microseconds per datagram by kind, both ways, and the ratio; median of 5.
(b) Flight. ``--pairs`` alternating clean and flooded real-time flights to (2, 3) through
    the relay (``tests.hostile_flight``), 5,000 hostile datagrams a second into each of the
    three ports for the whole flight. Figures: the autopilot's per-cycle compute pooled over
    each condition (p50, p95, p99, max), the p99 ratio flooded/clean (target <= 1.2), the
    misses, and the intake: state units received against those relayed, and the datagrams
    the kernel dropped from the autopilot's full sockets, by link. A p99 needs many cycles to
    resolve a 20 % difference: 2 pairs of 60 s give 1,200 cycles per condition.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from autopilot.links.transport import MavlinkLink  # noqa: E402
from autopilot.wire.mavlink import new_mav  # noqa: E402
from tests.hostile_flight import fly  # noqa: E402
from tests.hostile_link import KINDS, hostile_frame  # noqa: E402

PEER = ("127.0.0.1", 14550)
RATE_HZ = 5000.0


class _Replay:
    """An endpoint that hands a fixed list of datagrams to :meth:`MavlinkLink.poll`."""

    datagram = True

    def __init__(self, datagrams: list[bytes]) -> None:
        self.datagrams = datagrams

    def receive(self, limit: int | None = None) -> list[tuple[bytes, tuple[str, int]]]:
        del limit
        return [(d, PEER) for d in self.datagrams]

    def accepts(self, addr: tuple[str, int]) -> bool:
        return True

    def note_peer(self, addr: tuple[str, int]) -> None:
        pass


def _baseline(datagrams: list[bytes]) -> int:
    """The link before datagram framing: each datagram into the peer's stream parser whole."""
    parser = new_mav(1, 1)
    decoded = 0
    for data in datagrams:
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - as the link did: a parse error resets the peer
            parser = new_mav(1, 1)
            continue
        if parser.buf_len() > 0:
            parser = new_mav(1, 1)
        decoded += sum(1 for m in msgs if m.get_type() != "BAD_DATA")
    return decoded


def parse_figures(per_kind: int = 2000, repeats: int = 5) -> dict[str, Any]:
    rng, mav = random.Random(7), new_mav(200, 1)
    out: dict[str, Any] = {}
    for kind in KINDS:
        datagrams = [hostile_frame(kind, rng, mav) for _ in range(per_kind)]
        ours, base = [], []
        for _ in range(repeats):
            link = MavlinkLink(_Replay(datagrams), 1, 1)  # type: ignore[arg-type]
            t = time.perf_counter()
            link.poll()
            ours.append((time.perf_counter() - t) / per_kind * 1e6)
            t = time.perf_counter()
            _baseline(datagrams)
            base.append((time.perf_counter() - t) / per_kind * 1e6)
        o, b = statistics.median(ours), statistics.median(base)
        out[kind] = {"ours_us": o, "baseline_us": b, "ratio": b / o,
                     "mean_bytes": float(np.mean([len(d) for d in datagrams]))}
    mix_o = statistics.mean(v["ours_us"] for v in out.values())
    mix_b = statistics.mean(v["baseline_us"] for v in out.values())
    out["mix"] = {"ours_us": mix_o, "baseline_us": mix_b, "ratio": mix_b / mix_o}
    return out


def _percentiles(values: np.ndarray) -> dict[str, float]:
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(values.max()),
            "cycles": int(values.size)}


def flight_figures(pairs: int, flight_s: float) -> dict[str, Any]:
    count = int(RATE_HZ * flight_s)  # the flood outlasts the flight; the relay stops with it
    compute: dict[str, list[np.ndarray]] = {"clean": [], "flood": []}
    misses = {"clean": 0, "flood": 0}
    intake = {c: {"relayed": 0, "received": 0, "kernel_drops": {"sim": 0, "gcs": 0}} for c in compute}
    per_pair = []
    with tempfile.TemporaryDirectory(prefix="hostile-flood-") as tmp:
        for i in range(pairs):
            p99 = {}
            for condition in ("clean", "flood"):
                run = fly(Path(tmp) / f"{condition}{i}", flood=condition == "flood", flight_s=flight_s,
                          count=count, rate_hz=RATE_HZ, pool=50_000, flight_log=True)
                ms = run["cycles"]["compute_ms"]
                ms = ms[np.isfinite(ms)]
                compute[condition].append(ms)
                misses[condition] += run["report"]["misses"]
                intake[condition]["relayed"] += run["relay"]["units_down"]
                intake[condition]["received"] += run["report"]["state_units"]
                for link, n in run["kernel_drops"].items():
                    intake[condition]["kernel_drops"][link] += n
                p99[condition] = float(np.percentile(ms, 99))
            per_pair.append({"clean_p99_ms": p99["clean"], "flood_p99_ms": p99["flood"],
                             "ratio": p99["flood"] / p99["clean"]})
    pooled = {c: _percentiles(np.concatenate(v)) for c, v in compute.items()}
    return {"rate_per_port_hz": RATE_HZ, "flight_s": flight_s, "pairs": per_pair,
            "compute_ms": pooled, "p99_ratio": pooled["flood"]["p99"] / pooled["clean"]["p99"],
            "misses": misses, "state_intake": intake}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--only", choices=("parse", "flight"))
    ap.add_argument("--pairs", type=int, default=2, help="clean/flooded flight pairs (default 2)")
    ap.add_argument("--flight-s", type=float, default=60.0, help="seconds per flight (default 60)")
    args = ap.parse_args(argv)
    console = Console()
    figures: dict[str, Any] = {}
    if args.only in (None, "parse"):
        figures["parse"] = parse_figures()
        table = Table(title="hostile datagrams through the link: microseconds each (median of 5)")
        for col in ("kind", "mean bytes", "ours", "baseline (whole datagram to pymavlink)", "ratio"):
            table.add_column(col, justify="right")
        for kind, row in figures["parse"].items():
            table.add_row(kind, f"{row.get('mean_bytes', float('nan')):.0f}", f"{row['ours_us']:.1f}",
                          f"{row['baseline_us']:.1f}", f"{row['ratio']:.1f}")
        console.print(table)
    if args.only in (None, "flight"):
        figures["flight"] = fl = flight_figures(args.pairs, args.flight_s)
        table = Table(title=f"autopilot compute per cycle, {args.pairs} x {args.flight_s:g} s real-time flights "
                            f"per condition, {RATE_HZ:g} hostile datagrams/s into each port")
        for col in ("condition", "cycles", "p50 ms", "p95 ms", "p99 ms", "max ms", "misses"):
            table.add_column(col, justify="right")
        for condition, row in fl["compute_ms"].items():
            table.add_row(condition, str(row["cycles"]), f"{row['p50']:.3f}", f"{row['p95']:.3f}",
                          f"{row['p99']:.3f}", f"{row['max']:.3f}", str(fl["misses"][condition]))
        console.print(table)
        pairs = ", ".join(f"x{p['ratio']:.2f}" for p in fl["pairs"])
        console.print(f"p99 flooded / clean: x{fl['p99_ratio']:.2f} pooled (target <= 1.2); per pair {pairs}")
        for condition, row in fl["state_intake"].items():
            console.print(f"{condition}: state units received {row['received']} of {row['relayed']} relayed; "
                          f"datagrams the kernel dropped from the autopilot's sockets {row['kernel_drops']}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
