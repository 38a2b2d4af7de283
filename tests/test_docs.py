"""The benchmark page is what its data renders to, and every figure names a command that exists."""

from __future__ import annotations

import importlib.util
import json
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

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


def test_the_readme_says_where_the_envelope_stands_as_its_data_do() -> None:
    docs = _render_docs()
    readme = (ROOT / "README.md").read_text()
    assert readme == docs.readme_with_block(readme, docs.where_it_stands()), \
        "README.md is out of date: run python benchmarks/render_docs.py"


def _yardstick_row(seed: int, flight: int, verdict: str, hold_s: float | None, **controller: Any) -> dict[str, Any]:
    return {"seed": seed, "flight": flight, "wind_n": 4.0 + flight / 1000, "round_trip_s": 0.1 + flight / 10_000,
            "tolerated_hold_s": hold_s,
            "controller": {"verdict": verdict, "limit": "psi" if verdict == "limit_violated" else "",
                           "limit_excess_deg": 0.0, "max_psi_deg": 25.0, "max_psi_minus_theta_deg": 20.0,
                           "max_swing_deg": 40.0, **controller}}


def test_where_it_stands_counts_the_runs_and_names_the_bad_flights(tmp_path: Path) -> None:
    docs = _render_docs()
    run = {"flights": 2000, "arrived": 700, "refused": 2, "lost": 0, "left_box": 1, "over_angle_limit": 3,
           "deadline_overruns": 2, "compute_max_ms": 21.04}
    (tmp_path / "envelope.json").write_text(json.dumps({
        "commit": "abc1234", "conditions": {"date": "2026-12-24 20:15 UTC"},
        "seeds": {"0": {"ours": run, "baseline": {**run, "lost": 9, "compute_max_ms": 80.0}},
                  "1": {"ours": {**run, "arrived": 720, "deadline_overruns": 3, "compute_max_ms": 24.96}}}}))
    assert docs.where_it_stands(tmp_path) == (
        "**Where it stands.** On the declared envelope (seeds 0 and 1, 4000 flights; run of 2026-12-24, tree "
        "abc1234) 0 flights are lost and 2 leave the box, and 6 break an angle limit by more than the verdict's "
        "1 degree. "
        "1420 of the 3996 flights with an admissible target arrive (36%). 5 cycles run past the deadline on that "
        "run's host; the slowest takes 25.0 ms.")  # the baseline's counts are not ours
    rows = [_yardstick_row(0, 174, "limit_violated", 0.3, limit_excess_deg=7.3, max_swing_deg=64.1),
            _yardstick_row(0, 3, "arrived", 1.5),
            _yardstick_row(1, 919, "left_box", None, limit="", max_swing_deg=59.2)]
    (tmp_path / "feasibility_forward_thrust.json").write_text(json.dumps({"flights": rows}))
    (tmp_path / "feasibility_swing_35.json").write_text(json.dumps({"flights": [
        {**rows[0], "tolerated_hold_s": 0.2}, {**rows[2], "tolerated_hold_s": 0.4}]}))
    text = docs.where_it_stands(tmp_path)
    assert "yardstick" not in text.split(" Of the flights")[0]  # the run lists no bad flights: nothing to check
    assert "the controller breaks a limit on 2: 0:174 (psi, by 7.3 degrees), 1:919 (out of the box)," in text
    assert "in 4.17 to 4.92 N of wind with 117 to 192 ms of link delay" in text
    assert "swing the load to 59.2 to 64.1 degrees" in text
    assert text.endswith("within every limit, tolerating 0.3 s of failsafe flight at the start; none found for "
                         "1:919 after its loop round trip. With the load kept within 35 degrees of the vertical as "
                         "well, it finds them tolerating 0.2 to 0.4 s of failsafe flight at the start.")
    listed = {**run, "bad_flights": [{"flight": 174, "verdict": "limit_violated", "limit": "psi",
                                      "limit_excess_deg": 7.3}, {"flight": 5, "verdict": "lost", "limit": "",
                                                                 "limit_excess_deg": 0.0}]}
    (tmp_path / "envelope.json").write_text(json.dumps({
        "commit": "abc1234", "conditions": {"date": "2026-12-24 20:15 UTC"},
        "seeds": {"0": {"ours": listed}, "1": {"ours": {**run, "bad_flights": [
            {"flight": 919, "verdict": "left_box", "limit": "", "limit_excess_deg": 0.0}]}}}}))
    assert "The yardstick follows 2 of the run's 3 bad flights, not 0:5." in docs.where_it_stands(tmp_path)
    clean = {**run, "left_box": 0, "over_angle_limit": 0, "bad_flights": []}
    (tmp_path / "envelope.json").write_text(json.dumps({
        "commit": "abc1234", "conditions": {"date": "2026-12-24 20:15 UTC"},
        "seeds": {"0": {"ours": clean}, "1": {"ours": clean}}}))
    (tmp_path / "feasibility_forward_thrust.json").write_text(json.dumps({"flights": [rows[1]]}))
    assert docs.where_it_stands(tmp_path).endswith(
        "the slowest takes 21.0 ms. The controller flies every flight the yardstick follows within its limits.")
    (tmp_path / "controller_wcet.json").write_text(json.dumps({
        "commit": "def5678", "conditions": {"date": "2026-12-25 12:30 UTC"},
        "ours": {"states": 10000, "p99_ms": 9.168, "max_ms": 9.601, "over_deadline": 0,
                 "fallback_statuses": {"unrecoverable: y": 876, "time_limit_reached": 3}},
        "baseline": {"states": 10000, "p99_ms": 13.1, "max_ms": 13.9, "over_deadline": 1}}))
    assert docs.where_it_stands(tmp_path).endswith(
        "within its limits. Cold single cycles from 10000 states of every kind (run of 2026-12-25, tree "
        "def5678): p99 9.2 ms and the longest 9.6 ms, against targets of 2 and 10 ms; 3 ran out of the budget "
        "and 0 ran past the deadline.")  # ours, not the baseline's
    with pytest.raises(ValueError, match="README.md lacks the markers"):
        docs.readme_with_block("no markers here\n", text)
    start, end = docs.README_BLOCK
    assert docs.readme_with_block(f"a\n{start}\nold\n{end}\nb\n", "new") == f"a\n{start}\nnew\n{end}\nb\n"


def test_every_figure_names_a_benchmark_that_writes_its_data_file(tmp_path: Path) -> None:
    docs = _render_docs()
    assert docs.BENCHMARKS
    for bench in docs.BENCHMARKS:
        argv = shlex.split(bench.command)
        assert argv[0] == "python", bench.command
        if argv[1] == "-m":  # one of the project's programs, e.g. python -m campaign feasible
            assert (ROOT / argv[2] / "__main__.py").is_file(), bench.command
        else:
            assert (ROOT / argv[1]).is_file(), bench.command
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


def test_the_envelope_benchmark_names_the_flights_that_turned_bad_or_good() -> None:
    _benchmark_module("machine")  # the scripts import it from their own folder
    envelope = _benchmark_module("envelope")
    ours = [{"flight": i, "verdict": v} for i, v in
            enumerate(["arrived", "lost", "timed_out", "left_box", "limit_violated", "refused"])]
    base = [{"flight": i, "verdict": v} for i, v in
            enumerate(["limit_violated", "lost", "left_box", "arrived", "timed_out", "refused", "lost"])]
    changes = envelope.verdict_changes(ours, base)
    assert changes["shared"] == 6 and changes["changed"] == 4  # flight 6 flew in the baseline only
    assert changes["bad_only_in_baseline_flights"] == [0, 2]  # limit and box breaks that became good
    assert changes["bad_only_here_flights"] == [3, 4]
    assert changes["bad_in_both"] == 1  # flight 1: lost in both
    line = _render_docs()._changes(changes)
    assert line == "2 (0, 2) / 2 (3, 4) / 1"
    run = {"deadline_overruns": 2, "flights_with_overruns": 1, "overrun_flights": [1139], "compute_max_ms": 26.5}
    older = {"deadline_overruns": 0, "flights_with_overruns": 0, "compute_max_ms": 9.0}  # before flights were named
    timing = next(r for r in _render_docs()._envelope() if r.figure.startswith("seed 1: cycles over the deadline"))
    assert timing.value({"seeds": {"1": {"ours": run, "baseline": older}}}) == \
        "2 (1: 1139), 26.5 ms (baseline 0 (0), 9.0 ms)"


def test_the_envelope_benchmark_flies_a_tree_against_itself_and_finds_no_change(tmp_path: Path) -> None:
    out = tmp_path / "envelope.json"
    proc = subprocess.Popen([sys.executable, "benchmarks/envelope.py", "--flights", "3", "--seeds", "4",
                             "--baseline", str(ROOT), "--json", str(out), "--out", str(tmp_path / "runs")],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:  # the benchmark, its campaign and the campaign's workers: one session
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == 0, stderr.decode()
    figures = json.loads(out.read_text())
    seed = figures["seeds"]["4"]
    counts = ("arrived", "refused", "timed_out", "limit_violations", "left_box", "lost")
    assert sum(seed["ours"][k] for k in counts) == 3 == seed["ours"]["flights"]
    assert [seed["ours"][k] for k in counts] == [seed["baseline"][k] for k in counts]
    assert seed["changes"]["shared"] == 3 and seed["changes"]["changed"] == 0, seed["changes"]
    assert len(seed["ours"]["overrun_flights"]) == seed["ours"]["flights_with_overruns"]
    assert len(seed["ours"]["bad_flights"]) == sum(seed["ours"][k] for k in ("limit_violations", "left_box", "lost"))
    assert figures["commit"] == figures["baseline_commit"] and figures["conditions"]["cores"] >= 1
    assert b"seed 4 ours: flights 3" in stdout
    for name in ("baseline", "ours"):  # --out keeps each campaign's results, the rows the figures came from
        kept = json.loads((tmp_path / "runs" / f"{name}-4" / "summary.json").read_text())
        assert kept["flights"] == 3 and kept["arrived"] == seed[name]["arrived"], kept



def test_the_wcet_benchmark_counts_every_class_and_the_page_names_both_trees(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # the script imports its sibling machine.py
    wcet = _benchmark_module("controller_wcet")
    run = wcet.measure(10)  # two cold cycles of each class
    assert run["states"] == 10 == sum(c["count"] for c in run["classes"].values())
    assert set(run["classes"]) == set(wcet.CLASSES)
    assert run["p50_ms"] <= run["p99_ms"] <= run["max_ms"] and run["nonfinite"] == 0 == run["out_of_limit"]
    rows = {r.figure: r for r in _render_docs()._wcet()}
    trees = rows["trees: this one, the baseline"]
    assert trees.value({"ours": run, "baseline": run, "commit": "69b754c", "baseline_commit": "0b80418"}) == \
        "69b754c, 0b80418"
    assert trees.value({"ours": run, "baseline": run}) == "-, -"  # a file from before the commits were kept
