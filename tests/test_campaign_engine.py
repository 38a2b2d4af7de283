"""The campaign engine: same rows on any engine and worker count, interrupt keeps flights, resume, replay, CLI."""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from autopilot.links.flight_log import read_flight_log
from campaign import cli
from campaign.engine import _Interrupt, run_campaign
from campaign.results import read_rows
from campaign.spec import load_spec

ROOT = Path(__file__).resolve().parent.parent
TIMING = ("compute_p99_ms", "compute_max_ms", "deadline_overruns")
SHORT = """
[campaign]
name = "short"
seed = 11
flights = 6
duration_s = 1.5
[start]
x_m = {uniform = [-3, 3]}
y_m = {uniform = [-3, 3]}
[[targets]]
x_m = {uniform = [-3, 3]}
y_m = {uniform = [-3, 3]}
[wind]
force_n = {choice = [[0, 0], [1.0, 0.5]]}
gust_std_n = 0.2
[link]
delay_down_ms = {uniform = [0, 50]}
drop_down = 0.1
[noise]
position_m = 0.01
"""


def _rows(out: Path) -> list[dict]:
    """The rows without the measured compute times; NaN as None, so that equal rows compare equal."""
    return [{k: None if isinstance(v, float) and math.isnan(v) else v for k, v in r.items() if k not in TIMING}
            for r in read_rows(out)]


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("spec") / "short.toml"
    path.write_text(SHORT)
    return path


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """One LocalCluster of two worker processes for the tests that need only some engine."""
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None, host="127.0.0.1",
                      silence_logs=40) as local, Client(local) as client:
        yield client


@pytest.fixture(scope="module")
def two_workers(spec_file: Path, cluster: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("two")
    run_campaign(load_spec(spec_file), 6, out, client=cluster, progress=False)
    return out


@pytest.mark.process
def test_one_and_two_local_workers_give_the_same_rows(spec_file: Path, two_workers: Path, tmp_path: Path) -> None:
    outcome = run_campaign(load_spec(spec_file), 6, tmp_path, workers=1, progress=False)
    assert outcome.summary["engine"] == "local"
    assert outcome.summary["workers"] == 1 and not outcome.summary["partial"]
    assert _rows(tmp_path) == _rows(two_workers)
    summary = json.loads((two_workers / "summary.json").read_text())
    for key in ("flights", "arrived", "refused", "timed_out", "limit_violations", "left_box", "lost",
                "deadline_overruns", "flights_per_s", "seed"):
        assert key in summary
    assert summary["flights"] == 6 and summary["workers"] == 2 and summary["seed"] == 11
    assert sum(summary[k] for k in ("arrived", "refused", "timed_out", "limit_violations", "left_box", "lost")) == 6


@pytest.mark.process
def test_an_interrupt_keeps_finished_flights_and_resume_flies_the_rest(spec_file: Path, two_workers: Path,
                                                                        cluster: Any, tmp_path: Path) -> None:
    seen: list[int] = []

    def interrupt_after_two(row: dict) -> None:
        seen.append(row["flight"])
        if len(seen) == 2:
            raise KeyboardInterrupt

    outcome = run_campaign(load_spec(spec_file), 6, tmp_path, client=cluster, progress=False,
                           on_row=interrupt_after_two)
    assert outcome.interrupted and outcome.summary["partial"]
    kept = read_rows(tmp_path)
    assert 2 <= len(kept) < 6 and {r["flight"] for r in kept} >= set(seen[:2])
    assert json.loads((tmp_path / "summary.json").read_text())["flights"] == len(kept)
    flown: list[int] = []
    resumed = run_campaign(load_spec(spec_file), 6, tmp_path, client=cluster, progress=False, resume=True,
                           on_row=lambda row: flown.append(row["flight"]))
    assert not resumed.interrupted and resumed.summary["flights"] == 6
    assert set(flown) == set(range(6)) - {r["flight"] for r in kept}  # only the missing ones were flown
    assert _rows(tmp_path) == _rows(two_workers)


@pytest.mark.process
def test_replay_writes_a_flight_log_and_matches_its_row(two_workers: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "flight-3.jsonl"
    assert cli.main(["replay", str(two_workers), "3", "--log", str(log)]) == 0
    assert "identical to its row" in capsys.readouterr().out
    header, columns = read_flight_log(log)
    row = next(r for r in read_rows(two_workers) if r["flight"] == 3)
    assert header["format"] == "tethered-sitl-flight-log" and len(columns["time_s"]) == row["cycles"]
    assert columns["reference_m"][-1].tolist() == [row["target0_x_m"], row["target0_y_m"]]


@pytest.mark.process
def test_replay_says_what_differs_from_a_doctored_row(two_workers: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    import pandas as pd

    doctored = tmp_path / "doctored"
    doctored.mkdir()
    (doctored / "campaign.json").write_text((two_workers / "campaign.json").read_text())
    frame = pd.read_parquet(two_workers / "results.parquet")
    frame.loc[frame["flight"] == 2, "final_x_m"] += 0.5
    frame.to_parquet(doctored / "results.parquet", index=False)
    assert cli.main(["replay", str(doctored), "2"]) == 1
    assert "differs from its row: final_x_m" in capsys.readouterr().out


@pytest.mark.process
def test_compare_puts_two_result_sets_side_by_side(two_workers: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["compare", str(two_workers), str(two_workers)]) == 0
    out = capsys.readouterr().out
    assert "arrived" in out and "0 of 6 shared flights changed verdict" in out


@pytest.mark.parametrize("argv, words", [
    (["run", "missing.toml"], "cannot read scenario file"),
    (["replay", "/nonexistent-dir", "0"], "no readable campaign.json"),
])
def test_cli_errors_are_one_line_and_exit_2(argv: list[str], words: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1


@pytest.mark.process
def test_cli_refuses_a_bad_key_and_a_resume_of_another_campaign(spec_file: Path, two_workers: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(SHORT.replace("gust_std_n", "gust_sdt_n"))
    assert cli.main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "wind: unknown key(s) gust_sdt_n" in capsys.readouterr().err
    assert cli.main(["run", str(spec_file), "--seed", "12", "--resume", "--out", str(two_workers)]) == 2
    assert "holds another campaign" in capsys.readouterr().err


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_line(proc: subprocess.Popen[bytes], words: bytes, timeout_s: float) -> bytes:
    """Output of ``proc`` (stderr) up to the first line holding ``words``, within ``timeout_s``."""
    assert proc.stderr is not None
    seen = b""
    deadline = time.monotonic() + timeout_s
    while words not in seen:
        left = deadline - time.monotonic()
        assert left > 0, f"no {words!r} within {timeout_s} s: {seen.decode(errors='replace')}"
        ready, _, _ = select.select([proc.stderr], [], [], left)
        if ready:
            chunk = os.read(proc.stderr.fileno(), 65536)
            assert chunk, f"exited before {words!r}: {seen.decode(errors='replace')}"
            seen += chunk
    return seen


@pytest.mark.process
def test_a_real_dask_scheduler_with_two_workers_gives_the_same_rows(spec_file: Path, two_workers: Path,
                                                                    tmp_path: Path) -> None:
    port = _free_tcp_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    started: list[subprocess.Popen[bytes]] = []
    try:
        scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                      "--port", str(port), "--dashboard-address", "127.0.0.1:0"],
                                     cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        started.append(scheduler)
        _wait_line(scheduler, b"Scheduler at", 60.0)
        address = f"tcp://127.0.0.1:{port}"
        for _ in range(2):
            worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                       "--nworkers", "1", "--no-nanny", "--host", "127.0.0.1",
                                       "--dashboard-address", "127.0.0.1:0"],
                                      cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE)
            started.append(worker)
            _wait_line(worker, b"Registered to", 60.0)
        outcome = run_campaign(load_spec(spec_file), 6, tmp_path, scheduler=address, progress=False)
        assert outcome.summary["workers"] == 2 and outcome.summary["engine"] == address
        assert _rows(tmp_path) == _rows(two_workers)
    finally:
        for proc in reversed(started):
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


def test_ctrl_c_inside_the_engine_only_sets_its_flag_and_the_handler_is_put_back() -> None:
    """A SIGINT while the engine collects raises nothing where the main thread happens to be
    (inside a lock's release it escaped as RuntimeError); an ignored SIGINT stays ignored."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with _Interrupt() as interrupt:
            os.kill(os.getpid(), signal.SIGINT)  # handled before the next bytecode: no KeyboardInterrupt
            time.sleep(0)
            assert interrupt.requested
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with _Interrupt() as interrupt:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0)
            assert not interrupt.requested
    finally:
        signal.signal(signal.SIGINT, before)


def _default_sigint() -> None:
    """Ctrl-C's default action in the child: a suite started in the background of a shell
    without job control inherits SIGINT ignored, and Python then keeps it ignored."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.process
def test_ctrl_c_on_the_command_keeps_finished_flights_and_exits_130(spec_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "campaign", "run", str(spec_file), "--flights", "40",
                             "--workers", "1", "--out", str(out), "--no-figures"],
                            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=_default_sigint)
    try:
        assert proc.stdout is not None
        seen = b""
        deadline = time.monotonic() + 120.0
        while b"flight " not in seen:  # the first finished flight is reported on stdout
            left = deadline - time.monotonic()
            assert left > 0, seen
            ready, _, _ = select.select([proc.stdout], [], [], left)
            if ready:
                chunk = os.read(proc.stdout.fileno(), 65536)
                assert chunk, proc.stderr.read() if proc.stderr else b""
                seen += chunk
        os.kill(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == 130, stderr
    assert b"interrupted: the finished flights are kept" in stderr
    summary = json.loads((out / "summary.json").read_text())
    kept = read_rows(out)
    assert summary["partial"] and summary["flights"] == len(kept) and 1 <= len(kept) < 40
