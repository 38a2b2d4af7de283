"""The in-process closed loop: wire quantisation as the real frames, bit-identical flights, verdicts against oracles."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from autopilot.params import VehicleParams
from autopilot.wire.mavlink import new_mav
from autopilot.wire.sim_link import StateAssembler, decode_actuator, encode_actuator, encode_state
from campaign.closed_loop import Flight, fly, outcome
from campaign.memory_link import quantised
from campaign.results import summarise
from campaign.spec import parse_spec
from vehicle_sim.disturbances import Wind
from vehicle_sim.dynamics import integrate
from vehicle_sim.sim import Simulator

TIMING = ("compute_p99_ms", "compute_max_ms", "deadline_overruns")


def _spec(duration_s: float = 3.0, **tables: dict) -> object:
    doc = {"campaign": {"duration_s": duration_s}, "targets": [{"x_m": 1.0, "y_m": 1.0}], **tables}
    return parse_spec(doc)


def test_quantisation_is_what_packing_and_parsing_the_frames_gives() -> None:
    rng = np.random.default_rng(3)
    sender, receiver = new_mav(1, 200), new_mav(1, 1)
    for _ in range(300):
        state = rng.normal(0.0, [5, 5, 0.5, 0.5, 3, 3, 2, 2])
        latency = float(rng.uniform(0.0, 0.3))
        wire, modelled = StateAssembler(), StateAssembler()
        for msg in encode_state(sender, int(rng.integers(1 << 40)), state, latency):
            parsed = receiver.parse_buffer(msg.pack(sender))
            assert parsed is not None and len(parsed) == 1
            unit_wire = wire.add(parsed[0])
            unit_model = modelled.add(quantised(msg))
        assert unit_wire is not None and unit_model is not None
        np.testing.assert_array_equal(unit_model.state, unit_wire.state)
        assert unit_model.actuation_latency_s == unit_wire.actuation_latency_s
        command = encode_actuator(sender, 7, rng.uniform(-25, 25, 2), 20.0)
        from_wire = decode_actuator(receiver.parse_buffer(command.pack(sender))[0], 20.0)[0]
        np.testing.assert_array_equal(decode_actuator(quantised(command), 20.0)[0], from_wire)
        assert not np.array_equal(unit_model.state, state)  # the wire does round


def test_a_gust_advanced_in_pieces_and_integrated_when_read_equals_one_call_per_step() -> None:
    params = VehicleParams()
    start = (0.5, -1.0, 0.1, -0.05, 0.3, 0.2, 0.01, -0.02)
    batched = Simulator(params, start, np.random.default_rng(5), wind=Wind((1.0, 0.5), 0.4, 1.0), record=True)
    batched.set_command((6.0, 5.0))
    for steps in (1, 0, 7, 100, 42, 100):  # advanced in pieces, integrated when read (twice)
        batched.advance_steps(steps)
        if steps == 7:
            assert len(batched.trace) == 8 * (1 + 8)
    rng = np.random.default_rng(5)
    reference = Simulator(params, start, rng, wind=Wind((1.0, 0.5), 0.4, 1.0))
    forces = reference._gust.forces_n(250)  # noqa: SLF001 - the same gust draws, one step at a time
    state = start
    steps = list(start)
    for force in forces:
        state = integrate(state, (6.0, 5.0), params, 1e-3, 1, force)
        steps.extend(state)
    assert tuple(batched.state) == state
    assert batched.trace.tolist() == steps


def _comparable(row: dict) -> dict:
    """The row without the measured compute times; NaN as None, so that equal rows compare equal."""
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in row.items() if k not in TIMING}


def test_the_same_flight_flown_twice_is_bit_identical() -> None:
    spec = _spec(4.0, wind={"force_n": [1.5, 0.0], "gust_std_n": 0.3},
                 link={"delay_up_ms": 30.0, "delay_down_ms": 40.0, "drop_up": 0.2, "drop_down": 0.2},
                 noise={"position_m": 0.01, "angle_rad": 0.01, "velocity_m_s": 0.02, "rate_rad_s": 0.02},
                 truth={"load_mass_factor": 1.3}, plant={"thruster_tau_s": 0.02})
    first, second = Flight(spec.flight(7)), Flight(spec.flight(7))
    row1, row2 = first.run(), second.run()
    assert first.sim.trace == second.sim.trace
    assert _comparable(row1) == _comparable(row2)
    assert first.runner._down.dropped > 0 and first.runner._up.dropped > 0  # noqa: SLF001 - loss was in play
    assert len(first.sim.trace) == 8 * (4000 + 1)  # every integration step recorded
    other = Flight(spec.flight(8))
    other.run()
    assert other.sim.trace != first.sim.trace


def test_the_warm_lead_rehearsal_before_each_release_changes_no_command() -> None:
    """The program rehearses the command path before each release under SCHED_FIFO; the
    same flight flown with the rehearsal and without is bit for bit the same."""
    spec = _spec(4.0, wind={"force_n": [2.5, -1.0], "gust_std_n": 0.3},
                 link={"delay_up_ms": 30.0, "delay_down_ms": 40.0, "drop_up": 0.2, "drop_down": 0.2},
                 noise={"position_m": 0.01, "velocity_m_s": 0.02}, targets=[{"x_m": 6.0, "y_m": -4.0}]).flight(5)
    plain, warm = Flight(spec), Flight(spec)
    warm.loop.options = dataclasses.replace(warm.loop.options, warm_lead_s=1e-3)
    rehearsals = []
    rehearse = warm.loop.controller.rehearse
    warm.loop.controller.rehearse = lambda *args, **kw: (rehearsals.append(args[0]), rehearse(*args, **kw))[1]
    row_plain, row_warm = plain.run(), warm.run()
    assert warm.sim.trace == plain.sim.trace
    assert _comparable(row_warm) == _comparable(row_plain)
    assert [r.u_n.tolist() for r in warm.recorder.results] == [r.u_n.tolist() for r in plain.recorder.results]
    assert len(rehearsals) >= row_warm["cycles"] - 2  # every release but the first ones was rehearsed
    # A real manoeuvre on a delayed, lossy link, not a hover: the rehearsals had something to change.
    assert row_plain["max_psi_deg"] > 10.0 and warm.loop.delay.link_latency_s > 0.0
    assert warm.runner._down.dropped > 0  # noqa: SLF001 - loss was in play


def test_a_calm_step_arrives_and_settles_like_the_controller_benchmark() -> None:
    row = fly(_spec(8.0, targets=[{"x_m": 2.0, "y_m": 2.0}]).flight(0))
    assert row["verdict"] == "arrived"
    assert 2.0 < row["settle_s"] < 6.0
    assert row["final_error_m"] < 0.01 and row["fallbacks"] == 0
    assert row["max_psi_deg"] < 30.0 and row["cycles"] == 81


def test_a_target_outside_the_box_is_refused_with_the_reason() -> None:
    row = fly(_spec(1.0, targets=[{"x_m": 12.0, "y_m": 0.0}]).flight(0))
    assert row["verdict"] == "refused"
    assert "x = 12 m" in row["refusal"] and "9.9 m" in row["refusal"]
    assert row["final_error_m"] > 11.0  # it held where it was


def test_a_second_target_mid_flight_is_flown_to() -> None:
    spec = _spec(9.0, targets=[{"at_s": 0.0, "x_m": 3.0, "y_m": 0.0}, {"at_s": 2.0, "x_m": 0.0, "y_m": 1.0}])
    row = fly(spec.flight(0))
    assert row["verdict"] == "arrived" and row["target1_at_s"] == 2.0
    assert abs(row["final_x_m"]) < 0.05 and abs(row["final_y_m"] - 1.0) < 0.05


def _judge(trace: np.ndarray, step_s: float = 0.01, **verdict: float) -> dict:
    spec = _spec(float((trace.shape[0] - 1) * step_s), plant={"step_s": step_s}, verdict=verdict).flight(0)
    return outcome(spec, trace, [], 0, "")


def _hover_at(x_m: float, y_m: float, n: int) -> np.ndarray:
    trace = np.zeros((n, 8))
    trace[:, 0], trace[:, 1] = x_m, y_m
    return trace


def test_verdicts_on_hand_made_truths() -> None:
    settled = _hover_at(1.0, 1.0, 301)
    settled[:100, 0] = np.linspace(0.0, 1.0, 100)  # x = i / 99: within 0.1 m from step 90 (0.9 s) on
    row = _judge(settled)
    assert row["verdict"] == "arrived" and row["settle_s"] == pytest.approx(0.90)
    tilted = settled.copy()
    tilted[150, 2] = math.radians(32.0)  # one step 2 degrees over the 30 degree limit
    row = _judge(tilted)
    assert row["verdict"] == "limit_violated" and row["limit"] == "psi"
    assert row["limit_excess"] == pytest.approx(2.0)
    assert _judge(tilted, angle_tolerance_deg=3.0)["verdict"] == "arrived"
    swung = settled.copy()
    swung[200, 3] = -math.radians(31.5)  # |psi - theta| = 31.5 degrees
    assert _judge(swung)["limit"] == "psi_minus_theta"
    out = settled.copy()
    out[120, 1] = 10.2
    assert _judge(out)["verdict"] == "left_box"
    out_and_tilted = out.copy()
    out_and_tilted[150, 2] = math.radians(32.0)  # the worse verdict shows; the limit is kept
    both = _judge(out_and_tilted)
    assert both["verdict"] == "left_box" and both["limit"] == "psi" and both["limit_excess"] == pytest.approx(2.0)
    rows = [{**_judge(t), "flight": i} for i, t in enumerate((settled, tilted, out, out_and_tilted))]
    summary = summarise(rows, _spec(), flights_per_s=1.0, wall_s=1.0, workers=1, engine="local", partial=False,
                        requested=4)
    assert (summary["arrived"], summary["limit_violations"], summary["left_box"]) == (1, 1, 2)
    assert summary["over_angle_limit"] == 2  # the tilted flight and the one out of the box as well
    flipped = settled.copy()
    flipped[250, 2] = 1.7
    assert _judge(flipped)["verdict"] == "lost"
    assert _judge(np.vstack([settled[:50], np.full((1, 8), np.nan)]))["verdict"] == "lost"
    drifting = settled.copy()
    drifting[:, 4] = 0.06  # within tolerance but never slower than 0.05 m/s
    assert _judge(drifting)["verdict"] == "timed_out"
    over = _hover_at(1.0, 1.0, 301)
    over[:, 0] = np.concatenate([np.linspace(0.0, 1.3, 100), np.linspace(1.3, 1.0, 100), np.ones(101)])
    assert _judge(over)["overshoot_m"] == pytest.approx(0.3)


def test_the_modelled_wire_flies_the_flight_that_real_bytes_fly() -> None:
    spec = _spec(2.0, wind={"force_n": [1.0, 0.0], "gust_std_n": 0.2}, noise={"position_m": 0.01},
                 link={"delay_down_ms": 20.0, "drop_up": 0.1, "drop_down": 0.1}).flight(3)
    modelled, real = Flight(spec), Flight(spec, wire_bytes=True)
    row_modelled, row_real = modelled.run(), real.run()
    assert modelled.sim.trace == real.sim.trace
    assert _comparable(row_modelled) == _comparable(row_real)
