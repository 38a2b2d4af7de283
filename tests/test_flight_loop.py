"""The flight loop in-process on a virtual clock: schedule, slips, stale state, offboard, repeats, delay.

The loop under test is the one the ``autopilot`` program runs; only its links (in-memory
MAVLink, :mod:`autopilot.links.memory`), its clock and its wait are the test's. The far end of
the simulator link is scripted here, or is the real simulator loop
(:class:`vehicle_sim.runner.Runner`) for the closed-loop flights.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from autopilot.core import controller as controller_module
from autopilot.links.memory import MemoryEndpoint, memory_pair
from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.loop.flight import FlightLoop, FlightOptions
from autopilot.loop.mode_machine import ModeMachine
from autopilot.loop.schedule import LockstepSchedule, ReleaseSchedule
from autopilot.loop.stale import StaleDetector
from autopilot.loop.virtual import VirtualClock, run_virtual
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.modes import FlightMode, custom_mode
from autopilot.wire.sim_link import encode_state
from tests.procs import free_port
from vehicle_sim.link_faults import FaultyChannel, LinkFaults
from vehicle_sim.runner import Runner, RunnerConfig
from vehicle_sim.sim import Simulator

P = VehicleParams()
C = ControllerConfig()
HOVER = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


# ---- the pure policies --------------------------------------------------------------------

def test_release_schedule_is_absolute_and_counts_slips() -> None:
    s = ReleaseSchedule(0.1, 5.0)
    assert s.next_release_s == 5.0 and s.due(5.0) and not s.due(4.999)
    assert s.after_cycle(5.001) == 0 and s.next_release_s == pytest.approx(5.1)
    assert s.after_cycle(5.35) == 2 and s.next_release_s == pytest.approx(5.4)  # 5.2 and 5.3 were lost
    with pytest.raises(ValueError, match="period"):
        ReleaseSchedule(math.nan, 0.0)


def test_lockstep_schedule_follows_unit_stamps_and_reanchors_on_restart() -> None:
    s = LockstepSchedule(0.1)
    assert s.release(20_000)  # the first unit anchors
    assert not s.release(60_000) and s.release(120_000) and not s.release(200_000) and s.release(220_000)
    assert s.release(0)  # the simulator restarted: its clock went back
    assert not s.release(40_000) and s.release(100_000)


def test_stale_after_the_limit_or_at_once_when_the_peer_is_gone() -> None:
    d = StaleDetector(0.3)
    assert d.check(100.0, 0) is None  # nothing seen yet: nothing to be stale
    d.on_state(1.0, peer_gone=0)
    assert d.check(1.29, 0) is None and d.next_check_s() == pytest.approx(1.3001)
    assert d.check(1.31, 0) == "none for 0.30 s" and d.stale and d.episodes == 1
    assert d.check(2.0, 0) is None and d.next_check_s() == math.inf  # one report per episode
    assert d.on_state(2.0, peer_gone=0) and not d.stale
    assert d.check(2.05, 1) == "the simulator is gone (its port is closed)" and d.episodes == 2
    d.on_state(2.1, peer_gone=1)
    assert d.check(2.15, 1) is None  # the old sign does not count against a fresh unit


def test_mode_machine_rules_with_a_refusing_controller() -> None:
    said: list[str] = []
    active: list[tuple[float, float]] = []

    def apply(ref: tuple[float, float]) -> str | None:
        if abs(ref[0]) > 10.0:
            return f"x = {ref[0]:g} m is outside |x| <= 10 m"
        active.append(ref)
        return None

    m = ModeMachine(0.5, apply, lambda severity, text, key: said.append(text))
    first = m.request(FlightMode.OFFBOARD, 0.0, None)
    assert first == "offboard refused: stream setpoints first (none in the last 0.5 s)"
    m.offer_setpoint((12.0, 0.0), 1.0)
    assert m.request(FlightMode.OFFBOARD, 1.1, None) == "offboard refused: x = 12 m is outside |x| <= 10 m"
    m.refuse_setpoint("NaN in the position")
    assert m.request(FlightMode.OFFBOARD, 1.1, None) == "offboard refused: NaN in the position"
    m.offer_setpoint((3.0, 4.0), 1.2)
    assert m.request(FlightMode.OFFBOARD, 1.3, None) is None and m.mode is FlightMode.OFFBOARD
    m.offer_setpoint((12.0, 0.0), 1.4)  # refused in OFFBOARD: the last accepted target stays
    assert active[-1] == (3.0, 4.0) and m.mode is FlightMode.OFFBOARD
    m.tick(1.9) or m.tick(1.91)
    assert m.mode is FlightMode.HOLD and "offboard setpoints lost" in said[-1]
    assert m.reposition((20.0, 0.0)) is not None and m.mode is FlightMode.HOLD
    assert m.reposition((1.0, 2.0)) is None and active[-1] == (1.0, 2.0)


# ---- the loop against a scripted simulator ----------------------------------------------

class ScriptedSim:
    """The simulator's end of the link: sends the units the test asks for, collects the commands."""

    def __init__(self, endpoint: MemoryEndpoint) -> None:
        self.endpoint = endpoint
        self.link = MavlinkLink(endpoint, 1, 200)
        self.commands: list[tuple[float, int, np.ndarray]] = []  # (arrival, time_usec, thrust N)

    def send_unit(self, time_usec: int, state: np.ndarray = HOVER, latency_s: float | None = 0.0) -> None:
        for msg in encode_state(self.link.mav, time_usec, state, latency_s):
            self.link.send(msg)

    def collect(self, now_s: float) -> None:
        for rec in self.link.poll():
            if rec.msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                u = np.array(rec.msg.controls[:2], dtype=float) * P.thrust_limit_n
                self.commands.append((now_s, int(rec.msg.time_usec), u))


def _loop(clock: VirtualClock, *, lockstep: bool = False, gcs: list[MavlinkLink] | None = None,
          config: ControllerConfig = C, send_hook: Callable[[], None] | None = None,
          log: list[str] | None = None) -> tuple[FlightLoop, ScriptedSim, MemoryEndpoint]:
    ours, theirs = memory_pair()
    link = MavlinkLink(ours, 1, 1)
    if send_hook is not None:
        plain = link.send

        def send(msg: M.MAVLink_message) -> None:
            plain(msg)
            if msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                send_hook()
        link.send = send  # type: ignore[method-assign]
    lines = log if log is not None else []
    loop = FlightLoop(FlightOptions(lockstep=lockstep), P, config, sim_link=link, gcs_links=gcs or [],
                      clock=clock, wait=lambda _s: None, log=lines.append)
    return loop, ScriptedSim(theirs), ours


def _fly_scripted(clock: VirtualClock, loop: FlightLoop, sim: ScriptedSim, until_s: float,
                  unit_every_s: float | None = 0.02, stop_units_at_s: float = math.inf,
                  resume_at_s: float = math.inf) -> None:
    """Advance the loop to ``until_s``, the scripted simulator sending a unit every ``unit_every_s``."""
    next_unit = clock.now_s
    while clock.now_s < until_s:
        due = [loop.next_wake_s(), until_s]
        if unit_every_s is not None:
            due.append(next_unit)
        clock.advance_to(min(due))
        sending = clock.now_s < stop_units_at_s or clock.now_s >= resume_at_s
        if unit_every_s is not None and clock.now_s >= next_unit:
            if sending:
                sim.send_unit(round(clock.now_s * 1e6))
            next_unit += unit_every_s
        loop.wake()
        sim.collect(clock.now_s)


def test_one_command_per_release_on_the_absolute_schedule_each_sent_six_times() -> None:
    clock = VirtualClock(100.0)
    loop, sim, _ = _loop(clock)
    loop.start()
    _fly_scripted(clock, loop, sim, 100.95)
    firsts = [c for i, c in enumerate(sim.commands) if i == 0 or c[1] != sim.commands[i - 1][1]]
    assert [round(t - 100.0, 6) for t, _, _ in firsts] == [round(0.1 * k, 6) for k in range(10)]
    for t0, usec0, u0 in firsts:  # the same command again 5, 10, 15, 20 and 25 ms later, and no more
        copies = [(t, u) for t, usec, u in sim.commands if usec == usec0]
        assert [round(t - t0, 6) for t, _ in copies] == [0.0, 0.005, 0.01, 0.015, 0.02, 0.025]
        assert all(np.array_equal(u, u0) for _, u in copies)
    rep = loop.report()
    assert rep["cycles"] == 10 and rep["slips"] == 0 and rep["misses"] == 0
    assert all(np.isfinite(u).all() for _, _, u in sim.commands)


def test_a_cycle_that_overruns_two_periods_counts_two_slips_and_the_schedule_holds() -> None:
    clock = VirtualClock()
    slow = {"done": False}

    def slow_send() -> None:  # the command of the release at 0.5 s leaves 0.25 s late
        if not slow["done"] and clock.now_s >= 0.5:
            slow["done"] = True
            clock.advance_to(clock.now_s + 0.25)

    loop, sim, _ = _loop(clock, send_hook=slow_send)
    loop.start()
    _fly_scripted(clock, loop, sim, 1.05)
    rep = loop.report()
    assert rep["slips"] == 1 and rep["periods_lost"] == 2 and rep["overruns"] == 1 and rep["cycles"] == 9
    first_sent: dict[int, float] = {}
    for t, usec, _ in sim.commands:
        first_sent.setdefault(usec, round(t, 3))
    assert sorted(first_sent.values()) == [0.0, 0.1, 0.2, 0.3, 0.4, 0.75, 0.8, 0.9, 1.0]  # 0.6, 0.7 lost


def test_stale_state_is_said_coasts_and_recovers(capsys: pytest.CaptureFixture[str]) -> None:
    clock = VirtualClock()
    said: list[str] = []
    loop, sim, _ = _loop(clock, log=said)
    loop.start()
    _fly_scripted(clock, loop, sim, 2.5, stop_units_at_s=1.0, resume_at_s=2.0)
    stale = [s for s in said if "state stale" in s]
    assert len(stale) == 1 and "none for 0.30 s" in stale[0]
    assert loop.stale.episodes == 1 and not loop.stale.stale
    assert any("state restored" in s for s in said)
    coasting = [c for c in sim.commands if 1.35 <= c[0] < 2.0]
    assert len(coasting) >= 6 and all(np.isfinite(u).all() for _, _, u in coasting)  # a command every cycle
    assert {c[1] for c in coasting} == {round(0.98 * 1e6)}  # answering the last unit it has


def test_lockstep_answers_each_release_once_and_a_resent_unit_again() -> None:
    clock = VirtualClock()
    loop, sim, ours = _loop(clock, lockstep=True)
    loop.start()
    for k in range(5):
        sim.send_unit(k * 100_000)
        loop.wake()
        sim.collect(clock.now_s)
    sim.send_unit(400_000)  # the simulator did not hear the answer: the same unit again
    loop.wake()
    sim.collect(clock.now_s)
    stamps = [usec for _, usec, _ in sim.commands]
    assert stamps == [0, 100_000, 200_000, 300_000, 400_000, 400_000]
    assert np.array_equal(sim.commands[-1][2], sim.commands[-2][2])
    assert loop.report()["cycles"] == 5 and not ours.pending()


def test_a_parameter_change_applies_between_cycles() -> None:
    clock = VirtualClock()
    loop, sim, _ = _loop(clock)
    loop.start()
    _fly_scripted(clock, loop, sim, 0.35)
    assert loop.set_param("MPC_DEADLINE_MS", 30.0) is None
    assert loop.config.deadline_s == C.deadline_s and loop.params().deadline_s == pytest.approx(0.030)
    _fly_scripted(clock, loop, sim, 0.45)
    assert loop.config.deadline_s == pytest.approx(0.030) and loop.monitor.deadline_s == pytest.approx(0.030)
    assert loop.set_param("MPC_DEADLINE_MS", math.nan) is not None and loop.params().deadline_s == pytest.approx(0.03)
    # The force filter runs in the loop, not the controller: its tuning must reach it too.
    assert loop.set_param("MPC_KF_VEL_NOISE", 0.05) is None
    _fly_scripted(clock, loop, sim, 0.55)
    assert loop.config.velocity_noise_m_s == pytest.approx(0.05)
    assert loop.delay.force_filter._noise_var == pytest.approx(0.05 ** 2)


@pytest.mark.parametrize(("cell_s", "per_period", "in_force_s"), [(0.025, 2, 0.48), (0.060, 1, 0.91)])
def test_a_parameter_change_is_made_in_the_idle_time_and_no_cycle_waits_for_it(
        monkeypatch: pytest.MonkeyPatch, cell_s: float, per_period: int, in_force_s: float) -> None:
    clock = VirtualClock()
    made: list[float] = []  # when each design cell was made, on the loop's clock
    plain_cell = controller_module._design_cell

    def costly_cell(*args: Any) -> Any:
        made.append(clock.now_s)
        clock.advance_to(clock.now_s + cell_s)
        return plain_cell(*args)
    # 9 cells, and a thrust limit of this case alone, so that no other test made the new design
    config = C.with_changes(tilt_schedule_step_rad=math.radians(7.0), input_limit_n=19.0 + cell_s)
    assert controller_module.controller_design(P, config.with_changes(deadline_s=0.03)).unmade == 9
    log: list[str] = []
    loop, sim, _ = _loop(clock, config=config, log=log)
    loop.start()
    assert loop.reposition((2.0, 1.0)) is None
    _fly_scripted(clock, loop, sim, 0.35)
    monkeypatch.setattr(controller_module, "_design_cell", costly_cell)
    assert loop.set_param("MPC_DEADLINE_MS", 30.0) is None
    new = loop.params()
    assert new.deadline_s == pytest.approx(0.030) and loop.config.deadline_s == C.deadline_s
    _fly_scripted(clock, loop, sim, 0.55)
    assert 0 < len(made) < 9 and loop.config.deadline_s == C.deadline_s  # not in force before its cells are
    _fly_scripted(clock, loop, sim, 1.5)
    assert loop.config == new and loop.controller.config == new and loop.monitor.deadline_s == pytest.approx(0.030)
    assert len(made) == 9 and controller_module.controller_design(P, new).unmade == 0
    # Right after each command, a first cell where its cost fits before 3 ms ahead of the next
    # release, and a further one where twice its cost does.
    periods = [math.floor(t / 0.1 + 1e-9) for t in made]
    assert max(periods.count(k) for k in set(periods)) == per_period and len(set(periods)) == math.ceil(9 / per_period)
    into_period = [t - 0.1 * k for t, k in zip(made, periods, strict=True)]
    assert all(t == 0.0 if i % per_period == 0 else t + 2 * cell_s <= 0.097 for i, t in enumerate(into_period))
    rep = loop.report()
    assert rep["misses"] == 0 and rep["slips"] == 0 and rep["release_jitter"]["max"] == 0.0
    answered = {usec for _, usec, _ in sim.commands}  # the unit each cycle answered
    assert len(answered) == rep["cycles"] == 16  # a cycle and its command at every release, 0 to 1.5 s
    assert any(line.endswith(f"parameters in force, {in_force_s:.2f} s after they were set") for line in log), log


def test_a_parameter_change_the_active_reference_does_not_fit_is_refused_and_the_loop_flies_on() -> None:
    clock = VirtualClock()
    loop, sim, _ = _loop(clock)
    loop.start()
    assert loop.reposition((5.0, 5.0)) is None
    _fly_scripted(clock, loop, sim, 0.35)
    reason = loop.set_param("MPC_LIM_STATE", 2.0)
    assert reason == ("MPC_LIM_STATE = 2: the active reference (5.0, 5.0) m would not be admissible: "
                      "x = 5 m at the target is outside |x| <= 1.9 m")
    assert loop.params() == loop.config == C
    _fly_scripted(clock, loop, sim, 0.8)
    assert loop.config == C and loop.controller.reference_m == (5.0, 5.0) and loop.report()["cycles"] == 9
    assert loop.set_param("MPC_LIM_STATE", 6.0) is None  # the reference fits: accepted
    _fly_scripted(clock, loop, sim, 1.0)
    assert loop.config.state_limit == 6.0


def test_delay_compensation_predicts_over_the_reported_latency() -> None:
    clock = VirtualClock()
    loop, sim, _ = _loop(clock)
    loop.start()
    t = 0.0
    while t < 1.0:  # units arrive 30 ms old; commands act 60 ms after their measurement
        clock.advance_to(t)
        sim.send_unit(round((t - 0.03) * 1e6) if t >= 0.03 else 0, latency_s=0.06 if t > 0.2 else None)
        loop.wake()
        while loop.next_wake_s() < t + 0.01:
            clock.advance_to(loop.next_wake_s())
            loop.wake()
        sim.collect(clock.now_s)
        t = round(t + 0.01, 6)
    rep = loop.report()
    assert rep["loop_delay"]["p50"] == pytest.approx(60.0, abs=15.0)  # ms: what the simulator reported
    assert rep["delay_capped_cycles"] == 0


def test_the_delay_prediction_takes_the_force_estimate_of_its_own_cycle() -> None:
    """A vehicle left to drift from rest under 4 N: the filter reads the force off the units
    before any command acts, and each cycle predicts over the loop delay with the estimate
    its plan then takes, not the one the controller held from the cycle before (zero at the
    second cycle, which made the start-up prediction ignore the wind)."""
    clock = VirtualClock()
    loop, sim, _ = _loop(clock)
    accel = 4.0 / (P.drone_mass_kg + P.load_mass_kg)
    used: list[tuple[float, float]] = []  # the force of the latest prediction
    pairs: list[tuple[tuple[float, float], tuple[float, float] | None]] = []
    predict, step = loop.delay.predict, loop.controller.step

    def spy_predict(state: np.ndarray, time_usec: int, delay_s: float,
                    force_n: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        used.append((float(force_n[0]), float(force_n[1])))
        return predict(state, time_usec, delay_s, force_n)

    def spy_step(state: np.ndarray, time_limit_s: float | None = None, **kwargs: Any) -> Any:
        pairs.append((used[-1], kwargs.get("force_estimate_n")))
        return step(state, time_limit_s, **kwargs)

    loop.delay.predict = spy_predict  # type: ignore[method-assign]
    loop.controller.step = spy_step  # type: ignore[method-assign]
    loop.start()
    t = 0.0
    while t < 0.5:  # a unit every 20 ms, none of ours in force (the simulator's failsafe hovers)
        clock.advance_to(t)
        drift = HOVER.copy()
        drift[0], drift[4] = 0.5 * accel * t * t, accel * t
        sim.send_unit(round(t * 1e6), drift, latency_s=None)
        loop.wake()
        while loop.next_wake_s() < t + 0.02:
            clock.advance_to(loop.next_wake_s())
            loop.wake()
        t = round(t + 0.02, 6)
    fresh = [(p, f) for p, f in pairs if f is not None]
    assert len(fresh) >= 3 and abs(fresh[-1][1][0] - 4.0) < 0.5  # the filter has read the wind
    assert all(p == (float(f[0]), float(f[1])) for p, f in fresh), fresh


# ---- the loop against the real simulator loop ----------------------------------------------

def _closed_loop(*, lockstep: bool, wind_n: tuple[float, float] = (0.0, 0.0), seed: int = 3,
                 delay_s: float = 0.0, loss: float = 0.0) -> tuple[FlightLoop, Runner, VirtualClock,
                                                                  list[MemoryEndpoint]]:
    from vehicle_sim.disturbances import Wind

    clock = VirtualClock()
    ours, theirs = memory_pair()
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)]
    sim = Simulator(P, (0.0,) * 8, rngs[0], wind=Wind(wind_n))
    faults = LinkFaults(drop_probability=loss, delay_s=delay_s)
    runner = Runner(sim, MavlinkLink(theirs, 1, 200), RunnerConfig(lockstep=lockstep), clock=clock,
                    wait=lambda _s: None, up=FaultyChannel(faults, rngs[1]), down=FaultyChannel(faults, rngs[2]))
    loop = FlightLoop(FlightOptions(lockstep=lockstep), P, C, sim_link=MavlinkLink(ours, 1, 1), clock=clock,
                      wait=lambda _s: None, log=lambda _line: None)
    return loop, runner, clock, [ours, theirs]


@pytest.mark.parametrize("lockstep", [False, True])
def test_closed_loop_in_process_flies_to_five_five(lockstep: bool) -> None:
    loop, runner, clock, endpoints = _closed_loop(lockstep=lockstep, wind_n=(1.0, 0.0))
    runner.start()
    loop.start()
    run_virtual(clock, [runner, loop], endpoints, until=lambda: runner.sim.time_s >= 0.5, max_s=5.0)
    assert loop.reposition((5.0, 5.0)) is None and loop.mode is FlightMode.HOLD
    run_virtual(clock, [runner, loop], endpoints, until=lambda: runner.sim.time_s >= 10.0, max_s=60.0)
    x, y = runner.sim.state[:2]
    assert math.hypot(x - 5.0, y - 5.0) < 0.05, (x, y)
    rep = loop.report()
    assert rep["cycles"] >= 95 and rep["fallbacks"] == {} and rep["stale_episodes"] == 0
    assert runner.stats.failsafe_engagements == 0 and runner.stats.commands >= 95
    assert loop.reposition((50.0, 0.0)) is not None and loop.controller.reference_m == (5.0, 5.0)


def test_closed_loop_in_process_is_bit_identical_for_the_same_seed() -> None:
    finals = []
    for _ in range(2):
        loop, runner, clock, endpoints = _closed_loop(lockstep=False, wind_n=(0.5, 0.0), delay_s=0.03, loss=0.1)
        runner.start()
        loop.start()
        loop.reposition((2.0, 3.0))
        run_virtual(clock, [runner, loop], endpoints, until=lambda r=runner: r.sim.time_s >= 6.0, max_s=60.0)
        finals.append((runner.sim.state.copy(), loop.report()["cycles"]))
    assert np.array_equal(finals[0][0], finals[1][0]) and finals[0][1] == finals[1][1]


def test_offboard_over_an_in_memory_ground_link_times_out_to_hold() -> None:
    clock = VirtualClock()
    ours, theirs = memory_pair(("memory", 10), ("memory", 11))
    gcs = MavlinkLink(ours, 1, 1)
    station = MavlinkLink(theirs, 255, 190)
    loop, sim, _ = _loop(clock, gcs=[gcs])
    loop.start()

    def stream(now_s: float) -> None:
        station.send(station.mav.set_position_target_local_ned_encode(
            int(now_s * 1e3), 1, 1, M.MAV_FRAME_LOCAL_NED, 0b0000_1101_1111_1000, 2.0, 0.0, -3.0,
            0, 0, 0, 0, 0, 0, 0, 0))

    t = 0.0
    while t < 1.0:  # stream at 20 Hz, then ask for OFFBOARD
        _fly_scripted(clock, loop, sim, t + 0.05)
        stream(clock.now_s)
        t += 0.05
    station.send(station.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                 M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0))
    _fly_scripted(clock, loop, sim, 1.06)
    acks = [r.msg for r in station.poll() if r.msg.get_type() == "COMMAND_ACK"]
    assert acks and acks[-1].result == M.MAV_RESULT_ACCEPTED and loop.mode is FlightMode.OFFBOARD
    assert loop.controller.reference_m == (2.0, 3.0)
    last_setpoint_s = loop.modes.setpoint_s  # the stream stopped here
    _fly_scripted(clock, loop, sim, last_setpoint_s + 0.45)
    assert loop.mode is FlightMode.OFFBOARD
    _fly_scripted(clock, loop, sim, last_setpoint_s + 0.55)
    assert loop.mode is FlightMode.HOLD and loop.controller.reference_m == (2.0, 3.0)
    _fly_scripted(clock, loop, sim, 2.1)  # the next 1 Hz heartbeat shows it
    beats = [r.msg for r in station.poll() if r.msg.get_type() == "HEARTBEAT"]
    assert beats and beats[-1].custom_mode == custom_mode(FlightMode.HOLD)
    assert loop.report()["cycles"] >= 15


# ---- command first: after-command work, shed when it would push the next release late ---------

class SlowPublisher:
    """Telemetry whose per-cycle topics "take" ``cost_s`` of the virtual clock each from ``slow_from_s``."""

    CYCLE_TOPICS = ("state", "d_hat", "plan", "cycle")

    def __init__(self, clock: VirtualClock, cost_s: float, slow_from_s: float) -> None:
        self.clock, self.cost_s, self.slow_from_s, self.slow_until_s = clock, cost_s, slow_from_s, math.inf
        self.topics: list[tuple[float, str]] = []

    def publish(self, topic: str, payload: object) -> None:
        del payload
        now = self.clock.now_s
        self.topics.append((now, topic))
        if topic in self.CYCLE_TOPICS and self.slow_from_s <= now < self.slow_until_s:
            self.clock.advance_to(now + self.cost_s)


def test_slow_telemetry_is_shed_and_counted_and_never_delays_a_command() -> None:
    clock = VirtualClock()
    ours, theirs = memory_pair()
    tel = SlowPublisher(clock, 0.03, slow_from_s=1.0)  # four topics a cycle: 120 ms, more than a period
    link = MavlinkLink(ours, 1, 1)
    sent: dict[int, float] = {}  # unit stamp -> when its command was first sent
    plain = link.send

    def send(msg: M.MAVLink_message) -> None:
        if msg.get_type() == "HIL_ACTUATOR_CONTROLS":
            sent.setdefault(msg.time_usec, clock.now_s)
        plain(msg)
    link.send = send  # type: ignore[method-assign]
    loop = FlightLoop(FlightOptions(), P, C, sim_link=link, clock=clock, wait=lambda _s: None,
                      log=lambda _line: None, telemetry=tel)
    sim = ScriptedSim(theirs)
    loop.start()
    _fly_scripted(clock, loop, sim, 4.05)
    rep = loop.report()
    # The first slow run (at 1.0 s) cannot be foreseen: it ends after the next release, a slip.
    # From then telemetry is shed (counted) rather than run into the next release, until its
    # estimate has decayed enough for a retry (after 1.5 s at a 5 s half-life): one slip more.
    assert rep["slips"] == 2 and rep["periods_lost"] == 2 and rep["shed"]["telemetry"] >= 25
    others = {k: v for k, v in rep["shed"].items() if k != "telemetry"}  # what the two slow runs left no time for
    assert sum(others.values()) <= 2 * rep["slips"], others
    off = [t for t in sent.values() if abs(t * 10.0 - round(t * 10.0)) > 1e-6]
    assert off == [], off  # every command left at its release
    assert rep["cycles"] == len(sent) == 39 and rep["response"]["max"] == 0.0 and rep["overruns"] == 0
    tel.slow_until_s = clock.now_s  # telemetry recovers: it is tried again within 1.5 s, then runs every cycle
    _fly_scripted(clock, loop, sim, 7.05)
    late = [t for t, topic in tel.topics if topic == "state" and t > 6.0]
    assert len(late) == 10 and loop.report()["slips"] == 2


def test_ground_station_input_is_read_after_the_command() -> None:
    """A ground-station link that holds input at a release is read only once the command is out."""
    clock = VirtualClock()
    g_ours, g_theirs = memory_pair(("memory", 10), ("memory", 11))
    gcs = MavlinkLink(g_ours, 1, 1)
    station = MavlinkLink(g_theirs, 255, 190)
    plain = gcs.poll
    polls: list[float] = []

    def slow_poll(limit: int | None = None) -> list:  # decoding this link "takes" 4 ms
        got = plain(limit)
        if got:
            polls.append(clock.now_s)
            clock.advance_to(clock.now_s + 0.004)
        return got
    gcs.poll = slow_poll  # type: ignore[method-assign]
    loop, sim, _ = _loop(clock, gcs=[gcs])
    loop.start()
    for k in range(10):  # a parameter read pending at every release
        _fly_scripted(clock, loop, sim, 0.1 * k - 1e-4 if k else 0.0)
        station.send(station.mav.param_request_read_encode(1, 1, b"MPC_HORIZON", -1))
        _fly_scripted(clock, loop, sim, 0.1 * k + 0.05)
    rep = loop.report()
    assert rep["cycles"] == 10 and rep["response"]["max"] == 0.0  # the command left at its release
    assert len(polls) == 10 and rep["after_command"]["p50"] == pytest.approx(4.0)  # ms: the input, after
    assert len([r for r in station.poll() if r.msg.get_type() == "PARAM_VALUE"]) == 10


def test_lockstep_streams_follow_simulated_time() -> None:
    loop, runner, clock, endpoints = _closed_loop(lockstep=True)
    g_ours, g_theirs = memory_pair(("memory", 10), ("memory", 11))
    loop = FlightLoop(FlightOptions(lockstep=True), P, C, sim_link=loop.sim, gcs_links=[MavlinkLink(g_ours, 1, 1)],
                      clock=clock, wait=lambda _s: None, log=lambda _line: None)
    station = MavlinkLink(g_theirs, 255, 190)
    runner.start()
    loop.start()
    run_virtual(clock, [runner, loop], [*endpoints, g_ours, g_theirs], until=lambda: runner.sim.time_s >= 10.0,
                max_s=60.0)
    assert clock.now_s == 0.0  # the whole lockstep flight passed at one instant of the loop's clock
    got = [r.msg for r in station.poll()]
    attitude = [m.time_boot_ms for m in got if m.get_type() == "ATTITUDE"]
    beats = [m for m in got if m.get_type() == "HEARTBEAT"]
    assert 99 <= len(attitude) <= 101 and 10 <= len(beats) <= 11  # 10 Hz and 1 Hz of the 10 simulated seconds
    steps_ms = np.diff(attitude)[1:]  # (the first waits for the first state)
    assert np.median(steps_ms) == 100 and np.abs(steps_ms - 100).max() <= 1  # stamped in simulated ms


def test_the_warm_lead_is_rehearsed_then_waited_busily_until_the_release_or_a_state_datagram() -> None:
    class TickingClock:  # every reading is 10 us after the one before: a busy wait ends by itself
        now_s = 100.0

        def __call__(self) -> float:
            self.now_s += 1e-5
            return self.now_s

    clock = TickingClock()
    endpoint = open_endpoint(f"udpin:127.0.0.1:{free_port()}")
    loop = FlightLoop(FlightOptions(warm_lead_s=1e-3), P, C, sim_link=MavlinkLink(endpoint, 1, 1), clock=clock,
                      log=lambda _line: None)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        loop.start()
        loop.wake()  # release 0, at the start
        release_s = loop._realtime.next_release_s  # noqa: SLF001 - the schedule under test
        assert loop.next_wake_s() == pytest.approx(release_s - 1e-3)  # the rehearsal's wake comes first
        clock.now_s = release_s - 1e-3
        loop.wake()
        assert loop.next_wake_s() == release_s  # rehearsed: the release itself is next
        loop._wait(10.0)  # noqa: SLF001 - the process's wait: busy, and over at the release, not in 10 s
        assert release_s <= clock.now_s < release_s + 1e-4
        loop.wake()  # the release
        next_release_s = loop._realtime.next_release_s  # noqa: SLF001
        assert next_release_s == pytest.approx(release_s + C.dt_s)
        clock.now_s = next_release_s - 1e-3
        loop.wake()
        sender.sendto(b"\xfd\x00", endpoint.sock.getsockname())  # anything on the simulator link ends the wait
        started_s = clock.now_s
        loop._wait(10.0)  # noqa: SLF001
        assert clock.now_s - started_s < 5e-4 < next_release_s - clock.now_s
    finally:
        sender.close()
        loop.close()
