"""``gcs status``: one snapshot of the vehicle from its MAVLink streams.

Collected: HEARTBEAT (mode), LOCAL_POSITION_NED (planar position and velocity),
DEBUG_VECT ``LOAD`` (x = theta rad, y = theta_dot rad/s), POSITION_TARGET_LOCAL_NED (the
active target), SYS_STATUS (sensor health, ``load`` = loop compute / period) and the
NAMED_VALUE_FLOATs of controller health (SOLVE_MS, MISSES, FALLBACKS, GAMMA, DHAT_X, DHAT_Y).
"""

from __future__ import annotations

import json
from typing import Any

from rich.console import Console
from rich.table import Table

from autopilot.wire import frames, modes
from autopilot.wire.mavlink import mavlink2
from autopilot.wire.sim_link import LOAD_VECT_NAME
from gcs_cli.exit_codes import TimedOut
from gcs_cli.link import VehicleLink, text_of

__all__ = ["CONTROLLER_VALUES", "StatusCollector", "status"]

M = mavlink2
CONTROLLER_VALUES = {"SOLVE_MS": "solve_ms", "MISSES": "misses", "FALLBACKS": "fallbacks", "GAMMA": "gamma",
                     "DHAT_X": "d_hat_x", "DHAT_Y": "d_hat_y"}  # NAMED_VALUE_FLOAT name -> JSON field


class StatusCollector:
    """The latest of each status message; :meth:`snapshot` is the JSON of ``gcs status --json``."""

    def __init__(self) -> None:
        self.sections: dict[str, dict[str, Any]] = {}
        self.controller: dict[str, float] = {}

    def on_message(self, msg: mavlink2.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            mode = modes.mode_from_heartbeat(int(msg.custom_mode))
            self.sections["mode"] = {"name": mode.value if mode else None, "custom_mode": int(msg.custom_mode),
                                     "armed": bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)}
        elif kind == "LOCAL_POSITION_NED":
            x, y = frames.planar_position_from_ned(msg.x, msg.z)
            vx, vy = frames.planar_velocity_from_ned(msg.vx, msg.vz)
            self.sections["position"] = {"x_m": x, "y_m": y, "vx_m_s": vx, "vy_m_s": vy}
        elif kind == "DEBUG_VECT" and text_of(msg.name) == LOAD_VECT_NAME:
            self.sections["load"] = {"theta_rad": msg.x, "theta_dot_rad_s": msg.y}
        elif kind == "POSITION_TARGET_LOCAL_NED":
            x, y = frames.planar_position_from_ned(msg.x, msg.z)
            self.sections["target"] = {"x_m": x, "y_m": y}
        elif kind == "SYS_STATUS":
            present = int(msg.onboard_control_sensors_present)
            healthy = int(msg.onboard_control_sensors_health)
            self.sections["health"] = {"sensors_healthy": present & healthy == present, "sensors_present": present,
                                       "sensors_health": healthy, "load_percent": msg.load / 10.0}
        elif kind == "NAMED_VALUE_FLOAT" and text_of(msg.name) in CONTROLLER_VALUES:
            self.controller[CONTROLLER_VALUES[text_of(msg.name)]] = float(msg.value)
            if len(self.controller) == len(CONTROLLER_VALUES):
                self.sections["controller"] = dict(self.controller)

    def missing(self) -> list[str]:
        return [s for s in ("mode", "position", "load", "target", "health", "controller") if s not in self.sections]

    def snapshot(self, system_id: int, endpoint: str) -> dict[str, Any]:
        return {"system_id": system_id, "link": endpoint,
                **{name: self.sections.get(name) for name in ("mode", "position", "load", "target", "health",
                                                              "controller")},
                "missing": self.missing()}


def _table(snap: dict[str, Any]) -> Table:
    table = Table(title=f"vehicle {snap['system_id']} via {snap['link']}", show_header=False)
    table.add_column(style="bold")
    table.add_column()

    def row(label: str, section: str, fmt: str) -> None:
        data = snap[section]
        table.add_row(label, "-" if data is None else fmt.format(**data))

    row("mode", "mode", "{name} (custom_mode {custom_mode:#x}, armed {armed})")
    row("position", "position", "x {x_m:.3f} m, y {y_m:.3f} m; vx {vx_m_s:.3f} m/s, vy {vy_m_s:.3f} m/s")
    row("load angle", "load", "theta {theta_rad:.4f} rad, theta_dot {theta_dot_rad_s:.4f} rad/s")
    row("target", "target", "x {x_m:.3f} m, y {y_m:.3f} m")
    row("health", "health", "sensors healthy {sensors_healthy}, loop load {load_percent:.1f} %")
    row("controller", "controller", "solve {solve_ms:.2f} ms, misses {misses:.0f}, fallbacks {fallbacks:.0f}, "
                                    "gamma {gamma:.3g}, d_hat x {d_hat_x:.3g} y {d_hat_y:.3g}")
    return table


def status(link: VehicleLink, console: Console, wait_s: float, as_json: bool) -> None:
    """Collect one of each status message within ``wait_s`` and print them; TimedOut if some never came."""
    collector = StatusCollector()
    if link.heartbeat is not None:
        collector.on_message(link.heartbeat)
    deadline = link.clock() + wait_s
    while collector.missing() and (now := link.clock()) < deadline:
        for msg in link.receive(deadline - now):
            collector.on_message(msg)
    snap = collector.snapshot(link.system_id, link.endpoint)
    if as_json:
        console.file.write(json.dumps(snap, indent=2) + "\n")
    else:
        console.print(_table(snap))
    if collector.missing():
        raise TimedOut(f"status incomplete after {wait_s:g} s: no {', '.join(collector.missing())}")
