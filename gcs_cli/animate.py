"""``gcs animate``: an animation of one flight log, like the paper's demo video (IV-C).

Each frame shows the drone body (a bar as long as the rotor spacing, tilted by psi), the
tether, the load, the reference and the simulated time. Frames are taken at ``fps`` per
simulated second, the state linearly interpolated between the 10 Hz cycles, so the file
plays in real time. GIF is written with Pillow (always available); MP4 needs ffmpeg.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gcs_cli.exit_codes import UsageError
from gcs_cli.plot import Flight, load_position

__all__ = ["animate_flight"]

_MARGIN_M = 1.0


def _writer(out: Path, fps: float) -> animation.AbstractMovieWriter:
    suffix = out.suffix.lower()
    if suffix == ".gif":
        return animation.PillowWriter(fps=fps)
    if suffix == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise UsageError(f"{out}: writing .mp4 needs ffmpeg, which is not installed; write a .gif")
        return animation.FFMpegWriter(fps=fps)
    raise UsageError(f"{out}: unknown animation format {out.suffix!r}; use .gif or .mp4")


def animate_flight(flight: Flight, out: Path, fps: float = 10.0) -> int:
    """Write the animation of ``flight`` to ``out`` (.gif or .mp4) at ``fps``; returns the frame count."""
    writer = _writer(out, fps)
    t = flight.time_s
    times = np.arange(t[0], t[-1] + 1e-9, 1.0 / fps)
    state = np.column_stack([np.interp(times, t, flight.state[:, j]) for j in range(8)])
    index = np.clip(np.searchsorted(t, times, side="right") - 1, 0, t.size - 1)
    reference = flight.reference_m[index]
    load = load_position(state, flight.model.tether_length_m)
    arm = flight.model.arm_length_m

    points = np.vstack([state[:, :2], load, reference])
    low, high = points.min(axis=0) - arm - _MARGIN_M, points.max(axis=0) + arm + _MARGIN_M
    fig = Figure(figsize=(6.0, 6.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    body, = ax.plot([], [], color="tab:blue", linewidth=4, solid_capstyle="round")
    tether, = ax.plot([], [], color="0.3", linewidth=1)
    mass, = ax.plot([], [], "o", color="tab:orange", markersize=10)
    target, = ax.plot([], [], "k+", markersize=14, markeredgewidth=2)
    trail, = ax.plot([], [], color="tab:blue", alpha=0.3, linewidth=1)
    label = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", family="monospace")

    try:
        with writer.saving(fig, str(out), dpi=80):
            for k in range(times.size):
                x, y, psi = state[k, 0], state[k, 1], state[k, 2]
                dx, dy = arm * np.cos(psi), arm * np.sin(psi)
                body.set_data([x - dx, x + dx], [y - dy, y + dy])
                tether.set_data([x, load[k, 0]], [y, load[k, 1]])
                mass.set_data([load[k, 0]], [load[k, 1]])
                target.set_data([reference[k, 0]], [reference[k, 1]])
                trail.set_data(state[:k + 1, 0], state[:k + 1, 1])
                label.set_text(f"t = {times[k]:6.1f} s")
                writer.grab_frame()
                if k == 0:  # the layout is the first frame's for every frame: only the artists move
                    fig.set_layout_engine("none")
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror}") from exc
    return int(times.size)
