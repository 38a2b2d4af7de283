"""Cross-check: campaign flights flown also as the three-process lockstep SITL give the same flight."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from campaign.lockstep import cross_check
from campaign.spec import load_spec

ROOT = Path(__file__).resolve().parent.parent
# Wall-clock budgets of the process side's solver: on a loaded machine they can cut a solve
# short there, where the campaign's solver has no wall-clock limit (see campaign/closed_loop.py).
TIME_LIMIT_STATUSES = {"time_limit_reached", "socp_MaxTime"}


@pytest.mark.process
@pytest.mark.parametrize("index", [0, 4, 7])
def test_a_campaign_flight_and_the_lockstep_sitl_fly_the_same_flight(index: int, tmp_path: Path) -> None:
    spec = load_spec(ROOT / "campaigns" / "envelope.toml")
    flight = spec.flight(index)
    short = dataclasses.replace(flight, duration_s=6.0)
    result = cross_check(short, tmp_path)
    assert result["units"] == 61 and result["cycles"] == 61
    first = result["first_difference"]
    if first is None:  # every command bit-identical, so the truth too
        assert result["identical_cycles"] == 61
        assert result["max_diff_m"] == 0.0
        assert result["process_verdict"] == result["in_process_verdict_sampled"]
    else:  # a difference must come from the process side's wall-clock solver budget
        assert first["process_status"] in TIME_LIMIT_STATUSES, first
