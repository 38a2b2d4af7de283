"""Campaign outputs: one row per flight in a Parquet file, the summary JSON, the run's metadata.

A results directory holds ``results.parquet`` (one row per flight, the columns of
:func:`campaign.closed_loop.outcome`: the drawn inputs, the verdict, the metrics),
``summary.json`` (counts by verdict and the figures of the run), ``campaign.json`` (the
scenario file's text and the seed, so a replay or a resume needs nothing else) and
``figures/``. Parquet was chosen by measurement against CSV and Feather (README, campaign
section): smallest, and read back with its column types.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from campaign.closed_loop import VERDICTS
from campaign.spec import CampaignSpec, SpecError, parse_spec

__all__ = ["ResultsError", "load_meta", "read_rows", "summarise", "write_meta", "write_rows", "write_summary"]

RESULTS_FILE = "results.parquet"
SUMMARY_FILE = "summary.json"
META_FILE = "campaign.json"
# Measured on the machine that ran the flight, not properties of the flight: a replay may differ here.
TIMING_COLUMNS = ("compute_p99_ms", "compute_max_ms", "deadline_overruns")


class ResultsError(ValueError):
    """A results directory or file is missing, unreadable or of another campaign."""


def results_path(path: str | Path) -> Path:
    """The Parquet file of a results directory (or the file itself)."""
    path = Path(path)
    return path / RESULTS_FILE if path.is_dir() else path


def write_rows(rows: Iterable[dict[str, Any]], out_dir: Path) -> Path:
    """Write the rows (sorted by flight) atomically; returns the file."""
    import pandas as pd

    frame = pd.DataFrame(sorted(rows, key=lambda r: r["flight"]))
    path = out_dir / RESULTS_FILE
    tmp = path.with_suffix(".parquet.tmp")
    frame.to_parquet(tmp, index=False)
    os.replace(tmp, path)
    return path


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a results file or directory."""
    import pandas as pd

    file = results_path(path)
    if not file.exists():
        raise ResultsError(f"no results at {file}")
    try:
        frame = pd.read_parquet(file)
    except (OSError, ValueError) as exc:
        raise ResultsError(f"cannot read results {file}: {exc}") from exc
    return frame.to_dict("records")


def write_meta(out_dir: Path, spec: CampaignSpec) -> None:
    (out_dir / META_FILE).write_text(json.dumps({"name": spec.name, "seed": spec.seed, "spec": spec.source},
                                                indent=1) + "\n")


def load_meta(results: str | Path) -> CampaignSpec:
    """The campaign (scenario and seed) that produced a results directory."""
    import tomllib

    base = Path(results)
    base = base if base.is_dir() else base.parent
    try:
        meta = json.loads((base / META_FILE).read_text())
    except OSError as exc:
        raise ResultsError(f"{base} has no readable {META_FILE}: {exc.strerror}") from exc
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{base / META_FILE} is not JSON: {exc}") from exc
    try:
        return parse_spec(tomllib.loads(meta["spec"]), name=meta["name"], source=meta["spec"]).with_seed(meta["seed"])
    except (KeyError, tomllib.TOMLDecodeError, SpecError) as exc:
        raise ResultsError(f"{base / META_FILE}: the recorded scenario is unusable: {exc}") from exc


def _percentile(values: list[float], q: float) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.percentile(finite, q)) if finite else None


def summarise(rows: list[dict[str, Any]], spec: CampaignSpec, *, flights_per_s: float, wall_s: float,
              workers: int, engine: str, partial: bool, requested: int) -> dict[str, Any]:
    """The summary JSON of a run: counts by verdict (keys of the issue), speed, worst cases.

    A flight has one verdict, the worst it earned (lost, then out of the box, then over an
    angle limit); ``over_angle_limit`` counts every flight over an angle limit by more than
    the tolerance, whatever its verdict, so that an exit from the box does not hide one."""
    counts = {v: sum(1 for r in rows if r["verdict"] == v) for v in VERDICTS}
    settle = [r["settle_s"] for r in rows if r["verdict"] == "arrived"]
    worst = sorted(rows, key=lambda r: (VERDICTS.index(r["verdict"]), r["max_psi_minus_theta_deg"]), reverse=True)
    return {
        "name": spec.name, "seed": spec.seed, "flights": len(rows), "requested": requested, "partial": partial,
        "arrived": counts["arrived"], "refused": counts["refused"], "timed_out": counts["timed_out"],
        "limit_violations": counts["limit_violated"], "left_box": counts["left_box"], "lost": counts["lost"],
        "over_angle_limit": sum(1 for r in rows if r["limit"]),
        "deadline_overruns": int(sum(r["deadline_overruns"] for r in rows)),
        "flights_with_overruns": sum(1 for r in rows if r["deadline_overruns"] > 0),
        "fallback_cycles": int(sum(r["fallbacks"] for r in rows)),
        "settle_s": {"p50": _percentile(settle, 50), "p95": _percentile(settle, 95), "max": _percentile(settle, 100)},
        "max_psi_deg": max((r["max_psi_deg"] for r in rows), default=None),
        "max_psi_minus_theta_deg": max((r["max_psi_minus_theta_deg"] for r in rows), default=None),
        "compute_max_ms": max((r["compute_max_ms"] for r in rows), default=None),
        "flights_per_s": flights_per_s, "wall_s": wall_s, "workers": workers, "engine": engine,
        "worst": [{k: r[k] for k in ("flight", "verdict", "limit", "limit_excess", "max_psi_deg",
                                     "max_psi_minus_theta_deg", "wind_n", "step_m", "final_error_m", "refusal")}
                  for r in worst[:10]],
    }


def write_summary(summary: dict[str, Any], out_dir: Path, json_path: Path | None = None) -> None:
    text = json.dumps(summary, indent=1, default=float) + "\n"
    (out_dir / SUMMARY_FILE).write_text(text)
    if json_path is not None:
        json_path.write_text(text)
