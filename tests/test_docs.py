"""The benchmark page is what its data renders to, and every figure names a command that exists."""

from __future__ import annotations

import importlib.util
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _render_docs():  # noqa: ANN202 - the benchmarks folder is scripts, not a package
    spec = importlib.util.spec_from_file_location("render_docs", ROOT / "benchmarks" / "render_docs.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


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
