"""``gcs plot``: PNG figures of one flight from the autopilot's flight log (``--flight-log``) or MCAP (``--mcap``).

An MCAP recording is read through its channels: per cycle ``state`` (position, angles,
thrusts), ``d_hat`` and ``cycle`` (response time), joined by log time; the reference and
trim input from ``target`` as of each cycle (it is published on change and at 1 Hz); the
limits from the recording's metadata.

Figures (file names under the output folder):

================  ==========================================================================
positions.png     x and y (m) against the reference
angles.png        psi, theta and psi - theta (rad) with the limits of the header's controller
thrusts.png       u1, u2 (N) with the input limit and the trim input u_ref
d_hat.png         the disturbance estimate, every component (state units per period)
response.png      histogram of the response time (ms) with the deadline
path.png          drone and load in the x-y plane; load at (x + L sin theta, y - L cos theta)
================  ==========================================================================

Plots are drawn on :class:`matplotlib.figure.Figure` with the Agg canvas: no display, no
pyplot state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from autopilot.links.flight_log import FlightLogError, read_flight_log
from autopilot.links.mcap_log import McapLogError, read_mcap
from autopilot.params import STATE_NAMES, ControllerConfig, ParameterError, VehicleParams, from_mapping
from gcs_cli.exit_codes import UsageError

__all__ = ["Flight", "load_flight", "load_position", "plot_flight"]

# Column name -> width (0: one number per cycle).
_REQUIRED = {"time_s": 0, "state": 8, "reference_m": 2, "u_n": 2, "u_ref_n": 2, "d_hat": 8, "response_ms": 0}


@dataclass(frozen=True, eq=False)
class Flight:
    """One flight log as arrays: ``n`` cycles, SI units unless the name says otherwise."""

    model: VehicleParams
    config: ControllerConfig
    time_s: np.ndarray  # (n,)
    state: np.ndarray  # (n, 8)
    reference_m: np.ndarray  # (n, 2)
    u_n: np.ndarray  # (n, 2)
    u_ref_n: np.ndarray  # (n, 2)
    d_hat: np.ndarray  # (n, 8)
    response_ms: np.ndarray  # (n,), NaN where no command was sent


def load_position(state: np.ndarray, tether_length_m: float) -> np.ndarray:
    """Load position (n, 2) in m for states (n, 8): ``(x + L sin theta, y - L cos theta)``."""
    theta = state[:, 3]
    return np.column_stack([state[:, 0] + tether_length_m * np.sin(theta),
                            state[:, 1] - tether_length_m * np.cos(theta)])


_MCAP_MAGIC = b"\x89MCAP"


def load_flight(path: Path) -> Flight:
    """Read and check a flight log or MCAP recording; raises :class:`UsageError` naming what is wrong."""
    try:
        with path.open("rb") as fh:
            is_mcap = fh.read(len(_MCAP_MAGIC)) == _MCAP_MAGIC
    except OSError:
        is_mcap = False  # the flight-log reader names the problem
    if is_mcap:
        return _load_mcap(path)
    try:
        header, columns = read_flight_log(path)
    except FlightLogError as exc:
        raise UsageError(str(exc)) from exc
    model, config = _parameters(header, f"{path}: bad header")
    if not columns:
        raise UsageError(f"{path} has a header but no cycles")
    cycles = len(next(iter(columns.values())))
    arrays: dict[str, np.ndarray] = {}
    for name, width in _REQUIRED.items():
        column = columns.get(name)
        shape = (cycles,) if width == 0 else (cycles, width)
        if column is None or column.dtype != float or column.shape != shape:
            raise UsageError(f"{path}: column {name!r} is missing or not {shape[1:] or 'scalar'} numbers")
        arrays[name] = column
    return Flight(model=model, config=config, **arrays)


def _parameters(header: dict[str, Any], problem: str) -> tuple[VehicleParams, ControllerConfig]:
    """The ``model`` and ``controller`` a log's header or metadata records; UsageError(problem) if unusable."""
    try:
        return from_mapping(VehicleParams, header["model"]), from_mapping(ControllerConfig, header["controller"])
    except (KeyError, TypeError, ParameterError) as exc:
        raise UsageError(f"{problem} ({exc})") from exc


def _load_mcap(path: Path) -> Flight:
    try:
        metadata, messages = read_mcap(path)
    except McapLogError as exc:
        raise UsageError(str(exc)) from exc
    model, config = _parameters(metadata, f"{path}: no usable tethered-sitl metadata")
    states, targets = messages.get("state", []), messages.get("target", [])
    if not states or not targets:
        raise UsageError(f"{path}: no {'state' if not states else 'target'} messages")
    times = np.array([t for t, _ in states])
    by_time = {name: {t: p for t, p in messages.get(name, [])} for name in ("d_hat", "cycle")}
    target_times = np.array([t for t, _ in targets])
    as_of = np.maximum(np.searchsorted(target_times, times, side="right") - 1, 0)

    def per_cycle(name: str, field: str, width: int) -> np.ndarray:
        rows = [by_time[name].get(t, {}).get(field) for t in times]
        return np.array([[np.nan] * width if r is None else r for r in rows], dtype=float).reshape(len(times), -1)

    fields = ("x_m", "y_m", "psi_rad", "theta_rad", "vx_m_s", "vy_m_s", "psi_dot_rad_s", "theta_dot_rad_s")
    try:
        return Flight(
            model=model, config=config, time_s=np.array([p["time_s"] for _, p in states], dtype=float),
            state=np.array([[p[f] for f in fields] for _, p in states], dtype=float),
            reference_m=np.array([[targets[i][1]["reference_x_m"], targets[i][1]["reference_y_m"]] for i in as_of],
                                 dtype=float),
            u_n=np.array([p["u_n"] for _, p in states], dtype=float),
            u_ref_n=np.array([targets[i][1]["u_ref_n"] for i in as_of], dtype=float),
            d_hat=per_cycle("d_hat", "d_hat", 8), response_ms=per_cycle("cycle", "response_ms", 1)[:, 0])
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"{path}: a message lacks a field or has the wrong shape ({exc})") from exc


def _new_figure(rows: int = 1, height_in: float = 3.2) -> tuple[Figure, Any]:
    fig = Figure(figsize=(8.0, height_in * rows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]


def _positions(f: Flight, fig: Figure, axes: Any) -> None:
    for ax, j, label in ((axes[0], 0, "x"), (axes[1], 1, "y")):
        ax.plot(f.time_s, f.state[:, j], label=f"{label} (m)")
        ax.step(f.time_s, f.reference_m[:, j], where="post", linestyle="--", color="k", label="reference")
        ax.set_ylabel(f"{label} (m)")
        ax.legend(loc="best")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Position against the reference")


def _angles(f: Flight, fig: Figure, axes: Any) -> None:
    psi, theta = f.state[:, 2], f.state[:, 3]
    series = ((psi, "psi", f.config.psi_limit_rad), (theta, "theta", f.config.state_limit),
              (psi - theta, "psi - theta", f.config.relative_angle_limit_rad))
    for ax, (values, name, limit) in zip(axes, series, strict=False):
        ax.plot(f.time_s, values, label=name)
        if limit < 1.0:  # theta's own limit is the +-10 rad box: far off this scale
            for sign in (1.0, -1.0):
                ax.axhline(sign * limit, color="r", linestyle="--", linewidth=1.0)
            ax.set_title(f"|{name}| <= {limit:.4g} rad", fontsize=9)
        ax.set_ylabel(f"{name} (rad)")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Body and load angles with the constraints")


def _thrusts(f: Flight, fig: Figure, axes: Any) -> None:
    ax = axes[0]
    for j in range(2):
        ax.step(f.time_s, f.u_n[:, j], where="post", label=f"u{j + 1} (N)")
    ax.plot(f.time_s, f.u_ref_n[:, 0], color="k", linestyle=":", label="trim u_ref")
    for sign in (1.0, -1.0):
        ax.axhline(sign * f.config.input_limit_n, color="r", linestyle="--", linewidth=1.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("thrust (N)")
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"Thrusts, limit +-{f.config.input_limit_n:g} N")


def _d_hat(f: Flight, fig: Figure, axes: Any) -> None:
    ax = axes[0]
    for j, name in enumerate(STATE_NAMES):
        ax.plot(f.time_s, f.d_hat[:, j], label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("d_hat (state units per period)")
    ax.legend(loc="best", ncol=4, fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.suptitle("Disturbance estimate")


def _response(f: Flight, fig: Figure, axes: Any) -> None:
    ax = axes[0]
    values = f.response_ms[np.isfinite(f.response_ms)]
    deadline_ms = f.config.deadline_s * 1e3
    ax.hist(values, bins=40, color="tab:blue")
    ax.axvline(deadline_ms, color="r", linestyle="--", label=f"deadline {deadline_ms:g} ms")
    misses = int(np.sum(values > deadline_ms))
    ax.set_xlabel("response time, release to command sent (ms)")
    ax.set_ylabel("cycles")
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"Response time: {values.size} cycles, {misses} over the deadline")


def _path(f: Flight, fig: Figure, axes: Any) -> None:
    ax = axes[0]
    load = load_position(f.state, f.model.tether_length_m)
    ax.plot(f.state[:, 0], f.state[:, 1], label="drone")
    ax.plot(load[:, 0], load[:, 1], label="load")
    refs = np.unique(f.reference_m, axis=0)
    ax.plot(refs[:, 0], refs[:, 1], "k+", markersize=12, label="reference")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"Path in the x-y plane (tether {f.model.tether_length_m:g} m)")


_FIGURES: dict[str, tuple[Callable[[Flight, Figure, Any], None], int, float]] = {
    "positions.png": (_positions, 2, 2.6),
    "angles.png": (_angles, 3, 2.2),
    "thrusts.png": (_thrusts, 1, 3.5),
    "d_hat.png": (_d_hat, 1, 3.5),
    "response.png": (_response, 1, 3.5),
    "path.png": (_path, 1, 6.0),
}


def plot_flight(flight: Flight, out_dir: Path) -> list[Path]:
    """Write every figure of the table above into ``out_dir`` (created); returns the paths."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create {out_dir}: {exc.strerror}") from exc
    written = []
    for name, (draw, rows, height_in) in _FIGURES.items():
        fig, axes = _new_figure(rows, height_in)
        draw(flight, fig, axes)
        path = out_dir / name
        try:
            fig.savefig(path, dpi=100)
        except OSError as exc:
            raise UsageError(f"cannot write {path}: {exc.strerror}") from exc
        written.append(path)
    return written

