"""Solver-fault injection: the spec parser, the hook's gate, and a closed loop through 100 faults."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from autopilot.core.controller import Controller, Source
from autopilot.core.fault_injection import (
    TEST_HOOKS_ENV,
    FaultInjectionError,
    FaultPlan,
    parse_fault_spec,
    require_test_hooks,
)
from autopilot.core.outcome import MpcStatus
from autopilot.params import ControllerConfig, VehicleParams
from vehicle_sim.dynamics import simulate

TRUTH = VehicleParams()
CFG = ControllerConfig()
SPEC = "seed=3,count=100,max_streak=10"


def test_spec_gives_a_deterministic_plan_of_streaks() -> None:
    plan = parse_fault_spec(SPEC)
    assert plan == parse_fault_spec(SPEC) and plan != parse_fault_spec("seed=4,count=100")
    assert len(plan.cycles) == 100 and min(plan.cycles) == 10
    lengths = [length for _, length in plan.streaks]
    assert sum(lengths) == 100 and all(1 <= n <= 10 for n in lengths)
    assert 1 in lengths and max(lengths) == 9  # seed 3: single faults and long streaks
    gaps = [b[0] - (a[0] + a[1]) for a, b in zip(plan.streaks, plan.streaks[1:], strict=False)]
    assert all(5 <= g <= 20 for g in gaps)
    assert FaultPlan.from_cycles([4, 2, 3, 9]).streaks == ((2, 3), (9, 1))


@pytest.mark.parametrize("spec", ["", "seed=1", "count=5", "seed=1,count=0", "seed=x,count=5",
                                  "seed=1,count=5,bogus=2", "seed=1,seed=2,count=5",
                                  "seed=1,count=5,min_gap=9,max_gap=3"])
def test_malformed_specs_are_refused(spec: str) -> None:
    with pytest.raises(FaultInjectionError):
        parse_fault_spec(spec)


def test_the_hook_is_refused_unless_enabled() -> None:
    for environ in ({}, {TEST_HOOKS_ENV: "0"}, {TEST_HOOKS_ENV: "yes"}):
        with pytest.raises(FaultInjectionError, match=TEST_HOOKS_ENV):
            require_test_hooks(environ)
    require_test_hooks({TEST_HOOKS_ENV: "1"})


def test_no_faults_by_default() -> None:
    ctl = Controller(TRUTH, CFG)
    ctl.set_reference((1.0, 1.0))
    assert all(ctl.step(np.zeros(8)).status != MpcStatus.INJECTED_FAULT for _ in range(30))


def test_closed_loop_survives_100_injected_faults() -> None:
    plan = parse_fault_spec(SPEC)
    ctl = Controller(TRUTH, CFG, fault_plan=plan)
    assert ctl.set_reference((5.0, 5.0)).accepted
    x = np.zeros(8)
    kinds: Counter[str] = Counter()
    cycles = plan.last_cycle + 1 + 100  # 10 s of normal control after the last fault
    for k in range(cycles):
        result = ctl.step(x)
        assert np.all(np.isfinite(result.u_n)) and np.all(np.abs(result.u_n) <= CFG.input_limit_n)
        if k in plan.cycles:
            assert result.status is MpcStatus.INJECTED_FAULT
            assert result.fallback is MpcStatus.INJECTED_FAULT
            kinds[result.source.value] += 1
        else:
            assert result.status != MpcStatus.INJECTED_FAULT
            assert result.source not in (Source.PREVIOUS_PLAN, Source.LQR_FALLBACK)
        for _ in range(10):
            x = simulate(x, result.u_n, TRUTH, CFG.dt_s / 10)
        if k > plan.last_cycle + 50:
            assert np.linalg.norm(x[:2] - [5.0, 5.0]) < 0.05, k
    assert sum(kinds.values()) == 100
    assert kinds == {Source.PREVIOUS_PLAN.value: 100}  # every streak is shorter than a plan
