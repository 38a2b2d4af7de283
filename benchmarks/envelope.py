"""The declared envelope, flown by this tree and a baseline checkout in the same run.

Usage: ``python benchmarks/envelope.py [--flights N] [--seeds 0 1 3 7 11] [--baseline TREE] [--json PATH] [--out DIR]``.
The default seeds: 0 and 1, which the tuning was measured on, and 3, 7 and 11, first flown on
2026-12-25 after it, as a check on flights no change was chosen by.
For each seed, ``campaign run campaigns/envelope.toml`` (this tree's scenario file, so both
trees fly the same flights) runs as a subprocess with ``TREE`` first on ``sys.path``: first
the baseline's, then this tree's, so that both see the machine at about the same load. A
flight's inputs depend only on the seed and its index, so the two result sets are the same
flights flown by two controllers; besides each one's verdict counts, the figures name the
flights that are bad (over a limit, out of the box or lost) in one tree and not in the other.
This is the before-and-after a change to the controller reports. Compute per cycle is the
controller thread's CPU time, the one figure here that depends on the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from machine import RunConditions, tree_commit  # benchmarks/machine.py

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "campaigns" / "envelope.toml"
SEEDS = (0, 1, 3, 7, 11)  # the module docstring says why these
BAD = ("limit_violated", "left_box", "lost")
_SUMMARY_KEYS = ("flights", "arrived", "refused", "timed_out", "limit_violations", "left_box", "lost",
                 "deadline_overruns", "flights_with_overruns", "settle_s", "compute_max_ms", "flights_per_s",
                 "workers")
_LISTED = 20  # flight indices kept per list of changed flights


def verdict_changes(ours: Iterable[dict[str, Any]], baseline: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """The flights bad in one tree and not in the other, from the two trees' rows of the same flights."""
    a = {int(r["flight"]): str(r["verdict"]) for r in ours}
    b = {int(r["flight"]): str(r["verdict"]) for r in baseline}
    shared = sorted(set(a) & set(b))
    fixed = [i for i in shared if b[i] in BAD and a[i] not in BAD]
    broken = [i for i in shared if a[i] in BAD and b[i] not in BAD]
    return {"shared": len(shared), "changed": sum(1 for i in shared if a[i] != b[i]),
            "bad_only_in_baseline": len(fixed), "bad_only_here": len(broken),
            "bad_in_both": sum(1 for i in shared if a[i] in BAD and b[i] in BAD),
            "bad_only_in_baseline_flights": fixed[:_LISTED], "bad_only_here_flights": broken[:_LISTED]}


def _fly(tree: Path, seed: int, flights: int, out: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """``campaign run`` of ``tree`` on this tree's envelope: its summary and rows."""
    import pandas as pd

    env = {**os.environ, "PYTHONPATH": str(tree)}
    subprocess.run([sys.executable, "-m", "campaign", "run", str(SPEC), "--flights", str(flights),
                    "--seed", str(seed), "--out", str(out), "--no-figures"],
                   check=True, cwd=tree, env=env, stdout=subprocess.DEVNULL)
    summary = json.loads((out / "summary.json").read_text())
    table = pd.read_parquet(out / "results.parquet",
                            columns=["flight", "verdict", "limit", "limit_excess", "deadline_overruns"])
    figures = {k: summary[k] for k in _SUMMARY_KEYS}
    # over an angle limit whatever the verdict (an exit from the box hides it there), from the
    # rows, which every tree's campaign writes
    figures["over_angle_limit"] = int((table["limit"] != "").sum())
    # which flights overran, so that a slow cycle can be flown again (without --out the results are not kept)
    figures["overrun_flights"] = sorted(int(i) for i in table.loc[table["deadline_overruns"] > 0, "flight"])[:_LISTED]
    # the bad flights themselves, so that the yardstick's files can be checked to follow them all
    bad = table[table["verdict"].isin(BAD)].sort_values("flight")
    figures["bad_flights"] = [{"flight": int(r.flight), "verdict": str(r.verdict), "limit": str(r.limit),
                               "limit_excess_deg": float(r.limit_excess)} for r in bad.itertuples()]
    return figures, table[["flight", "verdict"]].to_dict("records")


def measure(flights: int, seeds: list[int], baseline: Path | None, out: Path | None = None) -> dict[str, Any]:
    """Both trees' figures per seed; each campaign's results go to ``out/{baseline,ours}-SEED``
    (kept) or, without ``out``, to a temporary directory."""
    figures: dict[str, Any] = {"flights": flights, "seeds": {}, "commit": tree_commit(ROOT)}
    if baseline is not None:
        figures["baseline_commit"] = tree_commit(baseline)
    with contextlib.ExitStack() as stack:
        tmp = str(out) if out is not None else stack.enter_context(tempfile.TemporaryDirectory())
        for seed in seeds:
            entry: dict[str, Any] = {}
            rows: dict[str, list[dict[str, Any]]] = {}
            for name, tree in (("baseline", baseline), ("ours", ROOT)):
                if tree is None:
                    continue
                entry[name], rows[name] = _fly(tree, seed, flights, Path(tmp) / f"{name}-{seed}")
                print(f"seed {seed} {name}: " + ", ".join(f"{k} {entry[name][k]}" for k in _SUMMARY_KEYS[:8]),
                      flush=True)
            if baseline is not None:
                entry["changes"] = verdict_changes(rows["ours"], rows["baseline"])
                print(f"seed {seed}: {entry['changes']}", flush=True)
            figures["seeds"][str(seed)] = entry
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, default=2000, help="flights per seed (default 2000)")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS),
                        help=f"campaign seeds (default {' '.join(map(str, SEEDS))})")
    parser.add_argument("--baseline", type=Path, help="checkout to fly side by side (main)")
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--out", type=Path, help="keep each campaign's results here, in baseline-SEED and ours-SEED "
                                                 "(default: a temporary directory)")
    args = parser.parse_args(argv)
    if args.flights < 1:
        print(f"envelope: --flights {args.flights} must be >= 1", file=sys.stderr)
        return 2
    if args.baseline is not None and not (args.baseline / "campaign").is_dir():
        print(f"envelope: --baseline {args.baseline} has no campaign package", file=sys.stderr)
        return 2
    conditions = RunConditions()
    figures = measure(args.flights, args.seeds, None if args.baseline is None else args.baseline.resolve(),
                      None if args.out is None else args.out.resolve())
    figures["conditions"] = conditions.finish()
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
