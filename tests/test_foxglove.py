"""`gcs foxglove`: a Foxglove WebSocket client decodes the scene and the state during a lockstep flight."""

from __future__ import annotations

import base64
import json
import math
import os
import select
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from autopilot.wire.mavlink import mavlink2 as M
from tests.procs import ROOT, GroundStation, Ports, free_port, programs

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the SDK's name, and the protocol spec's
MESSAGE_DATA = 0x01  # binary opcode: subscription id (u32), log time (u64), payload


def protobuf_class(channel: dict):  # noqa: ANN201 - a generated message class
    """The message class of a protobuf channel, built from the FileDescriptorSet it advertises."""
    assert channel["schemaEncoding"] == "protobuf"
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def read_line_with(proc: subprocess.Popen, needle: str, timeout_s: float) -> str | None:
    """The first stdout line of ``proc`` containing ``needle``, waiting on the pipe (bounded)."""
    deadline, buffer = time.monotonic() + timeout_s, b""
    while (left := deadline - time.monotonic()) > 0:
        ready, _, _ = select.select([proc.stdout], [], [], left)
        if not ready:
            break
        chunk = os.read(proc.stdout.fileno(), 4096)
        if not chunk:
            break  # it exited
        buffer += chunk
        for line in buffer.decode(errors="replace").splitlines():
            if needle in line:
                return line
    return None


def test_a_foxglove_client_receives_the_scene_and_the_state_while_a_lockstep_flight_runs(tmp_path: Path) -> None:
    ports, ws_port = Ports(), free_port(socket.SOCK_STREAM)
    with programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--lockstep")
        view = subprocess.Popen([sys.executable, "-m", "gcs_cli", "foxglove", "--port", str(ws_port),
                                 "--zenoh-connect", ports.zenoh_endpoint, "--duration", "120"], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            assert read_line_with(view, "Foxglove WebSocket on", 30.0) is not None, ap.stderr()
            scenes, states = _watch(ports, ws_port, start, ap)
        finally:
            view.kill()
            view.wait(timeout=10)
        assert ap.stop() == 0, ap.stderr()
    _check(scenes, states)


def _watch(ports: Ports, ws_port: int, start, ap) -> tuple[list, list]:  # noqa: ANN001
    """Subscribe as a Foxglove client, fly a lockstep flight, return the scenes and states received."""
    with connect(f"ws://127.0.0.1:{ws_port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        channels: dict[str, dict] = {}
        while not {"/scene", "tethered/1/state", "tethered/1/cycle"} <= set(channels):
            msg = json.loads(ws.recv(timeout=10))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        state_ch = channels["tethered/1/state"]
        assert state_ch["encoding"] == "json" and state_ch["schemaEncoding"] == "jsonschema"
        assert "x_m" in json.loads(state_ch["schema"])["properties"]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": 1, "channelId": channels["/scene"]["id"]}, {"id": 2, "channelId": state_ch["id"]}]}))
        scene_class = protobuf_class(channels["/scene"])
        gs = GroundStation(ports.gcs)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            ack = gs.goto(3.0, 2.0)
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED
        finally:
            gs.close()
        sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--lockstep", "--duration", "20")
        scenes, states = [], []
        deadline = time.monotonic() + 60
        while (len(scenes) < 5 or len(states) < 5) and time.monotonic() < deadline:
            frame = ws.recv(timeout=30)
            if isinstance(frame, str):
                continue  # more advertisements or status
            opcode, sub_id, _ = struct.unpack_from("<BIQ", frame)
            assert opcode == MESSAGE_DATA
            payload = frame[13:]
            if sub_id == 1:
                scenes.append(scene_class.FromString(payload))
            else:
                states.append(json.loads(payload))
        assert len(scenes) >= 5 and len(states) >= 5
    assert sim.wait(timeout_s=60) == 0, sim.stderr()
    return scenes, states


def _check(scenes: list, states: list) -> None:
    """The scene holds the vehicle's geometry, the plan, the target and the box; states decode."""
    last = scenes[-1]
    entities = {e.id: e for e in last.entities}
    assert {"vehicle", "tether", "plan", "box", "target"} <= set(entities)
    body = entities["vehicle"].cubes[0].pose.position
    load = entities["tether"].spheres[0].pose.position
    assert math.dist((body.x, body.z), (load.x, load.z)) == pytest.approx(1.5, abs=1e-6)  # the tether
    tips = entities["vehicle"].lines[0].points
    assert math.dist((tips[0].x, tips[0].z), (tips[1].x, tips[1].z)) == pytest.approx(2.0, abs=1e-6)  # both arms
    assert len(entities["plan"].lines[0].points) > 10  # the MPC's predicted path
    target = entities["target"].spheres[0].pose.position
    assert (target.x, target.z) == pytest.approx((3.0, 2.0))
    assert len(entities["box"].lines[0].points) == 4
    assert all({"x_m", "y_m", "theta_rad", "u_n"} <= set(s) for s in states)
