"""`autopilot --mcap`: a lockstep flight read back with the `mcap` reader (channels, schemas, counts, times)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from autopilot.links.mcap_log import McapRecorder
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.zenoh_keys import SCHEMAS
from gcs_cli.cli import main as gcs_main
from tests.images import assert_real_png
from tests.procs import GroundStation, Ports, programs


def read_mcap(path: Path) -> tuple[dict, dict[str, list]]:
    """(channel topic -> schema dict, channel topic -> [(log_time_ns, payload dict)])."""
    schemas: dict = {}
    messages: dict[str, list] = {}
    with path.open("rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            schemas[channel.topic] = json.loads(schema.data)
            messages.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return schemas, messages


def conforms(payload: dict, schema: dict) -> bool:
    """The payload has every required field, and no other unless the schema is open-ended."""
    keys, required = set(payload), set(schema["required"])
    return required <= keys and (schema["additionalProperties"] or keys <= set(schema["properties"]))


def test_recorder_stamps_simulated_time_and_refuses_an_unknown_topic(tmp_path: Path) -> None:
    rec = McapRecorder(tmp_path / "x.mcap", 3, wall_ns=lambda: 1_000_000_000)
    rec.record("d_hat", {"time_s": 2.5, "d_hat": np.array([np.nan, 1.0])}, 2.5)
    rec.record("truth", b'{"time_s": 2.6}', 2.6)
    with pytest.raises(ValueError, match="no MCAP schema for telemetry topic 'weather'"):
        rec.record("weather", {}, 0.0)
    rec.close()
    schemas, messages = read_mcap(tmp_path / "x.mcap")
    assert set(messages) == {"tethered/3/d_hat", "tethered/3/truth"}
    (t, payload), = messages["tethered/3/d_hat"]
    assert t == 1_000_000_000 + 2_500_000_000 and payload == {"time_s": 2.5, "d_hat": [None, 1.0]}
    assert schemas["tethered/3/d_hat"]["title"] == "tethered.DisturbanceEstimate"


def test_a_lockstep_flight_records_every_topic_with_one_state_per_cycle(tmp_path: Path) -> None:
    ports, path, report_path = Ports(), tmp_path / "flight.mcap", tmp_path / "report.json"
    with programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--lockstep", "--mcap", str(path),
                   "--report", str(report_path))
        gs = GroundStation(ports.gcs)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            ack = gs.goto(3.0, 2.0)
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED
            sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--lockstep", "--duration", "8")
            assert sim.wait(timeout_s=120) == 0, sim.stderr()
        finally:
            gs.close()
        assert ap.stop() == 0, ap.stderr()
    report = json.loads(report_path.read_text())
    schemas, messages = read_mcap(path)
    topics = {t.split("/", 2)[2] for t in messages}
    assert topics == set(SCHEMAS), topics  # state, truth, target, d_hat, plan, cycle, timing, events
    for topic, msgs in messages.items():
        bad = [p for _, p in msgs if not conforms(p, schemas[topic])]
        assert not bad, (topic, bad[:1])
    states = messages["tethered/1/state"]
    assert len(states) == report["cycles"] == len(messages["tethered/1/cycle"]) == len(messages["tethered/1/d_hat"])
    times_ns = np.array([t for t, _ in states])
    assert np.all(np.diff(times_ns) == pytest.approx(1e8, abs=1e3))  # one per 0.1 s of simulated time
    epoch_ns = times_ns[0] - round(states[0][1]["time_s"] * 1e9)
    assert all(abs(t - epoch_ns - p["time_s"] * 1e9) < 1e3 for t, p in states)  # log time = simulated time
    truth_ns = [t for t, _ in messages["tethered/1/truth"]]
    assert truth_ns and times_ns[0] - 1e9 <= min(truth_ns) and max(truth_ns) <= times_ns[-1] + 1e9
    assert abs(states[-1][1]["x_m"] - 3.0) < 0.1 and abs(states[-1][1]["y_m"] - 2.0) < 0.1
    assert any("target accepted" in p["text"] for _, p in messages["tethered/1/events"])
    assert gcs_main(["plot", str(path), "--out", str(tmp_path / "figs")]) == 0  # gcs plot reads MCAP too
    for name in ("positions.png", "angles.png", "thrusts.png", "d_hat.png", "response.png", "path.png"):
        assert_real_png(tmp_path / "figs" / name)
