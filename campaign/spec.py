"""Campaign scenario files: distributions over the flight envelope, validated like the parameter files.

A scenario is a TOML file; every table and key is optional except ``[[targets]]``, and
unknown tables or keys are refused naming the key (:class:`SpecError`). Each leaf is a
distribution:

* a number or a list of numbers: fixed;
* ``{fixed = v}``; ``{uniform = [low, high]}``; ``{normal = [mean, std]}``;
* ``{choice = [a, b, ...]}`` (items numbers, or lists for the vector keys ``xy_m`` and
  ``force_n``), each item equally likely.

.. code-block:: toml

    [campaign]
    seed = 0
    flights = 100
    duration_s = 20.0

    [start]                      # the truth's initial state (m, rad, m/s, rad/s)
    x_m = {uniform = [-9, 9]}    # or xy_m = {choice = [[0, 0], [-5, 8]]}
    y_m = {uniform = [-9, 9]}    # also psi_rad, theta_rad, vx_m_s, vy_m_s, psi_dot_rad_s, theta_dot_rad_s

    [[targets]]                  # a sequence: each given at at_s (simulated s) for the rest of the flight
    at_s = 0.0
    x_m = {uniform = [-9, 9]}
    y_m = {uniform = [-9, 9]}

    [wind]                       # force_n = [fx, fy], or a direction and a size
    direction_deg = {uniform = [0, 360]}     # 0 = +x, counter-clockwise; 90 = up
    fraction_of_holdable = {uniform = [0, 0.7]}   # of m g tan(psi_max) of the belief; or size_n
    gust_std_n = {uniform = [0, 0.5]}
    gust_tau_s = 2.0

    [truth]                      # the simulated vehicle: factors on the belief's parameters
    load_mass_factor = {uniform = [0.5, 1.5]}    # also drone_mass_factor, inertia_factor, ...

    [link]                       # each way; up = autopilot -> simulator
    delay_up_ms = {uniform = [0, 100]}
    drop_up = 0.2                # also delay_down_ms, drop_down, state_rate_hz (50, as vehicle-sim)

    [noise]                      # std of the noise on emitted states
    position_m = 0.01            # also angle_rad, velocity_m_s, rate_rad_s

    [plant]
    thruster_tau_s = 0.0         # also step_s (RK4, 0.001)

    [vehicle]                    # the autopilot's belief (fixed values, VehicleParams keys)
    [controller]                 # the tuning (fixed values, ControllerConfig keys)

    [verdict]
    tolerance_m = 0.1            # also settle_speed_m_s, settle_s, angle_tolerance_deg, lost_m

Each flight's values are drawn from a generator seeded by (campaign seed, flight index),
in a fixed order, so flight ``i`` is the same flight whatever runs it and in what order.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.params import ControllerConfig, ParameterError, VehicleParams, from_mapping

__all__ = ["CampaignSpec", "Distribution", "FlightSpec", "SpecError", "TargetSpec", "Verdict",
           "flight_seed", "load_spec", "parse_spec"]


class SpecError(ValueError):
    """A scenario file is malformed: unknown table or key, bad distribution, value out of range."""


@dataclass(frozen=True)
class Distribution:
    """One leaf of a scenario: ``kind`` in fixed, uniform, normal, choice."""

    kind: str
    args: tuple[Any, ...]
    vector: int = 0  # 0: scalar values; n: each value is n numbers

    def sample(self, rng: np.random.Generator) -> Any:
        """One value; a fixed leaf draws nothing, so fixing a key keeps the other draws the same."""
        if self.kind == "fixed":
            return self.args[0]
        if self.kind == "uniform":
            return float(rng.uniform(self.args[0], self.args[1]))
        if self.kind == "normal":
            return float(rng.normal(self.args[0], self.args[1]))
        return self.args[int(rng.integers(len(self.args)))]

    def bounds(self) -> tuple[float, float] | None:
        """Smallest and largest value it can give (None for a normal or a vector)."""
        if self.vector or self.kind == "normal":
            return None
        if self.kind == "uniform":
            return float(self.args[0]), float(self.args[1])
        return float(min(self.args)), float(max(self.args))


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SpecError(f"{where}: {value!r} must be a finite number")
    return float(value)


def _vector(where: str, value: Any, n: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise SpecError(f"{where}: {value!r} must be a list of {n} numbers")
    return tuple(_number(where, v) for v in value)


def _distribution(where: str, value: Any, vector: int = 0) -> Distribution:
    """Parse one leaf (see the module docstring)."""
    def item(v: Any) -> Any:
        return _vector(where, v, vector) if vector else _number(where, v)

    if not isinstance(value, dict):
        return Distribution("fixed", (item(value),), vector)
    if len(value) != 1:
        raise SpecError(f"{where}: a distribution has exactly one of fixed, uniform, normal, choice; got "
                        f"{', '.join(sorted(value)) or 'none'}")
    (kind, args), = value.items()
    if kind == "fixed":
        return Distribution("fixed", (item(args),), vector)
    if kind == "choice":
        if not isinstance(args, list) or not args:
            raise SpecError(f"{where}.choice: {args!r} must be a non-empty list")
        return Distribution("choice", tuple(item(v) for v in args), vector)
    if kind in ("uniform", "normal"):
        if vector:
            raise SpecError(f"{where}.{kind}: a vector key takes fixed or choice only")
        low, high = _vector(f"{where}.{kind}", args, 2)
        if kind == "uniform" and not low <= high:
            raise SpecError(f"{where}.uniform: low {low:g} must not exceed high {high:g}")
        if kind == "normal" and high < 0.0:
            raise SpecError(f"{where}.normal: std {high:g} must be >= 0")
        return Distribution(kind, (low, high))
    raise SpecError(f"{where}: unknown distribution {kind!r}; known: choice, fixed, normal, uniform")


def _table(where: str, doc: Mapping[str, Any], keys: Mapping[str, int]) -> dict[str, Distribution]:
    """The distributions of a table whose known keys are ``keys`` (name -> vector length, 0 scalar)."""
    if not isinstance(doc, dict):
        raise SpecError(f"{where} must be a table")
    unknown = sorted(set(doc) - set(keys))
    if unknown:
        raise SpecError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(keys))}")
    return {name: _distribution(f"{where}.{name}", value, keys[name]) for name, value in doc.items()}


START_KEYS = ("x_m", "y_m", "psi_rad", "theta_rad", "vx_m_s", "vy_m_s", "psi_dot_rad_s", "theta_dot_rad_s")
_TRUTH_FACTORS_FIXED = {"drone_mass_factor": "drone_mass_kg", "load_mass_factor": "load_mass_kg",
                        "inertia_factor": "inertia_kg_m2", "arm_length_factor": "arm_length_m",
                        "tether_length_factor": "tether_length_m", "gravity_factor": "gravity_m_s2",
                        "thrust_limit_factor": "thrust_limit_n"}
_DEFAULTS = {
    "start": dict.fromkeys(START_KEYS, 0.0),
    "wind": {"gust_std_n": 0.0, "gust_tau_s": 2.0},
    "truth": dict.fromkeys(_TRUTH_FACTORS_FIXED, 1.0),
    "link": {"delay_up_ms": 0.0, "delay_down_ms": 0.0, "drop_up": 0.0, "drop_down": 0.0, "state_rate_hz": 50.0},
    "noise": {"position_m": 0.0, "angle_rad": 0.0, "velocity_m_s": 0.0, "rate_rad_s": 0.0},
    "plant": {"thruster_tau_s": 0.0, "step_s": 1e-3},
}


@dataclass(frozen=True)
class Verdict:
    """How a flight is judged (from the truth at every integration step)."""

    tolerance_m: float = 0.1  # arrived: within this of the last target ...
    settle_speed_m_s: float = 0.05  # ... and slower than this ...
    settle_s: float = 0.5  # ... for this long
    angle_tolerance_deg: float = 1.0  # an angle limit is violated when exceeded by more than this
    lost_m: float = 1000.0  # lost: farther than this from the origin (or |psi| over 90 degrees)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise SpecError(f"verdict.{f.name} = {value!r} must be a finite number >= 0")


@dataclass(frozen=True)
class TargetSpec:
    """One target of a flight: reference (m) given at simulated time ``at_s``."""

    at_s: float
    xy_m: tuple[float, float]


@dataclass(frozen=True)
class FlightSpec:
    """Everything one flight needs, drawn from a :class:`CampaignSpec`; plain values, picklable."""

    index: int
    seed: int  # the simulator's seed (as ``vehicle-sim --seed``)
    duration_s: float
    start: tuple[float, ...]  # 8 states
    targets: tuple[TargetSpec, ...]
    wind_n: tuple[float, float]
    gust_std_n: float
    gust_tau_s: float
    truth: VehicleParams
    belief: VehicleParams
    controller: ControllerConfig
    delay_up_s: float
    delay_down_s: float
    drop_up: float
    drop_down: float
    state_rate_hz: float
    noise: tuple[float, float, float, float]  # position_m, angle_rad, velocity_m_s, rate_rad_s
    thruster_tau_s: float
    step_s: float
    verdict: Verdict

    def inputs(self) -> dict[str, Any]:
        """The drawn values as flat columns (what the results table records beside the outcome)."""
        row: dict[str, Any] = {"flight": self.index, "seed": self.seed, "duration_s": self.duration_s}
        row.update({f"start_{k}": v for k, v in zip(START_KEYS, self.start, strict=True)})
        for i, t in enumerate(self.targets):
            row[f"target{i}_at_s"], row[f"target{i}_x_m"], row[f"target{i}_y_m"] = t.at_s, *t.xy_m
        last = self.targets[-1].xy_m
        row["step_m"] = math.hypot(last[0] - self.start[0], last[1] - self.start[1])
        row["wind_fx_n"], row["wind_fy_n"] = self.wind_n
        row["wind_n"] = math.hypot(*self.wind_n)
        row["gust_std_n"], row["gust_tau_s"] = self.gust_std_n, self.gust_tau_s
        for name in _TRUTH_FACTORS_FIXED.values():
            row[f"truth_{name}"] = getattr(self.truth, name)
        row.update(delay_up_ms=self.delay_up_s * 1e3, delay_down_ms=self.delay_down_s * 1e3, drop_up=self.drop_up,
                   drop_down=self.drop_down, state_rate_hz=self.state_rate_hz, thruster_tau_s=self.thruster_tau_s)
        names = ("noise_position_m", "noise_angle_rad", "noise_velocity_m_s", "noise_rate_rad_s")
        row.update(zip(names, self.noise, strict=True))
        return row


@dataclass(frozen=True)
class CampaignSpec:
    """A parsed scenario file; :meth:`flight` draws flight ``index``."""

    name: str
    seed: int
    flights: int
    duration_s: float
    start: dict[str, Distribution]
    targets: tuple[dict[str, Distribution], ...]
    wind: dict[str, Distribution]
    truth: dict[str, Distribution]
    link: dict[str, Distribution]
    noise: dict[str, Distribution]
    plant: dict[str, Distribution]
    belief: VehicleParams
    controller: ControllerConfig
    verdict: Verdict
    source: str = ""  # the file's text, kept with the results so a replay needs nothing else

    def with_seed(self, seed: int) -> CampaignSpec:
        return dataclasses.replace(self, seed=seed)

    def holdable_force_n(self) -> float:
        """Steady horizontal force the belief holds within its tilt limit: m g tan(psi_max) (N)."""
        b = self.belief
        return b.total_mass_kg * b.gravity_m_s2 * math.tan(self.controller.psi_limit_rad)

    def flight(self, index: int) -> FlightSpec:
        """Flight ``index``, drawn from (seed, index) alone."""
        if index < 0:
            raise SpecError(f"flight index {index} must be >= 0")
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, index, 1]))

        def draw(table: dict[str, Distribution], defaults: Mapping[str, Any]) -> dict[str, Any]:
            out = dict(defaults)
            for name in sorted(table):
                out[name] = table[name].sample(rng)
            return out

        start_d = draw(self.start, _DEFAULTS["start"])
        if "xy_m" in start_d:
            start_d["x_m"], start_d["y_m"] = start_d.pop("xy_m")
        start = tuple(float(start_d[k]) for k in START_KEYS)
        targets = []
        for t in self.targets:
            d = draw(t, {"at_s": 0.0})
            xy = d["xy_m"] if "xy_m" in d else (d["x_m"], d["y_m"])
            targets.append(TargetSpec(float(d["at_s"]), (float(xy[0]), float(xy[1]))))
        targets.sort(key=lambda t: t.at_s)
        wind = draw(self.wind, _DEFAULTS["wind"])
        if "force_n" in wind:
            wind_n = tuple(wind["force_n"])
        else:
            size = wind.get("size_n", 0.0) + wind.get("fraction_of_holdable", 0.0) * self.holdable_force_n()
            angle = math.radians(wind.get("direction_deg", 0.0))
            wind_n = (size * math.cos(angle), size * math.sin(angle))
        truth_d = draw(self.truth, _DEFAULTS["truth"])
        link = draw(self.link, _DEFAULTS["link"])
        noise = draw(self.noise, _DEFAULTS["noise"])
        plant = draw(self.plant, _DEFAULTS["plant"])
        seed = int(np.random.SeedSequence([self.seed, index]).generate_state(1, np.uint64)[0] >> np.uint64(1))
        try:
            truth = self.belief.with_changes(**{name: getattr(self.belief, name) * truth_d[factor]
                                                for factor, name in _TRUTH_FACTORS_FIXED.items()})
        except ParameterError as exc:
            raise SpecError(f"flight {index}: truth: {exc}") from exc
        return FlightSpec(
            index=index, seed=seed, duration_s=self.duration_s, start=start, targets=tuple(targets),
            wind_n=(float(wind_n[0]), float(wind_n[1])), gust_std_n=float(wind["gust_std_n"]),
            gust_tau_s=float(wind["gust_tau_s"]), truth=truth, belief=self.belief, controller=self.controller,
            delay_up_s=float(link["delay_up_ms"]) * 1e-3, delay_down_s=float(link["delay_down_ms"]) * 1e-3,
            drop_up=float(link["drop_up"]), drop_down=float(link["drop_down"]),
            state_rate_hz=float(link["state_rate_hz"]), noise=tuple(float(noise[k]) for k in _DEFAULTS["noise"]),
            thruster_tau_s=float(plant["thruster_tau_s"]), step_s=float(plant["step_s"]), verdict=self.verdict)


def flight_seed(spec: CampaignSpec, index: int) -> int:
    """The simulator seed of flight ``index`` (what ``vehicle-sim --seed`` takes for the same flight)."""
    return spec.flight(index).seed


_TABLES = ("campaign", "start", "targets", "wind", "truth", "link", "noise", "plant", "vehicle", "controller",
           "verdict")


def _check_range(where: str, dist: Distribution, low: float, high: float, *, open_high: bool = False) -> None:
    bounds = dist.bounds()
    if bounds is None:
        if dist.kind == "normal":
            raise SpecError(f"{where}: a normal distribution can leave [{low:g}, {high:g}]; use uniform or choice")
        return
    lo, hi = bounds
    if lo < low or hi > high or (open_high and hi >= high):
        bracket = ")" if open_high else "]"
        raise SpecError(f"{where}: values {lo:g} .. {hi:g} must lie in [{low:g}, {high:g}{bracket}")


def parse_spec(doc: Mapping[str, Any], name: str = "campaign", source: str = "") -> CampaignSpec:
    """Validate a parsed TOML document (see the module docstring); :class:`SpecError` names the bad key."""
    unknown = sorted(set(doc) - set(_TABLES))
    if unknown:
        raise SpecError(f"unknown table(s) {', '.join(unknown)}; known: {', '.join(sorted(_TABLES))}")
    camp = doc.get("campaign", {})
    if not isinstance(camp, dict):
        raise SpecError("campaign must be a table")
    bad = sorted(set(camp) - {"name", "seed", "flights", "duration_s"})
    if bad:
        raise SpecError(f"campaign: unknown key(s) {', '.join(bad)}; known: duration_s, flights, name, seed")
    seed, flights = camp.get("seed", 0), camp.get("flights", 100)
    for key, value in (("seed", seed), ("flights", flights)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise SpecError(f"campaign.{key} = {value!r} must be an integer >= 0")
    duration_s = _number("campaign.duration_s", camp.get("duration_s", 20.0))
    if not 0.0 < duration_s <= 3600.0:
        raise SpecError(f"campaign.duration_s = {duration_s:g} must lie in (0, 3600] s")
    try:
        belief = from_mapping(VehicleParams, doc.get("vehicle", {}))
        controller = from_mapping(ControllerConfig, doc.get("controller", {}))
    except ParameterError as exc:
        raise SpecError(str(exc)) from exc
    try:
        verdict = from_mapping(Verdict, doc.get("verdict", {}))
    except ParameterError as exc:
        raise SpecError(f"verdict: {exc}") from exc
    start = _table("start", doc.get("start", {}), {**dict.fromkeys(START_KEYS, 0), "xy_m": 2})
    if "xy_m" in start and ({"x_m", "y_m"} & set(start)):
        raise SpecError("start: give xy_m or x_m and y_m, not both")
    raw_targets = doc.get("targets")
    if not isinstance(raw_targets, list) or not raw_targets:
        raise SpecError("targets: give at least one [[targets]] table (at_s, x_m and y_m, or xy_m)")
    targets = []
    for i, raw in enumerate(raw_targets):
        where = f"targets[{i}]"
        t = _table(where, raw, {"at_s": 0, "x_m": 0, "y_m": 0, "xy_m": 2})
        if ("xy_m" in t) == bool({"x_m", "y_m"} & set(t)) or ("xy_m" not in t and not {"x_m", "y_m"} <= set(t)):
            raise SpecError(f"{where}: give xy_m, or both x_m and y_m")
        if "at_s" in t:
            _check_range(f"{where}.at_s", t["at_s"], 0.0, duration_s)
        targets.append(t)
    wind = _table("wind", doc.get("wind", {}), {"force_n": 2, "direction_deg": 0, "size_n": 0,
                                                "fraction_of_holdable": 0, "gust_std_n": 0, "gust_tau_s": 0})
    if "force_n" in wind and ({"direction_deg", "size_n", "fraction_of_holdable"} & set(wind)):
        raise SpecError("wind: give force_n, or direction_deg with size_n or fraction_of_holdable, not both")
    if {"size_n", "fraction_of_holdable"} <= set(wind):
        raise SpecError("wind: give size_n or fraction_of_holdable, not both")
    for key in ("gust_std_n", "size_n", "fraction_of_holdable"):
        if key in wind:
            _check_range(f"wind.{key}", wind[key], 0.0, math.inf)
    if "gust_tau_s" in wind:
        _check_range("wind.gust_tau_s", wind["gust_tau_s"], 1e-3, math.inf)
    truth = _table("truth", doc.get("truth", {}), dict.fromkeys(_TRUTH_FACTORS_FIXED, 0))
    for key, dist in truth.items():
        _check_range(f"truth.{key}", dist, 0.1, 10.0)
    link = _table("link", doc.get("link", {}), dict.fromkeys(_DEFAULTS["link"], 0))
    for key in ("delay_up_ms", "delay_down_ms"):
        if key in link:
            _check_range(f"link.{key}", link[key], 0.0, 1000.0)
    for key in ("drop_up", "drop_down"):
        if key in link:
            _check_range(f"link.{key}", link[key], 0.0, 1.0, open_high=True)
    if "state_rate_hz" in link:
        _check_range("link.state_rate_hz", link["state_rate_hz"], 1.0, 1000.0)
    noise = _table("noise", doc.get("noise", {}), dict.fromkeys(_DEFAULTS["noise"], 0))
    for key, dist in noise.items():
        _check_range(f"noise.{key}", dist, 0.0, math.inf)
    plant = _table("plant", doc.get("plant", {}), dict.fromkeys(_DEFAULTS["plant"], 0))
    if "thruster_tau_s" in plant:
        _check_range("plant.thruster_tau_s", plant["thruster_tau_s"], 0.0, 10.0)
    if "step_s" in plant:
        _check_range("plant.step_s", plant["step_s"], 1e-5, 0.01)
    spec = CampaignSpec(name=str(camp.get("name", name)), seed=seed, flights=flights, duration_s=duration_s,
                        start=start, targets=tuple(targets), wind=wind, truth=truth, link=link, noise=noise,
                        plant=plant, belief=belief, controller=controller, verdict=verdict, source=source)
    spec.flight(0)  # draws once, so a combination no flight could fly is refused now, not on a worker
    return spec


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a scenario file; errors name the file and the key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SpecError(f"cannot read scenario file {path}: {exc.strerror}") from exc
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path} is not valid TOML: {exc}") from exc
    try:
        return parse_spec(doc, name=path.stem, source=text)
    except SpecError as exc:
        raise SpecError(f"{path}: {exc}") from exc
