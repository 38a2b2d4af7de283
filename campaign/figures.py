"""Figures of a campaign: verdict map over wind and step distance, settle-time distribution, worst cases.

matplotlib is imported here only (and lazily by the CLI), with the Agg canvas: no display needed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from campaign.closed_loop import VERDICTS

__all__ = ["write_figures"]

_COLOURS = {"arrived": "tab:green", "refused": "tab:gray", "timed_out": "tab:orange",
            "limit_violated": "tab:purple", "left_box": "tab:red", "lost": "black"}
_WORST_COLUMNS = ("flight", "verdict", "limit", "max_psi_deg", "max_psi_minus_theta_deg", "wind_n", "step_m")


def _figure(size_in: tuple[float, float]) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def write_figures(rows: list[dict[str, Any]], out_dir: Path, title: str) -> list[Path]:
    """``verdict_map.png``, ``settle_time.png`` and ``worst_cases.png`` in ``out_dir``; returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, ax = _figure((7.0, 5.0))
    for verdict in VERDICTS:
        pick = [r for r in rows if r["verdict"] == verdict]
        if pick:
            ax.scatter([r["wind_n"] for r in pick], [r["step_m"] for r in pick], s=10, c=_COLOURS[verdict],
                       label=f"{verdict} ({len(pick)})")
    ax.set_xlabel("steady wind (N)")
    ax.set_ylabel("step distance to the last target (m)")
    ax.set_title(f"{title}: verdict per flight")
    ax.legend(loc="upper left", fontsize=8)
    paths.append(out_dir / "verdict_map.png")
    fig.savefig(paths[-1], dpi=110)

    fig, ax = _figure((7.0, 4.0))
    settle = [r["settle_s"] for r in rows if r["verdict"] == "arrived" and math.isfinite(r["settle_s"])]
    if settle:
        ax.hist(settle, bins=40, color="tab:green")
    ax.set_xlabel("settle time after the last target (s)")
    ax.set_ylabel("flights")
    ax.set_title(f"{title}: settle time of the {len(settle)} arrived flights")
    paths.append(out_dir / "settle_time.png")
    fig.savefig(paths[-1], dpi=110)

    worst = sorted(rows, key=lambda r: (VERDICTS.index(r["verdict"]), r["max_psi_minus_theta_deg"]),
                   reverse=True)[:15]
    fig, ax = _figure((9.0, 0.6 + 0.3 * max(1, len(worst))))
    ax.axis("off")
    cells = [[f"{r[c]:.2f}" if isinstance(r[c], float) else str(r[c]) for c in _WORST_COLUMNS] for r in worst]
    if cells:
        table = ax.table(cellText=cells, colLabels=list(_WORST_COLUMNS), loc="center")
        table.auto_set_font_size(False)
        table.set_fontsize(9)
    ax.set_title(f"{title}: worst flights")
    paths.append(out_dir / "worst_cases.png")
    fig.savefig(paths[-1], dpi=110)
    return paths
