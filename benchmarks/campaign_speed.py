"""Campaign speed: in-process flights on a local Dask cluster against the three-process lockstep SITL.

Usage: ``python benchmarks/campaign_speed.py [--json PATH] [--flights 200] [--lockstep-sample 5]
[--workers W] [--wire-sample 3]``

(a) ``--flights`` flights of 20 s from ``campaigns/envelope.toml`` on a LocalCluster with one
    worker process per core (``flights_per_s``: flights over the time from the first
    submission to the last row; ``flights_per_s_with_startup`` counts the cluster's start).
(b) Baseline, in the same run: the first ``--lockstep-sample`` of those flights flown one at a
    time as the three-process lockstep SITL (``vehicle-sim --lockstep``, ``autopilot
    --lockstep``, a scripted ground station), as far as lockstep can fly them (at rest,
    the first target, no link delay or loss: :func:`campaign.lockstep.lockstep_flight_spec`);
    ``lockstep_flights_per_s`` over their wall time, programs' start included, and ``ratio``
    = (a) / (b). Each is also flown in-process and compared (the cross-check): ``crosscheck``
    lists per flight the verdicts, the final and largest truth difference, and the first
    differing command with each side's solve path.
(c) Where a flight's time goes, in this process: ``--wire-sample`` flights (median of each
    figure), each flown with the modelled wire and over real MAVLink bytes
    (``autopilot.links.memory``) in alternating order, and the set-up, the simulator's
    integration, the controller's compute and the rest (runner, loop, link, event loop)
    within the modelled flight.
(d) The results file: the rows of (a) written and read back by pandas as Parquet, Feather,
    CSV and JSON lines (size, median write and read time over 5 repeats), which is how the
    campaign's format was chosen.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# One BLAS thread, as Dask's nanny gives its workers: part (c) times flights in this process.
# isort: off
import autopilot.ui.one_blas_thread  # noqa: E402, F401
# isort: on

from machine import RunConditions  # noqa: E402 - benchmarks/machine.py
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

import vehicle_sim.sim  # noqa: E402
from campaign.closed_loop import Flight  # noqa: E402
from campaign.engine import run_campaign  # noqa: E402
from campaign.lockstep import cross_check  # noqa: E402
from campaign.results import read_rows  # noqa: E402
from campaign.spec import load_spec  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _where_time_goes(spec: Any, count: int) -> dict[str, Any]:
    """Per-flight wall time with the modelled wire and with real bytes; integration and controller shares."""
    integrate = vehicle_sim.sim.integrate
    spent = [0.0]

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return integrate(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - t0

    modelled, real, sim_s, ctl_s, build_s = [], [], [], [], []
    vehicle_sim.sim.integrate = timed
    try:
        for i in range(count):
            flight = spec.flight(i)
            for wire_bytes in (False, True) if i % 2 == 0 else (True, False):  # alternate which goes first
                spent[0] = 0.0
                t0 = time.perf_counter()
                one = Flight(flight, wire_bytes=wire_bytes)
                t1 = time.perf_counter()
                one.run()
                (real if wire_bytes else modelled).append(time.perf_counter() - t0)
                if not wire_bytes:
                    build_s.append(t1 - t0)
                    sim_s.append(spent[0])
                    ctl_s.append(sum(r.total_s for r in one.recorder.results))
    finally:
        vehicle_sim.sim.integrate = integrate
    return {"flights": count, "modelled_wire_s": statistics.median(modelled), "real_bytes_s": statistics.median(real),
            "real_over_modelled": statistics.median(real) / statistics.median(modelled),
            "set_up_s": statistics.median(build_s), "integration_s": statistics.median(sim_s),
            "controller_s": statistics.median(ctl_s),
            "other_s": statistics.median(m - b - i - c for m, b, i, c in zip(modelled, build_s, sim_s, ctl_s,
                                                                            strict=True))}


def _formats(rows: list[dict[str, Any]], where: Path) -> dict[str, dict[str, float]]:
    """Size (bytes) and median write / read time (s) of the rows in each candidate format."""
    import pandas as pd

    frame = pd.DataFrame(rows)
    formats = {
        "parquet": (lambda p: frame.to_parquet(p, index=False), pd.read_parquet),
        "feather": (lambda p: frame.to_feather(p), pd.read_feather),
        "csv": (lambda p: frame.to_csv(p, index=False), pd.read_csv),
        "jsonl": (lambda p: frame.to_json(p, orient="records", lines=True), lambda p: pd.read_json(p, lines=True)),
    }
    out = {}
    for name, (write, read) in formats.items():
        path = where / f"rows.{name}"
        writes, reads = [], []
        for _ in range(5):
            t0 = time.perf_counter()
            write(path)
            t1 = time.perf_counter()
            read(path)
            writes.append(t1 - t0)
            reads.append(time.perf_counter() - t1)
        out[name] = {"bytes": path.stat().st_size, "write_s": statistics.median(writes),
                     "read_s": statistics.median(reads)}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--flights", type=int, default=200)
    parser.add_argument("--lockstep-sample", type=int, default=5)
    parser.add_argument("--workers", type=int)
    parser.add_argument("--wire-sample", type=int, default=8)
    args = parser.parse_args(argv)
    conditions = RunConditions()
    spec = load_spec(ROOT / "campaigns" / "envelope.toml")
    console = Console(highlight=False)
    where = _where_time_goes(spec, args.wire_sample) if args.wire_sample > 0 else None
    with tempfile.TemporaryDirectory(prefix="campaign-speed-") as tmp:
        t0 = time.perf_counter()
        summary = run_campaign(spec, args.flights, Path(tmp), workers=args.workers, progress=False).summary
        with_startup = args.flights / (time.perf_counter() - t0)
        formats = _formats(read_rows(Path(tmp)), Path(tmp))
    checks = []
    for i in range(args.lockstep_sample):
        checks.append(cross_check(spec.flight(i)))
        console.print(f"lockstep {i}: {checks[-1]['lockstep_wall_s']:.2f} s, verdicts "
                      f"{checks[-1]['verdict']} / {checks[-1]['process_verdict']}, final difference "
                      f"{checks[-1]['final_diff_m']:.2e} m")
    lockstep_s = sum(c["lockstep_wall_s"] for c in checks)
    lockstep_rate = len(checks) / lockstep_s if checks else None
    out: dict[str, Any] = {
        "flights": summary["flights"], "workers": summary["workers"], "flights_per_s": summary["flights_per_s"],
        "flights_per_s_with_startup": with_startup, "lockstep_flights": len(checks),
        "lockstep_flights_per_s": lockstep_rate,
        "ratio": summary["flights_per_s"] / lockstep_rate if lockstep_rate else None,
        "verdicts": {k: summary[k] for k in ("arrived", "refused", "timed_out", "limit_violations", "left_box",
                                             "lost")},
        "deadline_overruns": summary["deadline_overruns"], "where_time_goes": where, "formats": formats,
        "crosscheck": {"flights": len(checks),
                       "same_verdict": sum(c["verdict"] == c["process_verdict"] for c in checks),
                       "final_within_1mm": sum(c["final_diff_m"] <= 1e-3 for c in checks),
                       "bit_identical": sum(c["first_difference"] is None for c in checks),
                       "per_flight": checks},
    }
    table = Table(title="campaign speed (20 s flights, campaigns/envelope.toml)")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_row(f"in-process on {out['workers']} workers: flights/s", f"{out['flights_per_s']:.2f}")
    table.add_row("  with the cluster's start", f"{with_startup:.2f}")
    if lockstep_rate:
        table.add_row(f"lockstep SITL, one at a time ({len(checks)} flights): flights/s", f"{lockstep_rate:.3f}")
        table.add_row("ratio", f"x{out['ratio']:.1f}")
    cc = out["crosscheck"]
    table.add_row("cross-check: same verdict / final within 1 mm / bit-identical",
                  f"{cc['same_verdict']} / {cc['final_within_1mm']} / {cc['bit_identical']} of {cc['flights']}")
    if where:
        table.add_row("one flight, modelled wire / real bytes (s)",
                      f"{where['modelled_wire_s']:.3f} / {where['real_bytes_s']:.3f}")
        table.add_row("  of which set-up / integration / controller / the rest (s)",
                      f"{where['set_up_s']:.3f} / {where['integration_s']:.3f} / {where['controller_s']:.3f} / "
                      f"{where['other_s']:.3f}")
    for name, f in formats.items():
        table.add_row(f"results as {name}: KB, write / read ms",
                      f"{f['bytes'] / 1e3:.0f}, {f['write_s'] * 1e3:.1f} / {f['read_s'] * 1e3:.1f}")
    console.print(table)
    if args.json:
        out["conditions"] = conditions.finish()
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
