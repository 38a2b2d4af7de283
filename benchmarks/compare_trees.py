"""Run one benchmark in this tree and in a baseline checkout, alternately, and compare figures.

Usage: ``python benchmarks/compare_trees.py BASELINE_DIR BENCH --key a.b.c [--key ...]
[--rounds 2] [--json PATH] [-- ARGS...]``, where ARGS are the benchmark's own arguments.
``BENCH`` is a script under ``benchmarks/`` that both trees have and that writes ``--json``;
each round runs it in the baseline, then here (same interpreter), so both see the same
machine load, and the medians over rounds of each ``--key`` (a dotted path into the JSON)
are printed side by side with their ratio (this tree / baseline). Make a baseline with
``git worktree add /tmp/base <commit>``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _get(data: Any, dotted: str) -> float:
    for part in dotted.split("."):
        data = data[part]
    return float(data)


def _run(tree: Path, bench: str, extra: list[str]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "figures.json"
        subprocess.run([sys.executable, f"benchmarks/{bench}.py", "--json", str(out), *extra], cwd=tree,
                       check=True, stdout=subprocess.DEVNULL, timeout=3600)
        return json.loads(out.read_text())  # type: ignore[no-any-return]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("baseline", type=Path)
    parser.add_argument("bench")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--key", action="append", required=True, help="dotted path of a figure, repeatable")
    parser.add_argument("--json", type=Path)
    argv = sys.argv[1:] if argv is None else argv
    ours, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    args = parser.parse_args(ours)
    runs: dict[str, list[dict[str, Any]]] = {"baseline": [], "this": []}
    for _ in range(args.rounds):
        runs["baseline"].append(_run(args.baseline, args.bench, extra))
        runs["this"].append(_run(ROOT, args.bench, extra))
    result: dict[str, Any] = {"bench": args.bench, "rounds": args.rounds, "baseline": str(args.baseline),
                              "figures": {}}
    print(f"{args.bench}: median of {args.rounds} alternating rounds")
    print(f"{'figure':<40} {'baseline':>12} {'this tree':>12} {'ratio':>8}")
    for key in args.key:
        base = statistics.median(_get(r, key) for r in runs["baseline"])
        this = statistics.median(_get(r, key) for r in runs["this"])
        ratio = this / base if base else float("nan")
        result["figures"][key] = {"baseline": base, "this": this, "ratio": ratio}
        print(f"{key:<40} {base:>12.4g} {this:>12.4g} {ratio:>8.3f}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
