"""The trajectory log: CSV, one row per emitted state unit (not per resend, not per RK4 step).

Columns: ``time_usec``, the truth state (``x_m y_m psi_rad theta_rad vx_m_s vy_m_s
psi_dot_rad_s theta_dot_rad_s``), ``load_x_m load_y_m``, the applied thrusts ``u1_n u2_n``,
the external force of the coming step ``fx_n fy_n`` and ``failsafe`` (0 or 1). Floats are
written with ``repr``, so they read back exactly and a deterministic run gives a
byte-identical file.
"""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

from vehicle_sim.sim import TruthSample

__all__ = ["COLUMNS", "TrajectoryLog", "format_row"]

COLUMNS = ("time_usec", "x_m", "y_m", "psi_rad", "theta_rad", "vx_m_s", "vy_m_s", "psi_dot_rad_s",
           "theta_dot_rad_s", "load_x_m", "load_y_m", "u1_n", "u2_n", "fx_n", "fy_n", "failsafe")


def format_row(sample: TruthSample) -> str:
    """One CSV line (with its newline) for ``sample``."""
    floats = (*sample.state, *sample.load_position_m, *sample.thrust_n, *sample.force_n)
    return ",".join((str(sample.time_usec), *map(repr, map(float, floats)), "1" if sample.failsafe else "0")) + "\n"


class TrajectoryLog:
    """Writes :func:`format_row` lines under a header to ``path``; use as a context manager."""

    def __init__(self, path: str | Path) -> None:
        self._fh: TextIO = Path(path).open("w", encoding="ascii", newline="")
        self._fh.write(",".join(COLUMNS) + "\n")

    def write(self, sample: TruthSample) -> None:
        self._fh.write(format_row(sample))

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> TrajectoryLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
