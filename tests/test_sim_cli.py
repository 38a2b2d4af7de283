"""``vehicle-sim`` command-line errors: exit code 2 and one line naming the problem."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from vehicle_sim.cli import main

REPO = Path(__file__).resolve().parents[1]


def _free_link() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"udpin:127.0.0.1:{s.getsockname()[1]}"


@pytest.mark.parametrize("args,problem", [
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--rate-hz", "fast"], "--rate-hz: invalid float value"),
    (["--params", "/nonexistent/truth.toml"], "cannot read parameter file /nonexistent/truth.toml"),
    (["--drop-up", "1.5"], "drop probability 1.5 must lie in [0, 1)"),
    (["--rate-hz", "33"], "state period (1 / rate)"),
    (["--step-s", "0"], "integration step 0.0 s must lie in (0, 0.1]"),
    (["--noise-std", "0", "-1", "0", "0"], "noise std angle_rad = -1.0"),
    (["--link", "udp:1.2.3.4:5"], "must look like udpin:HOST:PORT"),
])
def test_bad_flags_exit_2_with_one_line(args: list[str], problem: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--no-zenoh", "--link", _free_link(), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and problem in err and err.startswith("vehicle-sim: error: ")


def test_bad_parameter_key_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "truth.toml"
    path.write_text("[vehicle]\nload_mass_kg = 0.2\ncable_m = 1.0\n")
    assert main(["--no-zenoh", "--link", _free_link(), "--params", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown VehicleParams key(s) cable_m" in err


def test_the_module_entry_point_exits_2_on_a_missing_file() -> None:
    done = subprocess.run([sys.executable, "-m", "vehicle_sim", "--no-zenoh", "--params", "missing.toml"],
                          cwd=REPO, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == ["vehicle-sim: error: cannot read parameter file missing.toml: "
                                        "No such file or directory"]
