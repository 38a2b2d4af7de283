"""Honest dependencies: a MAVLink gcs command loads neither matplotlib nor psutil nor the Foxglove SDK."""

from __future__ import annotations

import subprocess
import sys

from tests.procs import ROOT

_PROBE = """
import sys
from gcs_cli import cli
for argv in (["status", "--help"], ["goto", "--help"], ["mission", "upload", "--help"]):
    try:
        cli.main(argv)
    except SystemExit:  # --help
        pass
print(" ".join(sorted(m for m in ("matplotlib", "psutil", "foxglove") if m in sys.modules)) or "none")
"""


def test_gcs_goto_and_status_do_not_load_plotting_benchmark_or_foxglove_packages() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         check=True).stdout
    assert out.splitlines()[-1] == "none", out
