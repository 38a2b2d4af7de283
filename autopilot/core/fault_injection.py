"""Solver-fault injection for fault tests: a test hook, off by default.

A :class:`FaultPlan` names the control cycles (0-based count of :meth:`Controller.step`
and :meth:`Controller.coast` calls) in which the MPC solve is treated as failed (status
``"injected_fault"``, no solution), so the normal fallback runs: the previous plan
shifted, else the saturated LQR law. A controller has no plan unless one is passed.

The process edge accepts a plan only when the environment variable
``TETHERED_SITL_TEST_HOOKS`` is ``"1"`` (:func:`require_test_hooks`). Plans come from a
spec such as ``"seed=3,count=100,max_streak=10"`` (:func:`parse_fault_spec`):

``seed``
    seed of the numpy Generator (required); the plan is a pure function of the spec.
``count``
    total failed cycles (required, >= 1).
``max_streak``
    streaks of consecutive failures last 1..``max_streak`` cycles, uniform (default 10;
    the last streak is cut so that the total is ``count``).
``start``
    first failed cycle (default 10).
``min_gap``, ``max_gap``
    normal cycles between streaks, uniform in ``[min_gap, max_gap]`` (default 5, 20).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from autopilot.errors import ControllerError

__all__ = ["TEST_HOOKS_ENV", "FaultInjectionError", "FaultPlan", "parse_fault_spec",
           "require_test_hooks"]

TEST_HOOKS_ENV = "TETHERED_SITL_TEST_HOOKS"
_KEYS = {"seed": None, "count": None, "max_streak": 10, "start": 10, "min_gap": 5, "max_gap": 20}


class FaultInjectionError(ControllerError):
    """A fault spec is malformed, or fault injection was asked for with the hooks off."""


@dataclass(frozen=True)
class FaultPlan:
    """The cycles whose MPC solve fails, and the streaks they form (first cycle, length)."""

    cycles: frozenset[int]
    streaks: tuple[tuple[int, int], ...]

    @property
    def last_cycle(self) -> int:
        """The last failed cycle (-1 for an empty plan)."""
        return max(self.cycles, default=-1)

    @classmethod
    def from_cycles(cls, cycles: Iterable[int]) -> FaultPlan:
        """A plan failing exactly ``cycles`` (each >= 0)."""
        chosen = sorted({int(c) for c in cycles})
        if chosen and chosen[0] < 0:
            raise FaultInjectionError(f"fault cycle {chosen[0]} is negative")
        streaks: list[tuple[int, int]] = []
        for c in chosen:
            if streaks and streaks[-1][0] + streaks[-1][1] == c:
                streaks[-1] = (streaks[-1][0], streaks[-1][1] + 1)
            else:
                streaks.append((c, 1))
        return cls(frozenset(chosen), tuple(streaks))


def parse_fault_spec(spec: str) -> FaultPlan:
    """The plan of ``spec`` (``key=int`` pairs separated by commas, keys above)."""
    values: dict[str, int] = {}
    for item in spec.split(","):
        key, sep, text = item.strip().partition("=")
        if not sep or key not in _KEYS:
            raise FaultInjectionError(f"fault spec item {item.strip()!r}: expected key=int with "
                                      f"key one of {', '.join(_KEYS)}")
        if key in values:
            raise FaultInjectionError(f"fault spec gives {key!r} twice")
        try:
            values[key] = int(text)
        except ValueError:
            raise FaultInjectionError(f"fault spec {key}={text!r} is not an integer") from None
    missing = [k for k, default in _KEYS.items() if default is None and k not in values]
    if missing:
        raise FaultInjectionError(f"fault spec lacks {', '.join(missing)}")
    v = {k: values[k] if k in values else _default(k, default) for k, default in _KEYS.items()}
    if v["count"] < 1 or v["max_streak"] < 1 or v["start"] < 0 or v["seed"] < 0:
        raise FaultInjectionError("fault spec needs count >= 1, max_streak >= 1, start >= 0, "
                                  "seed >= 0")
    if not 1 <= v["min_gap"] <= v["max_gap"]:
        raise FaultInjectionError("fault spec needs 1 <= min_gap <= max_gap")
    rng = np.random.default_rng(v["seed"])
    cycles: list[int] = []
    cycle = v["start"]
    while len(cycles) < v["count"]:
        length = min(int(rng.integers(1, v["max_streak"] + 1)), v["count"] - len(cycles))
        cycles.extend(range(cycle, cycle + length))
        cycle += length + int(rng.integers(v["min_gap"], v["max_gap"] + 1))
    return FaultPlan.from_cycles(cycles)


def require_test_hooks(environ: Mapping[str, str]) -> None:
    """Raise :class:`FaultInjectionError` unless ``environ[TEST_HOOKS_ENV] == "1"``."""
    if environ.get(TEST_HOOKS_ENV) != "1":
        raise FaultInjectionError(f"solver-fault injection is a test hook; set {TEST_HOOKS_ENV}=1 "
                                  "to enable it")


def _default(key: str, default: int | None) -> int:
    if default is None:  # unreachable: required keys were checked
        raise FaultInjectionError(f"fault spec lacks {key}")
    return default
