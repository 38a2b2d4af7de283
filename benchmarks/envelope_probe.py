"""Seeded in-process flights of the controller against the nonlinear truth, per preset, side by side.

Usage: ``python benchmarks/envelope_probe.py [--suite envelope|wind_steps|diagonal]
[--flights N] [--seed S] [--presets paper,robust] [--workers W] [--json PATH]``.

Each flight: :class:`~autopilot.core.controller.Controller` (the belief: paper parameters)
against :class:`~vehicle_sim.sim.Simulator` (the truth: its own load mass, wind, gusts,
thruster lag), 10 Hz zero-order hold, the measured state with Gaussian noise. The truth is
checked at every 1 ms integration step: *lost* (|psi| > 90 deg or 1 km from the origin:
the flight ends), *left_box* (|x| or |y| > 10 m), the largest excess of |psi| and
|psi - theta| over their limits; *arrived* when within 0.1 m of the final target and
slower than 0.05 m/s for 0.5 s, else *timeout* at 20 s; any speed or rate over the state
limit counts as an exceeded limit (as the campaign's verdict does). A
target the controller refuses is *refused*; *spurious* when the truth has an admissible
steady state there (tilt atan(fx / (m g - fy)) within the tilt limit). Every preset flies
the same seeded flights.

Suites:

* ``envelope`` (as ``campaigns/envelope.toml`` without the link faults): rest in |x|, |y|
  <= 9 m; a target in |x|, |y| <= 9 m at once and a second at 4-10 s; steady wind in any
  direction up to 70 % of m g tan(psi_max); gust std up to 0.5 N; load mass 0.5-1.5 times
  the belief; sensor noise ``NOISE``.
* ``wind_steps``: rest and target in |x|, |y| <= 9 m, steady horizontal wind 3-4.5 N (either
  sign), no gusts, no noise, nominal mass.
* ``diagonal``: rest at (-8, -8) to (8, 8) under a steady horizontal 3 N; flight ``i`` adds
  ``0.5 i`` N (so ``--flights 4`` flies 3, 3.5, 4 and 4.5 N).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from autopilot.core.controller import Controller  # noqa: E402
from autopilot.params import ControllerConfig, VehicleParams  # noqa: E402
from vehicle_sim.disturbances import StateNoise, Wind  # noqa: E402
from vehicle_sim.sim import Simulator  # noqa: E402

NOISE = StateNoise(position_m=0.01, angle_rad=0.01, velocity_m_s=0.02, rate_rad_s=0.02)
BOX_M = 10.0
LOST_PSI_RAD = math.pi / 2
LOST_RANGE_M = 1000.0
TOLERANCE_M = 0.1
SETTLE_SPEED_M_S = 0.05
SETTLE_S = 0.5
DURATION_S = 20.0
STEPS_PER_PERIOD = 100  # 1 ms RK4 steps in the 0.1 s period
SEND_MARGIN_S = 0.002  # the solver gets the deadline less this, as the flight loop gives it


@dataclass(frozen=True)
class Flight:
    """One seeded flight of a suite."""

    index: int
    start_m: tuple[float, float]
    targets_m: tuple[tuple[float, float], ...]
    targets_at_s: tuple[float, ...]
    wind_n: tuple[float, float]
    gust_std_n: float
    load_factor: float
    noise: bool
    thruster_tau_s: float


def holdable_force_n(params: VehicleParams, psi_limit_rad: float) -> float:
    """The steady horizontal force the vehicle holds at its tilt limit, m g tan(psi_max) (N)."""
    return params.total_mass_kg * params.gravity_m_s2 * math.tan(psi_limit_rad)


def make_flights(suite: str, count: int, seed: int, thruster_tau_s: float) -> list[Flight]:
    """The seeded flights of ``suite``."""
    rng = np.random.default_rng(seed)
    flights = []
    belief, cfg = VehicleParams(), ControllerConfig()
    for i in range(count):
        if suite == "envelope":
            start = tuple(rng.uniform(-9, 9, 2))
            targets = (tuple(rng.uniform(-9, 9, 2)), tuple(rng.uniform(-9, 9, 2)))
            at_s = (0.0, float(rng.uniform(4.0, 10.0)))
            force = 0.7 * holdable_force_n(belief, cfg.psi_limit_rad) * math.sqrt(rng.uniform())
            angle = rng.uniform(0, 2 * math.pi)
            wind = (force * math.cos(angle), force * math.sin(angle))
            flights.append(Flight(i, start, targets, at_s, wind, float(rng.uniform(0, 0.5)),
                                  float(rng.uniform(0.5, 1.5)), True, thruster_tau_s))
        elif suite == "wind_steps":
            start = tuple(rng.uniform(-9, 9, 2))
            target = tuple(rng.uniform(-9, 9, 2))
            fx = float(rng.uniform(3.0, 4.5) * rng.choice([-1.0, 1.0]))
            flights.append(Flight(i, start, (target,), (0.0,), (fx, 0.0), 0.0, 1.0, False,
                                  thruster_tau_s))
        elif suite == "diagonal":
            flights.append(Flight(i, (-8.0, -8.0), ((8.0, 8.0),), (0.0,), (3.0 + 0.5 * i, 0.0),
                                  0.0, 1.0, False, thruster_tau_s))
        else:
            raise ValueError(f"unknown suite {suite!r}")
    return [Flight(f.index, tuple(map(float, f.start_m)),
                   tuple(tuple(map(float, t)) for t in f.targets_m), f.targets_at_s,
                   tuple(map(float, f.wind_n)), f.gust_std_n, f.load_factor, f.noise,
                   f.thruster_tau_s) for f in flights]


def truth_admissible(truth: VehicleParams, wind_n: tuple[float, float], target_m: tuple[float, float],
                     cfg: ControllerConfig) -> bool:
    """Whether the truth has a steady state at ``target_m`` within the controller's limits."""
    fx, fy = wind_n
    vertical = truth.total_mass_kg * truth.gravity_m_s2 - fy
    tilt = math.atan2(fx, vertical)
    thrust = math.hypot(fx, vertical) / 2.0
    return (abs(tilt) <= cfg.psi_limit_rad and thrust <= cfg.input_limit_n
            and all(abs(c) <= cfg.state_limit for c in target_m))


def fly(flight: Flight, preset: str, seed: int, deadline: bool = False,
        trace: list[dict] | None = None) -> dict:
    """One flight under ``preset``; the outcome and its figures (``trace`` gets every cycle).

    The solver has no time limit unless ``deadline`` (then the deadline less
    ``SEND_MARGIN_S``, as in the flight loop, and the outcome depends on the machine's load).
    """
    belief = VehicleParams()
    cfg = ControllerConfig.preset(preset)
    truth_params = belief.with_changes(load_mass_kg=belief.load_mass_kg * flight.load_factor)
    rng = np.random.default_rng([seed, flight.index])
    start = np.zeros(8)
    start[:2] = flight.start_m
    sim = Simulator(truth_params, start, rng, thruster_tau_s=flight.thruster_tau_s,
                    wind=Wind(constant_n=flight.wind_n, gust_std_n=flight.gust_std_n))
    ctl = Controller(belief, cfg)
    ctl.set_reference(flight.start_m)  # at rest, hold the start
    noise = NOISE if flight.noise else StateNoise()
    psi_lim, rel_lim = cfg.psi_limit_rad, cfg.relative_angle_limit_rad
    refusals: list[dict] = []
    worst_psi_excess = worst_rel_excess = -math.inf
    worst_psi = 0.0
    left_box = lost = fast = False
    sources: dict[str, int] = {}
    settled_s = 0.0
    final_set_s = 0.0
    pending = list(flight.targets_m)
    schedule = list(flight.targets_at_s)
    goal = flight.start_m
    arrived_s = None
    compute_s: list[float] = []
    t_s = 0.0
    period = cfg.dt_s
    time_limit_s = cfg.deadline_s - SEND_MARGIN_S if deadline else None
    while True:
        if schedule and t_s >= schedule[0] - 1e-9:
            schedule.pop(0)
            target = pending.pop(0)
            decision = ctl.set_reference(target)
            final_set_s = t_s
            if decision.accepted:
                goal = target
            else:
                refusals.append({"target_m": target, "reason": decision.reason,
                                 "spurious": truth_admissible(truth_params, flight.wind_n, target, cfg)})
        measured = noise.apply(sim.state, rng)
        result = ctl.step(measured, time_limit_s=time_limit_s)
        compute_s.append(result.total_s)
        sources[result.source.value] = sources.get(result.source.value, 0) + 1
        if not np.all(np.isfinite(result.u_n)):
            raise RuntimeError(f"flight {flight.index}: non-finite command {result.u_n}")
        sim.set_command(result.u_n)
        if trace is not None:
            trace.append({"t_s": t_s, "truth": sim.state.tolist(), "u_n": result.u_n.tolist(),
                          "source": result.source.value, "status": result.status,
                          "target_status": result.target_status, "d_hat": result.d_hat.tolist(),
                          "x_ref": result.x_ref.tolist(), "u_ref": result.u_ref.tolist(),
                          "force_n": sim.sample().force_n,
                          "estimate": ctl.disturbance_estimate.tolist()})
        for _ in range(STEPS_PER_PERIOD):
            sim.advance_steps(1)
            truth = sim.state
            x, y, psi, theta = truth[:4]
            worst_psi = max(worst_psi, abs(psi))
            worst_psi_excess = max(worst_psi_excess, abs(psi) - psi_lim)
            worst_rel_excess = max(worst_rel_excess, abs(psi - theta) - rel_lim)
            if np.abs(truth[4:]).max() > cfg.state_limit:
                fast = True
            if abs(x) > BOX_M or abs(y) > BOX_M:
                left_box = True
            if abs(psi) > LOST_PSI_RAD or math.hypot(x, y) > LOST_RANGE_M:
                lost = True
                break
        t_s = round(t_s + period, 9)
        if lost:
            break
        state = sim.state
        near = math.hypot(state[0] - goal[0], state[1] - goal[1]) < TOLERANCE_M
        slow = math.hypot(state[4], state[5]) < SETTLE_SPEED_M_S
        settled_s = settled_s + period if (near and slow and not schedule) else 0.0
        if settled_s >= SETTLE_S - 1e-9:
            arrived_s = round(t_s - final_set_s, 6)
            break
        if t_s >= DURATION_S - 1e-9:
            break
    admissible = all(truth_admissible(truth_params, flight.wind_n, t, cfg) for t in flight.targets_m)
    return {
        "flight": asdict(flight), "preset": preset, "lost": lost, "left_box": left_box,
        "arrived": arrived_s is not None and not lost, "arrival_s": arrived_s,
        "admissible": admissible, "refusals": refusals,
        "over_rate_limit": fast, "psi_excess_deg": math.degrees(worst_psi_excess),
        "rel_excess_deg": math.degrees(worst_rel_excess),
        "max_psi_deg": math.degrees(worst_psi),
        "compute_p99_ms": float(np.percentile(compute_s, 99) * 1e3),
        "compute_max_ms": float(max(compute_s) * 1e3),
        "sources": sources,
    }


def summarise(results: list[dict]) -> dict:
    """Counts over the flights of one preset."""
    adm = [r for r in results if r["admissible"]]
    over = [r for r in results if _over_limit(r)]
    arrival = [r["arrival_s"] for r in results if r["arrived"]]
    return {
        "flights": len(results),
        "lost": sum(r["lost"] for r in results),
        "left_box": sum(r["left_box"] for r in results),
        "over_limit": len(over),
        "admissible": len(adm),
        "arrived_admissible": sum(r["arrived"] for r in adm),
        "arrived_fraction_admissible": (sum(r["arrived"] for r in adm) / len(adm)) if adm else None,
        "refusals": sum(len(r["refusals"]) for r in results),
        "spurious_refusals": sum(sum(f["spurious"] for f in r["refusals"]) for r in results),
        "arrival_s_median": float(np.median(arrival)) if arrival else None,
        "worst_psi_excess_deg": max(r["psi_excess_deg"] for r in results),
        "worst_rel_excess_deg": max(r["rel_excess_deg"] for r in results),
        "compute_p99_ms_median": float(np.median([r["compute_p99_ms"] for r in results])),
        "compute_max_ms": max(r["compute_max_ms"] for r in results),
        "bad_flights": [r["flight"]["index"] for r in results
                        if r["lost"] or r["left_box"] or (r["admissible"] and not r["arrived"])
                        or _over_limit(r)],
    }


def _over_limit(r: dict) -> bool:
    """An angle limit exceeded by more than 1 degree, or a speed or rate over the box."""
    return max(r["psi_excess_deg"], r["rel_excess_deg"]) > 1.0 or r["over_rate_limit"]


def _fly_star(args: tuple[Flight, str, int, bool]) -> dict:
    return fly(*args)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="envelope", choices=("envelope", "wind_steps", "diagonal"))
    parser.add_argument("--flights", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--presets", default="paper,robust", help="comma-separated ControllerConfig presets")
    parser.add_argument("--thruster-tau-s", type=float, default=0.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--deadline", action="store_true",
                        help="give the solver the deadline, as the flight loop does (load-dependent)")
    parser.add_argument("--only", type=int, nargs="*", help="fly only these flight indices")
    parser.add_argument("--json", type=Path, help="write every flight and the summaries here")
    args = parser.parse_args(argv)
    presets = [p for p in args.presets.split(",") if p]
    for p in presets:
        ControllerConfig.preset(p)  # unknown names refused before any flight
    flights = make_flights(args.suite, args.flights, args.seed, args.thruster_tau_s)
    if args.only:
        flights = [f for f in flights if f.index in set(args.only)]
    jobs = [(f, p, args.seed, args.deadline) for p in presets for f in flights]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results = list(pool.map(_fly_star, jobs, chunksize=1))
    wall_s = time.perf_counter() - t0
    report = {"suite": args.suite, "seed": args.seed, "wall_s": wall_s,
              "summary": {p: summarise([r for r in results if r["preset"] == p]) for p in presets},
              "flights": results}
    keys = list(report["summary"][presets[0]])
    width = max(len(k) for k in keys)
    print(f"suite {args.suite}, seed {args.seed}, {len(flights)} flights per preset, {wall_s:.0f} s wall")
    print(" " * width + "".join(f"  {p:>14}" for p in presets))
    for k in keys:
        cells = []
        for p in presets:
            v = report["summary"][p][k]
            cells.append(f"{v:14.3f}" if isinstance(v, float) else f"{str(v):>14}")
        print(f"{k:<{width}}" + "  ".join([""] + cells))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
