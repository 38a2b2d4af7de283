"""Campaign scenario files: validation names the bad key; flights are drawn from (seed, index) alone."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from campaign.spec import SpecError, load_spec, parse_spec

ROOT = Path(__file__).resolve().parent.parent
ONE_TARGET = {"targets": [{"x_m": 1.0, "y_m": 2.0}]}


@pytest.mark.parametrize("doc, words", [
    ({**ONE_TARGET, "wnid": {}}, "unknown table(s) wnid"),
    ({**ONE_TARGET, "start": {"x": 1.0}}, "start: unknown key(s) x"),
    ({**ONE_TARGET, "wind": {"gust_std": 0.1}}, "wind: unknown key(s) gust_std"),
    ({"targets": [{"x_m": 1.0, "y_m": 2.0, "at": 3.0}]}, "targets[0]: unknown key(s) at"),
    ({"targets": [{"x_m": 1.0}]}, "targets[0]: give xy_m, or both x_m and y_m"),
    ({}, "targets: give at least one"),
    ({**ONE_TARGET, "start": {"x_m": {"uniform": [1, 0]}}}, "start.x_m.uniform: low 1 must not exceed high 0"),
    ({**ONE_TARGET, "start": {"x_m": {"unifrom": [0, 1]}}}, "start.x_m: unknown distribution 'unifrom'"),
    ({**ONE_TARGET, "start": {"x_m": {"uniform": [0, 1], "fixed": 0}}}, "exactly one of fixed, uniform"),
    ({**ONE_TARGET, "start": {"x_m": "far"}}, "start.x_m: 'far' must be a finite number"),
    ({**ONE_TARGET, "link": {"drop_up": 1.0}}, "link.drop_up: values 1 .. 1 must lie in [0, 1)"),
    ({**ONE_TARGET, "link": {"delay_up_ms": {"normal": [50, 10]}}}, "link.delay_up_ms: a normal distribution"),
    ({**ONE_TARGET, "truth": {"load_mas_factor": 1.5}}, "truth: unknown key(s) load_mas_factor"),
    ({**ONE_TARGET, "controller": {"horizn": 20}}, "unknown ControllerConfig key(s) horizn"),
    ({**ONE_TARGET, "vehicle": {"load_mass_kg": -1.0}}, "load_mass_kg = -1.0 must be a finite number > 0"),
    ({**ONE_TARGET, "verdict": {"tolerance": 0.1}}, "unknown Verdict key(s) tolerance"),
    ({**ONE_TARGET, "campaign": {"flight": 3}}, "campaign: unknown key(s) flight"),
    ({**ONE_TARGET, "wind": {"force_n": [1, 0], "size_n": 1.0}}, "wind: give force_n, or direction_deg"),
    ({**ONE_TARGET, "wind": {"force_n": {"choice": [[1, 0], [2]]}}}, "wind.force_n: [2] must be a list of 2"),
])
def test_a_bad_scenario_is_refused_naming_the_key(doc: dict, words: str) -> None:
    with pytest.raises(SpecError) as err:
        parse_spec(doc)
    assert words in str(err.value)


def test_a_scenario_file_error_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[targets]]\nx_m = 1\ny_m = 2\n[noise]\nposition = 0.1\n')
    with pytest.raises(SpecError, match=r"bad.toml: noise: unknown key\(s\) position"):
        load_spec(bad)
    with pytest.raises(SpecError, match="cannot read scenario file"):
        load_spec(tmp_path / "missing.toml")


def test_flights_depend_on_seed_and_index_alone() -> None:
    spec = load_spec(ROOT / "campaigns" / "envelope.toml")
    forward = [spec.flight(i) for i in range(5)]
    backward = [spec.flight(i) for i in reversed(range(5))][::-1]
    assert forward == backward
    assert len({f.seed for f in forward}) == 5
    other = spec.with_seed(spec.seed + 1)
    assert other.flight(0) != spec.flight(0)


def test_the_envelope_file_declares_the_envelope() -> None:
    spec = load_spec(ROOT / "campaigns" / "envelope.toml")
    holdable = spec.holdable_force_n()
    assert holdable == pytest.approx(1.1 * 9.81 * math.tan(math.pi / 6))  # about 6.23 N at paper defaults
    flights = [spec.flight(i) for i in range(300)]
    for f in flights:
        assert max(abs(f.start[0]), abs(f.start[1])) <= 9.0 and not any(f.start[2:])
        assert len(f.targets) == 2 and f.targets[0].at_s == 0.0 and 0.0 < f.targets[1].at_s < f.duration_s
        assert all(max(abs(t.xy_m[0]), abs(t.xy_m[1])) <= 9.0 for t in f.targets)
        assert math.hypot(*f.wind_n) <= 0.7 * holdable + 1e-9 and f.gust_std_n <= 0.5
        assert 0.5 <= f.truth.load_mass_kg / f.belief.load_mass_kg <= 1.5
        assert f.delay_up_s <= 0.1 and f.delay_down_s <= 0.1 and f.drop_up == f.drop_down == 0.2
    winds = [math.hypot(*f.wind_n) for f in flights]
    assert max(winds) > 0.65 * holdable  # the draws reach the edge of the envelope
    directions = {round(math.degrees(math.atan2(f.wind_n[1], f.wind_n[0])) // 90) for f in flights}
    assert directions == {-2, -1, 0, 1}  # every quadrant


def test_distributions_draw_what_they_say() -> None:
    spec = parse_spec({"targets": [{"xy_m": {"choice": [[5, 5], [2, 2]]}}],
                       "start": {"x_m": {"normal": [1.0, 0.5]}, "y_m": {"fixed": -3.0}},
                       "link": {"delay_up_ms": {"uniform": [10, 20]}}})
    flights = [spec.flight(i) for i in range(400)]
    assert {f.targets[0].xy_m for f in flights} == {(5.0, 5.0), (2.0, 2.0)}
    assert all(f.start[1] == -3.0 for f in flights)
    xs = [f.start[0] for f in flights]
    assert sum(xs) / len(xs) == pytest.approx(1.0, abs=0.1)
    assert all(0.010 <= f.delay_up_s <= 0.020 for f in flights)
