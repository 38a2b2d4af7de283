"""The autopilot as a process: real vehicle-sim, real autopilot, a scripted ground station.

Every test runs on fresh loopback ports and kills what it started, by pid.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from autopilot.links.telemetry import make_config
from autopilot.params import ControllerConfig
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.statustext import StatusTextAssembler
from autopilot.wire.zenoh_keys import key
from tests.procs import GroundStation, Ports, lockstep_flight, programs

SYSID = 1


def test_lockstep_flight_to_5_5_over_three_processes(tmp_path: Path) -> None:
    report, log = lockstep_flight(tmp_path, (5.0, 5.0), 8.0)
    t, pos = log["time_s"], log["state"][:, :2]
    err = np.linalg.norm(pos - np.array([5.0, 5.0]), axis=1)
    assert t[-1] >= 7.5
    assert np.all(err[t >= 6.0] < 0.05), f"error after 6 s: {err[t >= 6.0].max():.3f} m"
    assert report["misses"] == 0
    cycles_per_sim_s = report["cycles"] / report["sim_s"]
    assert 9.5 <= cycles_per_sim_s <= 10.5
    assert report["realtime_factor"] > 1.0


def test_realtime_flight_report_is_complete_and_plausible(tmp_path: Path) -> None:
    ports = Ports()
    with programs(tmp_path) as start:
        sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh")
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh", "--duration", "8",
                   "--report", str(tmp_path / "report.json"))
        gs = GroundStation(ports.gcs)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            ack = gs.goto(2.0, 3.0)
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED
            assert ap.wait(timeout_s=40) == 0, ap.stderr()
        finally:
            gs.close()
        sim.stop()
    rep = json.loads((tmp_path / "report.json").read_text())
    for field in ("cycles", "deadline_ms", "misses", "overruns", "slips", "max_consecutive_misses", "fallbacks",
                  "compute", "response", "release_jitter", "state_age", "estimator", "ots", "mpc",
                  "response_histogram"):
        assert field in rep, field
    assert rep["deadline_ms"] == 20.0
    # Every release of the 8 s flight either ran or was counted lost (a slip); how many misses a
    # loaded machine causes is the benchmarks' business (benchmarks/sitl_flight.py), not this test's.
    assert 70 <= rep["cycles"] + rep["periods_lost"] <= 81, rep
    assert rep["misses"] == rep["overruns"] + rep["periods_lost"]
    assert sum(rep["response_histogram"]["counts"]) == rep["cycles"]
    for measure in ("compute", "response", "release_jitter", "state_age", "mpc"):
        s = rep[measure]
        assert 0.0 <= s["p50"] <= s["p95"] <= s["p99"] <= s["max"], (measure, s)
    assert rep["response"]["p50"] >= rep["compute"]["p50"]
    assert rep["state_age"]["max"] < 100.0  # the simulator sends at 50 Hz


def test_refused_targets_keep_the_previous_one(tmp_path: Path) -> None:
    ports = Ports()
    with programs(tmp_path) as start:
        start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh")
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh")
        gs = GroundStation(ports.gcs)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            assert gs.goto(1.0, 2.0).msg.result == M.MAV_RESULT_ACCEPTED
            for (x, y), words in (((12.0, 0.0), "x = 12 m at the target is outside |x| <= 9.9 m"),
                                  ((0.0, -10.5), "y = -10.5 m at the target is outside |y| <= 9.9 m"),
                                  ((math.nan, 1.0), "not a finite"),
                                  ((math.inf, 1.0), "not a finite")):
                ack = gs.goto(x, y)
                assert ack is not None and ack.msg.result == M.MAV_RESULT_DENIED, (x, y)
                joined, texts = StatusTextAssembler(), []

                def denial(rec, joined=joined, texts=texts) -> bool:  # noqa: ANN001 - reason may come in chunks
                    if rec.msg.get_type() != "STATUSTEXT":
                        return False
                    text = joined.add(1, 1, rec.msg.text, rec.msg.id, rec.msg.chunk_seq)
                    texts.append(text)
                    return text is not None and text.startswith("offboard refused")

                assert gs.wait_for(denial, 2.0) is not None, texts
                assert words in texts[-1], texts
                target = gs.wait_for(lambda r: r.msg.get_type() == "POSITION_TARGET_LOCAL_NED", 2.0)
                assert target is not None
                assert (target.msg.x, -target.msg.z) == pytest.approx((1.0, 2.0))
        finally:
            gs.close()
        assert ap.stop() == 0


def test_a_frozen_simulator_is_reported_stale_after_three_periods_and_control_resumes(tmp_path: Path) -> None:
    """SIGSTOP keeps the simulator's port open, so only the 3-period timeout can tell (a killed one is
    seen sooner, by its closed port: tests/test_peer_death.py)."""
    ports = Ports()
    events: list[tuple[float, str]] = []
    got = threading.Condition()
    session = zenoh.open(make_config(connect=[ports.zenoh_endpoint]))

    def on_event(sample: zenoh.Sample) -> None:
        with got:
            events.append((time.monotonic(), json.loads(sample.payload.to_bytes())["text"]))
            got.notify_all()

    def on_state(sample: zenoh.Sample) -> None:
        with got:
            events.append((time.monotonic(), "state sample"))
            got.notify_all()

    def wait_event(words: str, timeout_s: float) -> float | None:
        deadline = time.monotonic() + timeout_s
        with got:
            while time.monotonic() < deadline:
                for t, text in events:
                    if words in text:
                        return t
                got.wait(deadline - time.monotonic())
        return None

    subs = [session.declare_subscriber(key(SYSID, "events"), on_event),
            session.declare_subscriber(key(SYSID, "state"), on_state)]
    try:
        with programs(tmp_path) as start:
            sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh")
            ap = start("autopilot", "autopilot", *ports.autopilot_args())
            assert wait_event("state sample", 15.0) is not None, ap.stderr()
            sim.signal(signal.SIGSTOP)
            frozen = time.monotonic()
            stale_at = wait_event("state stale: none for 0.30 s", 3.0)
            assert stale_at is not None, ap.stderr()
            # Not before 3 periods after the last unit (exact timing: tests/test_flight_loop.py, fake clock).
            assert 0.25 <= stale_at - frozen <= 2.0, stale_at - frozen
            sim.signal(signal.SIGCONT)
            assert wait_event("state restored", 5.0) is not None, ap.stderr()
            assert ap.popen.poll() is None
            assert ap.stop() == 0
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()


def test_a_zenoh_subscriber_receives_every_documented_topic(tmp_path: Path) -> None:
    ports = Ports()
    wanted = {"state", "truth", "target", "d_hat", "plan", "cycle", "timing", "events"}
    seen: dict[str, dict] = {}
    alive: set[str] = set()
    got = threading.Condition()
    session = zenoh.open(make_config(connect=[ports.zenoh_endpoint]))

    def on_sample(sample: zenoh.Sample) -> None:
        topic = str(sample.key_expr).split("/", 2)[2]
        with got:
            seen.setdefault(topic, json.loads(sample.payload.to_bytes()))
            got.notify_all()

    def on_alive(sample: zenoh.Sample) -> None:
        with got:
            alive.add(str(sample.key_expr).rsplit("/", 1)[1])
            got.notify_all()

    subs = [session.declare_subscriber(key(SYSID, "**"), on_sample),
            session.liveliness().declare_subscriber(key(SYSID, "alive/**"), on_alive, history=True)]
    try:
        with programs(tmp_path) as start:
            start("autopilot", "autopilot", *ports.autopilot_args())
            start("vehicle-sim", "vehicle_sim", *ports.sim_args())
            deadline = time.monotonic() + 20.0
            with got:
                while "state" not in seen and got.wait(deadline - time.monotonic()):
                    pass
            gs = GroundStation(ports.gcs)  # a goto now makes an event the subscriber can see
            try:
                assert gs.heartbeat() is not None
                assert gs.goto(1.0, 1.0).msg.result == M.MAV_RESULT_ACCEPTED
            finally:
                gs.close()
            with got:
                while not (wanted <= set(seen) and {"autopilot", "vehicle-sim"} <= alive):
                    if not got.wait(deadline - time.monotonic()):
                        break
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
    assert wanted <= set(seen), f"missing: {wanted - set(seen)}"
    assert {"autopilot", "vehicle-sim"} <= alive
    assert {"x_m", "y_m", "psi_rad", "theta_rad", "u_n"} <= set(seen["state"])
    assert len(seen["plan"]["x_plan"]) == 41 and len(seen["plan"]["x_plan"][0]) == 8
    assert {"compute_ms", "response_ms", "release_jitter_ms", "source"} <= set(seen["cycle"])
    assert {"cycles", "misses", "response"} <= set(seen["timing"])
    assert len(seen["d_hat"]["d_hat"]) == 8


def test_a_target_no_admissible_steady_state_reaches_is_refused(tmp_path: Path) -> None:
    # 6.5 N of wind needs a steady tilt of atan(6.5 / (m g)) = 0.54 rad > pi/6: once the
    # estimator has seen the wind, no target in the box is reachable within the tilt limit.
    ports = Ports()
    with programs(tmp_path) as start:
        start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh", "--wind-n", "6.5", "0")
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh")
        gs = GroundStation(ports.gcs)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            joined = StatusTextAssembler()
            texts: list[str] = []

            def refusal(rec) -> bool:  # noqa: ANN001
                if rec.msg.get_type() != "STATUSTEXT":
                    return False
                text = joined.add(1, 1, rec.msg.text, rec.msg.id, rec.msg.chunk_seq)
                texts.append(text or "")
                return text is not None and "refused" in text and "psi" in text

            gs.wait_for(lambda r: False, 3.0)  # the estimator learns the wind meanwhile
            tries = iter(range(1000))  # a new target each tick: each is judged with the estimate of its moment

            def ask() -> None:
                x = 1.0 + 0.1 * next(tries)
                gs.send(gs.setpoint(x, 1.0))
                gs.send(gs.offboard())

            got = gs.wait_for(refusal, 8.0, tick=ask, tick_s=0.3)
            assert got is not None, texts
            # The binding angle row depends on the estimate: |psi| or |psi - theta|, both limited to
            # pi/6 less the default preset's angle margin.
            cfg = ControllerConfig()
            limit = f"<= {cfg.psi_limit_rad - cfg.angle_margin_rad:g} rad"
            assert any("at the target is outside |psi" in t and limit in t for t in texts), (limit, texts)
        finally:
            gs.close()
        assert ap.stop() == 0
