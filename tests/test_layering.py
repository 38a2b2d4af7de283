"""The doors between the rooms, checked over every module's imports (ast, nothing is imported).

Rooms (README, "Architecture"): the shared contract (``autopilot.params``, ``autopilot.errors``),
the control core, the wire, the links, the command-line edge (``autopilot.ui``) and the flight
loop; ``vehicle_sim`` and ``gcs_cli`` see only the contract, the wire, the links and the edge.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("autopilot", "vehicle_sim", "gcs_cli", "campaign")
CONTRACT = ("autopilot.params", "autopilot.errors")
SOLVERS = ("numpy", "scipy", "clarabel", "daqp")
IO_MODULES = ("socket", "select", "selectors", "asyncio", "threading", "subprocess", "zenoh", "pymavlink")
CORE_CLOCK = ("perf_counter", "perf_counter_ns")  # the only clock the core may name: an injected timer's default


@dataclass(frozen=True)
class Rule:
    """Which project modules a room may import, and which outside packages."""

    project: tuple[str, ...]  # prefixes of project modules allowed
    outside: tuple[str, ...] | None  # top-level outside packages allowed (None: any but IO_MODULES' ban)
    banned: tuple[str, ...] = ()  # top-level modules never allowed


def _room_of(module: str) -> str:
    parts = module.split(".")
    if parts[0] != "autopilot":
        return parts[0]
    if module in CONTRACT:
        return "contract"
    if len(parts) > 1 and parts[1] in ("core", "wire", "links", "loop", "ui"):
        return parts[1]
    return "program"  # autopilot.cli, autopilot.__main__


EDGE = CONTRACT + ("autopilot.wire", "autopilot.links", "autopilot.ui")
RULES: dict[str, Rule] = {
    "contract": Rule(CONTRACT, None, IO_MODULES),
    "core": Rule(CONTRACT + ("autopilot.core",), SOLVERS, IO_MODULES),
    "wire": Rule(CONTRACT + ("autopilot.wire",), ("numpy", "orjson", "pymavlink"),  # orjson: pure JSON encoding
                 tuple(m for m in IO_MODULES if m != "pymavlink")),
    "links": Rule(CONTRACT + ("autopilot.wire", "autopilot.links"), None),
    "ui": Rule(EDGE, None),
    "loop": Rule(("autopilot",), None),
    "program": Rule(("autopilot",), None),
    "vehicle_sim": Rule(EDGE + ("vehicle_sim",), None),
    "gcs_cli": Rule(EDGE + ("gcs_cli",), None),
    "campaign": Rule(("autopilot", "vehicle_sim", "gcs_cli", "campaign"), None),
}
STDLIB_OK_EVERYWHERE = frozenset({"__future__", "abc", "argparse", "bisect", "collections", "contextlib", "copy",
                                  "dataclasses", "enum", "errno", "functools", "gc", "hashlib", "heapq", "hmac",
                                  "io", "itertools", "json", "logging", "math", "operator", "os", "pathlib", "random",
                                  "re", "signal", "statistics", "string", "struct", "sys", "textwrap", "time",
                                  "tomllib", "types", "typing", "warnings", "weakref", "zlib"})


def _imports(tree: ast.AST, module: str) -> list[tuple[int, str]]:
    found: list[tuple[int, str]] = []
    package = module if module.endswith("__init__") else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name.split(".")[0] in PACKAGES and (ROOT / name.replace(".", "/")).is_dir():  # a package: its modules
                found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
            else:
                found.append((node.lineno, name))
    return found


def _clock_uses(tree: ast.AST) -> list[tuple[int, str]]:
    """Names of the ``time`` module a core module uses other than the injected timer's default."""
    bad: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "time" \
                and node.attr not in CORE_CLOCK:
            bad.append((node.lineno, f"time.{node.attr}"))
        if isinstance(node, ast.ImportFrom) and node.module == "time":
            bad += [(node.lineno, f"time.{a.name}") for a in node.names if a.name not in CORE_CLOCK]
    return bad


def _allowed(rule: Rule, target: str) -> bool:
    top = target.split(".")[0]
    if top in PACKAGES:
        return any(target == p or target.startswith(p + ".") for p in rule.project)
    if top in rule.banned:
        return False
    if rule.outside is None or top in STDLIB_OK_EVERYWHERE:
        return True
    return top in rule.outside


def violations(source: str, module: str) -> list[str]:
    """Every import of ``source`` (the text of module ``module``) that breaks its room's rule."""
    tree = ast.parse(source)
    room = _room_of(module)
    rule = RULES[room]
    found = [f"{module}:{line}: the {room} room may not import {target}"
             for line, target in _imports(tree, module) if not _allowed(rule, target)]
    if room == "core":
        found += [f"{module}:{line}: the core may not use the clock ({name}); inject a timer"
                  for line, name in _clock_uses(tree)]
    return found


def _modules() -> list[tuple[str, Path]]:
    out = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            out.append((".".join(rel.parts), path))
    return out


def test_every_module_keeps_to_its_room() -> None:
    modules = _modules()
    assert len(modules) > 40  # the walk found the tree
    broken = [v for name, path in modules for v in violations(path.read_text(), name)]
    assert broken == []


@pytest.mark.parametrize(("module", "source", "expected"), [
    ("autopilot.core.mpc", "import socket\n", "the core room may not import socket"),
    ("autopilot.core.mpc", "from autopilot.wire.mavlink import mavlink2\n", "may not import autopilot.wire.mavlink"),
    ("autopilot.core.mpc", "import time\nt = time.monotonic()\n", "the core may not use the clock (time.monotonic)"),
    ("autopilot.core.mpc", "from autopilot.loop import flight\n", "may not import autopilot.loop.flight"),
    ("autopilot.wire.setpoints", "from autopilot.core.model import linearise\n", "may not import autopilot.core.model"),
    ("autopilot.wire.setpoints", "import zenoh\n", "the wire room may not import zenoh"),
    ("autopilot.links.transport", "from autopilot.loop.flight import FlightLoop\n", "may not import autopilot.loop"),
    ("vehicle_sim.runner", "from autopilot.core.controller import Controller\n", "may not import autopilot.core"),
    ("gcs_cli.plot", "from autopilot import controller\n", "may not import autopilot.controller"),
    ("gcs_cli.plot", "from ..autopilot.loop import flight\n", "may not import"),
])
def test_a_broken_door_is_named(module: str, source: str, expected: str) -> None:
    found = violations(source, module)
    assert len(found) == 1 and expected in found[0], found


@pytest.mark.parametrize(("module", "source"), [
    ("autopilot.core.mpc", "import time\nimport numpy as np\ndef f(timer=time.perf_counter): ...\n"),
    ("autopilot.core.controller", "from autopilot.params import ControllerConfig\nfrom autopilot.core import model\n"),
    ("autopilot.wire.sim_link", "from autopilot.wire.mavlink import mavlink2\nimport numpy\n"),
    ("vehicle_sim.runner", "from autopilot.links.transport import Received\nfrom autopilot.wire import sim_link\n"),
    ("autopilot.loop.flight", "from autopilot.core.controller import Controller\nimport select\n"),
])
def test_an_open_door_passes(module: str, source: str) -> None:
    assert violations(source, module) == []
