"""Start-up time of ``gcs status --help``: this tree against a baseline tree, in the same run.

``python benchmarks/cli_startup.py --baseline DIR [--runs 15] [--json PATH]``: DIR is
another checkout of the project (for example ``git worktree add /tmp/base main``). The
two are run alternately (``python -m gcs_cli status --help`` with the tree as its working
directory, so each imports its own code), and the wall time of each process is measured;
prints the medians and their ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COMMAND = ["-m", "gcs_cli", "status", "--help"]


def run_once(tree: Path) -> float:
    """Wall seconds of one ``gcs status --help`` run from ``tree``."""
    start = time.perf_counter()
    subprocess.run([sys.executable, *COMMAND], cwd=tree, check=True, stdout=subprocess.DEVNULL, timeout=60)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", type=Path, required=True, help="another checkout of the project")
    p.add_argument("--runs", type=int, default=15, help="runs of each tree (default 15)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = p.parse_args(argv)
    if not (args.baseline / "gcs_cli").is_dir():
        print(f"cli_startup: {args.baseline} has no gcs_cli/ (not a checkout of this project)", file=sys.stderr)
        return 2
    ours, base = [], []
    run_once(ROOT), run_once(args.baseline)  # warm the file cache for both
    for _ in range(args.runs):
        ours.append(run_once(ROOT))
        base.append(run_once(args.baseline))
    result = {"command": "gcs status --help", "runs": args.runs,
              "ours_median_s": statistics.median(ours), "baseline_median_s": statistics.median(base)}
    result["ratio_baseline_over_ours"] = result["baseline_median_s"] / result["ours_median_s"]
    print(f"gcs status --help, median of {args.runs}: ours {result['ours_median_s']:.3f} s, "
          f"baseline {result['baseline_median_s']:.3f} s, x{result['ratio_baseline_over_ours']:.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
