"""The benchmark page is what its data renders to, and every figure names a command that exists."""

from __future__ import annotations

import importlib.util
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _benchmark_module(name: str):  # noqa: ANN202 - the benchmarks folder is scripts, not a package
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _render_docs():  # noqa: ANN202 - as _benchmark_module
    return _benchmark_module("render_docs")


def test_the_benchmark_page_is_rendered_from_its_data() -> None:
    docs = _render_docs()
    assert (ROOT / "docs" / "benchmarks.md").read_text() == docs.render(), \
        "docs/benchmarks.md is out of date: run python benchmarks/render_docs.py"


def test_every_figure_names_a_benchmark_that_writes_its_data_file(tmp_path: Path) -> None:
    docs = _render_docs()
    assert docs.BENCHMARKS
    for bench in docs.BENCHMARKS:
        argv = shlex.split(bench.command)
        assert argv[0] == "python" and (ROOT / argv[1]).is_file(), bench.command
        assert argv[argv.index("--json") + 1] == f"docs/data/{bench.name}.json", bench.command
    assert "Not measured in this revision" in docs.render(tmp_path)  # an empty data folder says so


def test_run_conditions_read_steal_from_proc_stat_and_the_page_says_it() -> None:
    machine = _benchmark_module("machine")
    stat = ("cpu  4705 356 584 3699 23 23 0 1250 0 0\n"  # user nice system idle iowait irq softirq steal ...
            "cpu0 1393 192 290 1883 9 12 0 625 0 0\nintr 114930548 113199788 3 0\n")
    assert machine.steal_s(stat, 100.0) == 12.5  # the summed line, not a core's
    assert machine.steal_s("cpu  1 2 3 4 5 6 7\n", 100.0) is None  # a kernel that does not count steal
    assert machine.cpu_model("processor\t: 0\nmodel name\t: AMD EPYC 7B13\nflags\t: fpu\n") == "AMD EPYC 7B13"
    assert machine.cpu_model("processor\t: 0\n") == "unknown"
    c = machine.RunConditions().finish()
    assert c["cores"] >= 1 and c["wall_s"] >= 0.0 and len(c["loadavg_1min"]) == 2
    assert c["steal_s"] is None or c["steal_s"] >= 0.0
    line = _render_docs().conditions({**c, "steal_s": 3.0, "wall_s": 100.0, "cores": 2, "steal_share": 0.015,
                                      "cpu": "AMD EPYC 7B13", "loadavg_1min": [0.5, 2.5]})
    assert "2 cores of AMD EPYC 7B13" in line and "3.0 of the run's 200 CPU-seconds (1.5% steal)" in line
    assert "load average 0.5 before, 2.5 after" in line
