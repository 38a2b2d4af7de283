"""The simulator's pure pieces: truth core, disturbances, link faults, failsafe; the loop on a fake clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.links.transport import Received
from autopilot.params import VehicleParams
from autopilot.wire.mavlink import new_mav
from autopilot.wire.sim_link import StateAssembler, encode_actuator
from vehicle_sim.disturbances import GustProcess, StateNoise, Wind
from vehicle_sim.dynamics import simulate
from vehicle_sim.failsafe import CommandWatchdog, attitude_hold
from vehicle_sim.link_faults import FaultyChannel, LinkFaultError, LinkFaults
from vehicle_sim.runner import Runner, RunnerConfig
from vehicle_sim.sim import Simulator, SimulatorError

P = VehicleParams()
LEVEL = (0.0,) * 8


def _sim(**kwargs: object) -> Simulator:
    return Simulator(P, LEVEL, np.random.default_rng(1), **kwargs)  # type: ignore[arg-type]


def test_simulator_holds_the_command_and_matches_the_dynamics() -> None:
    sim = _sim(wind=Wind((0.3, -0.1)))
    sim.set_command((6.0, 5.0))
    for _ in range(7):
        sim.advance(0.1)
    expected = simulate(np.zeros(8), np.array([6.0, 5.0]), P, 0.7, force_n=(0.3, -0.1))
    np.testing.assert_allclose(sim.state, expected, atol=1e-12)
    assert sim.time_usec == 700_000 and not sim.failsafe


def test_commands_saturate_at_the_truth_thrust_limit() -> None:
    sim = _sim()
    sim.set_command((35.0, -50.0))
    sim.advance(0.001)
    assert sim.sample().thrust_n == (P.thrust_limit_n, -P.thrust_limit_n)
    with pytest.raises(SimulatorError, match="not finite"):
        sim.set_command((math.nan, 1.0))


def test_advance_takes_whole_steps_only() -> None:
    with pytest.raises(SimulatorError, match="whole number"):
        _sim().advance(0.0015)
    with pytest.raises(SimulatorError, match="microseconds"):
        _sim(step_s=1.5e-7)


def test_thruster_lag_is_first_order_with_its_time_constant() -> None:
    sim = _sim(thruster_tau_s=0.05)
    hover = P.hover_thrust_n
    sim.set_command((hover + 1.0, hover + 1.0))
    sim.advance(0.05)
    assert sim.sample().thrust_n[0] == pytest.approx(hover + 1.0 - math.exp(-1.0), abs=1e-9)


def test_attitude_hold_levels_the_drone_at_hover_thrust() -> None:
    sim = Simulator(P, (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, -0.5, 0.0), np.random.default_rng(0))
    assert sim.failsafe  # no command yet: the failsafe law flies
    sim.advance(3.0)
    assert abs(sim.state[2]) < 1e-3 and abs(sim.state[6]) < 1e-3
    assert sum(attitude_hold(0.0, 0.0, P)) == pytest.approx(2 * P.hover_thrust_n)


def test_gust_is_reproducible_with_its_std_and_correlation_time() -> None:
    wind = Wind((1.0, 0.0), gust_std_n=0.5, gust_tau_s=0.05)
    forces = np.array(GustProcess(wind, 1e-3, np.random.default_rng(7)).forces_n(200_000))
    again = np.array(GustProcess(wind, 1e-3, np.random.default_rng(7)).forces_n(200_000))
    np.testing.assert_array_equal(forces, again)
    gust = forces - [1.0, 0.0]
    assert np.std(gust, axis=0) == pytest.approx([0.5, 0.5], rel=0.1)
    lag = 50  # one time constant of steps
    corr = np.mean(gust[:-lag, 0] * gust[lag:, 0]) / np.var(gust[:, 0])
    assert corr == pytest.approx(math.exp(-1.0), abs=0.1)


def test_state_noise_draws_per_group_and_nothing_when_off() -> None:
    rng = np.random.default_rng(3)
    before = rng.bit_generator.state
    np.testing.assert_array_equal(StateNoise().apply(np.ones(8), rng), np.ones(8))
    assert rng.bit_generator.state == before
    noise = StateNoise(position_m=0.1, rate_rad_s=0.01)
    draws = np.array([noise.apply(np.zeros(8), rng) for _ in range(4000)])
    np.testing.assert_allclose(np.std(draws, axis=0), noise.std_vector(), rtol=0.1)


def test_channel_delays_in_order_and_drops_at_its_rate() -> None:
    delayed = FaultyChannel(LinkFaults(delay_s=0.02))
    delayed.push("a", 1.0)
    delayed.push("b", 1.01)
    assert delayed.due(1.019) == [] and delayed.next_release_s() == pytest.approx(1.02)
    assert delayed.due(1.03) == ["a", "b"]
    lossy = FaultyChannel(LinkFaults(drop_probability=0.3), np.random.default_rng(5))
    for i in range(10_000):
        lossy.push(i, 0.0)
    assert lossy.dropped / 10_000 == pytest.approx(0.3, abs=0.02)
    with pytest.raises(LinkFaultError, match="random generator"):
        FaultyChannel(LinkFaults(drop_probability=0.1))
    with pytest.raises(LinkFaultError, match=r"\[0, 1\)"):
        LinkFaults(drop_probability=1.0)


def test_watchdog_engages_exactly_at_its_timeout_and_counts() -> None:
    dog = CommandWatchdog(500_000)
    assert dog.engaged and not dog.check(10**9)  # waiting for the first command is not an engagement
    assert dog.command(1_000_000)
    assert not dog.check(1_499_999)
    assert dog.check(1_500_000) and dog.engagements == 1
    assert not dog.check(1_600_000)  # once per engagement
    assert dog.command(1_700_000) and not dog.engaged


class _FakeClock:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s

    def wait(self, timeout_s: float) -> None:
        self.now_s += max(timeout_s, 1e-6)


class _ScriptedAutopilot:
    """A fake link whose peer answers lockstep units unless ``silent(time_usec)`` says otherwise,
    and hands the runner the real-time commands a test queues."""

    def __init__(self, clock: _FakeClock, silent: object) -> None:
        self.mav = new_mav(1, 200)
        self._peer = new_mav(1, 1)
        self._clock, self._silent = clock, silent
        self._assembler = StateAssembler()
        self._pending: list[Received] = []
        self.units: list[tuple[float, int]] = []  # (wall time, time_usec) of every unit received
        self.latency: dict[int, float | None] = {}  # time_usec -> the actuation latency it reported

    def fileno(self) -> int:
        return -1

    def send(self, msg: object) -> None:
        unit = self._assembler.add(msg)  # type: ignore[arg-type]
        if unit is None:
            return
        self.units.append((self._clock.now_s, unit.time_usec))
        self.latency[unit.time_usec] = unit.actuation_latency_s
        if not self._silent(unit.time_usec, self._clock.now_s):  # type: ignore[operator]
            cmd = encode_actuator(self._peer, unit.time_usec, np.full(2, P.hover_thrust_n), 20.0, lockstep=True)
            self._pending.append(Received(cmd, ("127.0.0.1", 1)))

    def command(self, unit_usec: int, thrust_n: tuple[float, float]) -> None:
        """Queue a real-time command answering ``unit_usec`` (a test scripts the autopilot)."""
        msg = encode_actuator(self._peer, unit_usec, np.array(thrust_n), P.thrust_limit_n)
        self._pending.append(Received(msg, ("127.0.0.1", 1)))

    def poll(self) -> list[Received]:
        out, self._pending = self._pending, []
        return out


def test_lockstep_failsafe_free_runs_on_the_wall_clock_and_resumes() -> None:
    clock = _FakeClock()
    # Answer up to 1 s of simulated time, then nothing for 2 s of wall time, then answer again.
    state = {"silent_from_s": None}

    def silent(time_usec: int, now_s: float) -> bool:
        if time_usec < 1_000_000:
            return False
        if state["silent_from_s"] is None:
            state["silent_from_s"] = now_s
        return now_s - state["silent_from_s"] < 2.0

    link = _ScriptedAutopilot(clock, silent)
    reports: list[str] = []
    runner = Runner(_sim(), link, RunnerConfig(lockstep=True, duration_s=5.0), report=reports.append,
                    clock=clock, wait=clock.wait)
    stats = runner.run()
    assert stats.sim_time_s == pytest.approx(5.0) and stats.failsafe_engagements == 1
    engaged = [line for line in reports if "failsafe" in line and "engaged" in line]
    assert len(engaged) == 1 and "t = 1.000 s" in engaged[0]
    assert any("resumed" in line for line in reports)
    # Re-sends of the unanswered 1 s unit every 50 ms, then failsafe after 0.5 s of wall time...
    waiting = [wall for wall, t in link.units if t == 1_000_000]
    assert waiting[-1] - waiting[0] == pytest.approx(0.45, abs=0.01) and stats.resends >= 9
    # ... then one unit per control period of wall time while the autopilot is silent.
    free = [(wall, t) for wall, t in link.units if 1_000_000 < t and wall - state["silent_from_s"] < 2.0]
    assert len(free) >= 10
    walls, times = np.array(free).T
    np.testing.assert_allclose(np.diff(walls), 0.1, atol=1e-6)
    np.testing.assert_allclose(np.diff(times), 100_000)
    # The latency field: none of the autopilot's commands before the first answer and while the
    # failsafe flies (so the autopilot's delay estimate ignores those units), 0 under lockstep control.
    assert link.latency[0] is None and link.latency[500_000] == 0.0
    assert all(link.latency[int(t)] is None for t in times[1:])
    assert link.latency[4_900_000] == 0.0


def test_lockstep_waits_for_the_first_answer_without_advancing() -> None:
    clock = _FakeClock()
    link = _ScriptedAutopilot(clock, lambda t, now: now < 105.0)
    runner = Runner(_sim(), link, RunnerConfig(lockstep=True, duration_s=0.2), clock=clock, wait=clock.wait)
    stats = runner.run()
    assert [t for _, t in link.units if t == 0][:1] == [0]
    assert stats.failsafe_engagements == 0 and stats.commands == 2
    assert clock.now_s >= 105.0


def test_a_new_command_answering_the_unit_already_answered_acts_and_copies_do_not() -> None:
    # When no newer state unit reaches the autopilot (every unit of a period lost), its next
    # cycle plans again from the same unit: that command is new and must act; the copies of
    # each command are repeats, even a late copy of the first after the second.
    clock = _FakeClock()
    link = _ScriptedAutopilot(clock, lambda t, now: True)  # answers nothing by itself
    runner = Runner(_sim(), link, RunnerConfig(), clock=clock, wait=clock.wait)
    runner.start()

    def deliver(unit_usec: int, thrust_n: tuple[float, float]) -> tuple[float, float]:
        link.command(unit_usec, thrust_n)
        for _ in range(2):  # takes the command mid-period, then emits the next unit, integrating up to it
            clock.now_s += 0.01
            runner.wake()
        return runner.sim.sample().thrust_n

    clock.now_s += 0.025
    runner.wake()
    unit = link.units[-1][1]
    assert unit == 20_000
    assert deliver(unit, (5.0, 6.0)) == (5.0, 6.0)
    assert deliver(unit, (5.0, 6.0)) == (5.0, 6.0)  # a copy
    assert deliver(unit, (7.0, 8.0)) == (7.0, 8.0)  # planned again from the same unit
    assert deliver(unit, (5.0, 6.0)) == (7.0, 8.0)  # a late copy of the first: still a repeat
    assert deliver(0, (1.0, 1.0)) == (7.0, 8.0)  # an older unit's answer
    assert runner.stats.commands == 2 and runner.stats.ignored == {"repeat": 2, "stale": 1}
