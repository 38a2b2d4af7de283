"""``gcs foxglove``: a live Foxglove view of one vehicle over the Foxglove WebSocket protocol, bridged from Zenoh.

The bridge subscribes to the vehicle's Zenoh topics, so the flight loop and its timing are
untouched, and serves them with ``foxglove-sdk``'s WebSocket server (default
``ws://127.0.0.1:8765``; in Foxglove: *Open connection* -> *Foxglove WebSocket*):

* ``/scene`` (``foxglove.SceneUpdate``, frame ``world``): the body, both arms with their
  rotors, the tether and the load, the MPC's predicted path, the target and the state box.
  Planar x is the world's x, planar y its z (up); the scene is redrawn on each ``state``
  message, at most :data:`SCENE_MAX_HZ` times a second of wall time.
* ``tethered/<id>/<topic>``: every Zenoh topic (state, truth, target, d_hat, plan, cycle,
  timing, events) as JSON with its JSON schema (:data:`autopilot.wire.zenoh_keys.SCHEMAS`),
  so the Plot panel draws the timing series (``cycle.response_ms``, ``cycle.mpc_ms``, ...)
  and the positions.

The geometry (arm length, tether length) and the box come from the parameter file given
with ``--params`` (the autopilot's ``[vehicle]`` belief and ``[controller]`` limits), else
the defaults.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import foxglove
from foxglove.channels import SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Vector3,
)

from autopilot.links.telemetry import Telemetry
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.wire.zenoh_keys import SCHEMAS, key
from gcs_cli.exit_codes import UsageError

__all__ = ["SCENE_TOPIC", "FoxgloveBridge", "serve"]

SCENE_TOPIC = "/scene"
SCENE_MAX_HZ = 30.0
FRAME = "world"
_WAIT_S = 0.1
_BODY, _ARM, _TETHER, _LOAD = Color(r=0.2, g=0.4, b=0.9, a=1.0), Color(r=0.1, g=0.1, b=0.1, a=1.0), \
    Color(r=0.5, g=0.5, b=0.5, a=1.0), Color(r=0.9, g=0.4, b=0.1, a=1.0)
_PLAN, _TARGET, _BOX = Color(r=0.1, g=0.7, b=0.2, a=1.0), Color(r=0.9, g=0.1, b=0.1, a=0.8), \
    Color(r=0.6, g=0.6, b=0.6, a=1.0)


def _point(x_m: float, y_m: float) -> Point3:
    """Planar (x, y-up) to the scene's world frame (x, 0, z-up)."""
    return Point3(x=x_m, y=0.0, z=y_m)


def _pose(x_m: float, y_m: float, psi_rad: float = 0.0) -> Pose:
    """A pose at planar (x, y) tilted by ``psi`` (counter-clockwise in the plane = -psi about world y)."""
    return Pose(position=Vector3(x=x_m, y=0.0, z=y_m),
                orientation=Quaternion(x=0.0, y=math.sin(-psi_rad / 2), z=0.0, w=math.cos(-psi_rad / 2)))


class FoxgloveBridge:
    """Turns telemetry payloads into Foxglove messages on one :class:`foxglove.Context`; pure apart from logging."""

    def __init__(self, context: foxglove.Context, system_id: int, model: VehicleParams, config: ControllerConfig,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.system_id = system_id
        self.model = model
        self.box_m = config.state_limit
        self.clock = clock
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=context)
        self.channels = {topic: foxglove.Channel(key(system_id, topic), schema=schema, context=context)
                         for topic, schema in SCHEMAS.items()}
        self._plan: list[list[float]] = []
        self._target: tuple[float, float] | None = None
        self._scene_s = -math.inf
        self.scenes = 0

    def on_sample(self, topic: str, data: bytes) -> None:
        """One Zenoh payload (JSON) of ``topic``: forward it, and redraw the scene on a state."""
        channel = self.channels.get(topic)
        if channel is None:
            return
        try:
            payload = json.loads(data)
        except (ValueError, UnicodeDecodeError):
            return  # not ours to show
        channel.log(data)
        if topic == "plan":
            self._plan = [row for row in payload.get("x_plan") or [] if row and None not in row[:2]]
        elif topic == "target":
            self._target = (payload.get("reference_x_m"), payload.get("reference_y_m"))
        elif topic == "state" and self.clock() - self._scene_s >= 1.0 / SCENE_MAX_HZ:
            update = self.scene_update(payload)
            if update is not None:
                self._scene_s = self.clock()
                self.scene.log(update)
                self.scenes += 1

    def scene_update(self, state: dict[str, Any]) -> SceneUpdate | None:
        """The scene for one ``state`` payload; None when it lacks a finite pose."""
        try:
            x, y, psi, theta = (float(state[n]) for n in ("x_m", "y_m", "psi_rad", "theta_rad"))
        except (KeyError, TypeError, ValueError):
            return None
        if not all(map(math.isfinite, (x, y, psi, theta))):
            return None
        arm, tether = self.model.arm_length_m, self.model.tether_length_m
        tips = [(x - arm * math.cos(psi), y - arm * math.sin(psi)), (x + arm * math.cos(psi), y + arm * math.sin(psi))]
        load = (x + tether * math.sin(theta), y - tether * math.cos(theta))
        entities = [
            SceneEntity(frame_id=FRAME, id="vehicle",
                        cubes=[CubePrimitive(pose=_pose(x, y, psi), size=Vector3(x=0.3, y=0.3, z=0.12), color=_BODY)],
                        lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.05,
                                             points=[_point(*tips[0]), _point(*tips[1])], color=_ARM)],
                        spheres=[SpherePrimitive(pose=_pose(*tip), size=Vector3(x=0.2, y=0.2, z=0.2), color=_BODY)
                                 for tip in tips]),
            SceneEntity(frame_id=FRAME, id="tether",
                        lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.02,
                                             points=[_point(x, y), _point(*load)], color=_TETHER)],
                        spheres=[SpherePrimitive(pose=_pose(*load), size=Vector3(x=0.25, y=0.25, z=0.25),
                                                 color=_LOAD)]),
            SceneEntity(frame_id=FRAME, id="plan",
                        lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.03,
                                             points=[_point(row[0], row[1]) for row in self._plan], color=_PLAN)]),
            SceneEntity(frame_id=FRAME, id="box",
                        lines=[LinePrimitive(type=LinePrimitiveLineType.LineLoop, thickness=0.03, color=_BOX,
                                             points=[_point(sx * self.box_m, sy * self.box_m)
                                                     for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])]),
        ]
        if self._target is not None and None not in self._target:
            entities.append(SceneEntity(frame_id=FRAME, id="target", spheres=[SpherePrimitive(
                pose=_pose(*self._target), size=Vector3(x=0.3, y=0.3, z=0.3), color=_TARGET)]))
        return SceneUpdate(entities=entities)


def serve(telemetry: Telemetry, model: VehicleParams, config: ControllerConfig, host: str, port: int,
          duration_s: float | None, stop: threading.Event, announce: Callable[[str], None],
          clock: Callable[[], float] = time.monotonic) -> int:
    """Serve the view until ``stop`` or ``duration_s``; returns the scenes sent. UsageError if the port is taken."""
    context = foxglove.Context()
    bridge = FoxgloveBridge(context, telemetry.system_id, model, config, clock)
    try:
        server = foxglove.start_server(name=f"tethered-sitl vehicle {telemetry.system_id}", host=host, port=port,
                                       context=context)
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own error for a taken port
        raise UsageError(f"cannot serve Foxglove WebSocket on {host}:{port}: {exc}") from exc
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    prefix = key(telemetry.system_id, "")
    subscriber = telemetry.session.declare_subscriber(
        key(telemetry.system_id, "*"), lambda s: inbox.put((str(s.key_expr)[len(prefix):], s.payload.to_bytes())))
    announce(f"Foxglove WebSocket on ws://{host}:{server.port} (vehicle {telemetry.system_id}); "
             "in Foxglove: Open connection -> Foxglove WebSocket")
    end = math.inf if duration_s is None else clock() + duration_s
    try:
        while not stop.is_set() and clock() < end:
            try:
                topic, data = inbox.get(timeout=_WAIT_S)
            except queue.Empty:
                continue
            bridge.on_sample(topic, data)
    finally:
        subscriber.undeclare()
        server.stop()
    return bridge.scenes
