"""The feasibility yardstick: optimal control on the truth, checked against the physics and the simulator."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib

import numpy as np
import pytest
import scipy.optimize

from campaign.cli import _angle_text, main
from campaign.closed_loop import fly
from campaign.feasibility import least_angle, tolerated_hold
from campaign.spec import SpecError, parse_spec
from vehicle_sim.disturbances import Wind
from vehicle_sim.dynamics import derivative
from vehicle_sim.sim import Simulator

SHORT = {"horizon_s": 3.0}  # enough to come to rest in these flights, and quick to solve


def _flight(x_m: float, y_m: float, wind_deg: float, fraction: float) -> object:
    doc = {"campaign": {"duration_s": 5.0}, "start": {"x_m": x_m, "y_m": y_m},
           "targets": [{"x_m": 0.0, "y_m": 0.0}],
           "wind": {"direction_deg": wind_deg, "fraction_of_holdable": fraction}}
    return parse_spec(doc).flight(0)


def _trim_tilt_deg(flight: object) -> float:
    """The tilt at which the truth is still under the flight's wind, load in line: a root of the
    reference dynamics (vehicle_sim.dynamics.derivative), found here by scipy."""
    def residual(z: np.ndarray) -> np.ndarray:
        thrust, psi = z
        state = np.array([0.0, 0.0, psi, psi, 0.0, 0.0, 0.0, 0.0])
        return derivative(state, np.array([thrust, thrust]) / 2.0, flight.truth, flight.wind_n)[4:6]

    root = scipy.optimize.fsolve(residual, [flight.truth.total_mass_kg * 9.81, 0.0], full_output=True)
    assert root[2] == 1, root[3]
    return abs(math.degrees(root[0][1]))


def test_calm_air_needs_no_tilt() -> None:
    result = least_angle(_flight(0.0, 0.0, 0.0, 0.0), **SHORT)
    assert result.found and result.flyable
    assert result.least_angle_deg < 0.05
    assert result.replay["max_psi_deg"] < 0.05


def test_with_room_to_tilt_up_the_least_angle_is_the_trim_tilt() -> None:
    # The last node must be a steady state, so the trim tilt is a lower bound; from the middle
    # of the box there is room to reach it without tilting further.
    flight = _flight(0.0, 0.0, 30.0, 0.6)
    result = least_angle(flight, **SHORT)
    trim = _trim_tilt_deg(flight)
    assert trim > 15.0
    assert result.found and result.flyable
    assert result.least_angle_deg == pytest.approx(trim, abs=0.05)
    # The replay flies the truth at its own 1 ms step: the same angles as the grid's.
    replayed = max(result.replay["max_psi_deg"], result.replay["max_psi_minus_theta_deg"])
    assert replayed == pytest.approx(result.least_angle_deg, abs=0.2)


def test_a_hold_that_lets_the_wind_push_the_vehicle_out_is_not_flyable() -> None:
    flight = _flight(-9.0, 0.0, 180.0, 0.7)  # 1 m from the wall, 4.3 N towards it
    hold_s = 0.8
    # The oracle: the failsafe alone for the hold already leaves the box, before any command.
    sim = Simulator(flight.truth, flight.start, np.random.default_rng(0), step_s=flight.step_s,
                    wind=Wind(flight.wind_n, 0.0, flight.gust_tau_s))
    sim.advance(hold_s)
    assert sim.state[0] < -flight.controller.state_limit
    result = least_angle(flight, hold_s, **SHORT)
    assert result.hold_s == pytest.approx(hold_s)
    assert not result.flyable  # (with a hold of 0.4 s the same start is flyable: the next test)


def test_the_tolerated_hold_is_the_last_flyable_one_of_the_steps() -> None:
    flight = _flight(-9.0, 0.0, 180.0, 0.7)
    best, solves = tolerated_hold(flight, from_s=0.35, to_s=1.0, **SHORT)  # from 0.4 s, a period at a time
    assert [round(r.hold_s, 6) for r in solves] == [0.4, 0.5]
    assert solves[0].flyable and not solves[1].flyable  # the steps end at the first hold not flyable
    assert best == pytest.approx(0.4)
    best, solves = tolerated_hold(flight, from_s=0.4, to_s=0.0, **SHORT)
    assert best == pytest.approx(0.4) and len(solves) == 1  # the first hold is always tried


def test_a_tilt_rate_limit_a_thrust_floor_and_a_swing_limit_are_kept() -> None:
    """After a 0.4 s hold 1 m from the wall in 4.3 N, the unbounded solve tilts at over 2 rad/s
    on the simulator, commands reverse thrust and swings the load past 40 degrees. Bounded by
    2 rad/s it is still flyable within that rate, at the same least angle; a replay over the
    solve's rate limit is not flyable. With no reverse thrust it needs more tilt, and every
    command is at or above the floor. With the swing bounded at 35 degrees it is still flyable,
    and the replay keeps the bound; a replay over it is not flyable."""
    flight = _flight(-9.0, 0.0, 180.0, 0.7)
    free, bounded = (least_angle(flight, 0.4, tilt_rate_rad_s=rate, **SHORT) for rate in (None, 2.0))
    assert free.flyable and free.replay["max_tilt_rate_rad_s"] > 2.0 and free.least_command_n < -1.0
    assert free.replay["max_swing_rad"] > math.radians(40.0)
    assert bounded.flyable and bounded.replay["max_tilt_rate_rad_s"] <= 2.0
    assert bounded.least_angle_deg == pytest.approx(free.least_angle_deg, abs=0.05)  # the trim tilt bounds both
    too_fast = dataclasses.replace(bounded, tilt_rate_rad_s=0.9 * bounded.replay["max_tilt_rate_rad_s"])
    assert bounded.replay["verdict"] == "timed_out" and not too_fast.rate_kept and not too_fast.flyable
    assert _angle_text(too_fast).endswith(f"(timed_out, tilt rate {bounded.replay['max_tilt_rate_rad_s']:.2f} rad/s "
                                          f"over {too_fast.tilt_rate_rad_s:g})")
    forward = least_angle(flight, 0.4, thrust_floor_n=0.0, **SHORT)
    assert forward.found and forward.least_command_n >= -1e-6
    assert forward.least_angle_deg > free.least_angle_deg + 1.0
    hanging = least_angle(flight, 0.4, swing_limit_rad=math.radians(35.0), **SHORT)
    assert hanging.flyable and hanging.replay["max_swing_rad"] <= math.radians(35.0)
    swung = hanging.replay["max_swing_rad"]
    too_far = dataclasses.replace(hanging, swing_limit_rad=0.9 * swung)
    assert not too_far.swing_kept and not too_far.flyable
    assert _angle_text(too_far).endswith(f"(timed_out, swing {math.degrees(swung):.1f} degrees "
                                         f"over {math.degrees(0.9 * swung):g})")
    with pytest.raises(SpecError, match="tilt-rate limit 0.01 rad/s must be finite and above the margin 0.02"):
        least_angle(flight, tilt_rate_rad_s=0.01)
    with pytest.raises(SpecError, match=r"thrust floor 20.0 N must lie in \[-20, 20\) N, the thrust limit"):
        least_angle(flight, thrust_floor_n=20.0)
    with pytest.raises(SpecError, match=r"swing limit 0.01 rad must lie in \(0.02, pi\] \(above the margin\)"):
        least_angle(flight, swing_limit_rad=0.01)


def test_cli_rejects_a_bad_flight_name_and_a_hold_past_the_horizon(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["feasible", "campaigns/envelope.toml", "1:x"]) == 2
    assert "flight '1:x' must be an index or SEED:INDEX" in capsys.readouterr().err
    assert main(["feasible", "campaigns/envelope.toml", "3", "--longest-hold-s", "6"]) == 2
    assert "--longest-hold-s 6.0 must lie in [0, 6) s (the horizon)" in capsys.readouterr().err
    assert main(["feasible", "campaigns/envelope.toml", "3", "--horizon-s", "2", "--longest-hold-s", "2"]) == 2
    assert "--longest-hold-s 2.0 must lie in [0, 2) s (the horizon)" in capsys.readouterr().err
    assert main(["feasible", "campaigns/envelope.toml", "3", "--horizon-s", "nan"]) == 2
    assert "--horizon-s nan must be a positive number of seconds" in capsys.readouterr().err
    assert main(["feasible", "campaigns/envelope.toml", "3", "--swing-limit-deg", "1"]) == 2
    assert "--swing-limit-deg 1.0 must lie in (1.15, 180] degrees (above the solve's margin)" in capsys.readouterr().err


def test_cli_prints_and_writes_each_flight(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = tmp_path / "calm.toml"
    scenario.write_text('[campaign]\nseed = 3\nduration_s = 5.0\n[[targets]]\nx_m = 1.0\ny_m = 1.0\n'
                        '[wind]\nforce_n = [1.5, 0.0]\n')
    out = tmp_path / "feasibility.json"
    assert main(["feasible", str(scenario), "0", "--longest-hold-s", "0", "--controller-tilt-rate",
                 "--swing-limit-deg", "30", "--horizon-s", "3", "--json", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    spec = parse_spec(tomllib.loads(scenario.read_text())).with_seed(3).flight(0)
    flown = fly(spec)  # the flight as campaign run flies it
    assert line.startswith(f"3:0: wind 1.50 N; the controller {flown['verdict']}, "
                           f"{max(flown['max_psi_deg'], flown['max_psi_minus_theta_deg']):.1f} degrees, swing ")
    assert "; at once " in line and line.endswith("flyable after a hold of up to 0.0 s")
    written = json.loads(out.read_text())
    assert written["horizon_s"] == 3.0
    (flight,) = written["flights"]
    assert (flight["seed"], flight["flight"], flight["round_trip_s"]) == (3, 0, 0.0)
    assert [h["hold_s"] for h in flight["holds"]] == [0.0] and flight["tolerated_hold_s"] == 0.0
    rate = flight["tilt_rate_limit_rad_s"]
    assert rate == parse_spec(tomllib.loads(scenario.read_text())).flight(0).controller.tilt_rate_limit_rad_s
    assert 0.0 < flight["instant"]["replay_max_tilt_rate_rad_s"] <= rate
    assert flight["thrust_floor_n"] is None and -20.0 <= flight["instant"]["least_command_n"] <= 20.0
    assert flight["swing_limit_deg"] == 30.0 and 0.0 < flight["instant"]["replay_max_swing_deg"] <= 30.0
    controller = flight["controller"]
    assert (controller["verdict"], controller["limit"], controller["limit_excess_deg"]) == (
        flown["verdict"], flown["limit"], flown["limit_excess"])
    assert (controller["max_psi_deg"], controller["max_psi_minus_theta_deg"]) == (
        flown["max_psi_deg"], flown["max_psi_minus_theta_deg"])
    assert 0.0 < controller["max_swing_deg"] < 30.0 and 0.0 < controller["max_tilt_rate_rad_s"] <= rate + 0.1
    trim = _trim_tilt_deg(spec)
    assert flight["instant"]["least_angle_deg"] == pytest.approx(trim, abs=0.05)
