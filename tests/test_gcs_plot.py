"""``gcs plot`` and ``gcs animate``: files from a flight log, one-line errors for a bad log.

Most tests write the log from an in-process closed loop (controller on the nonlinear
truth) in the autopilot's own record format; one flies the real programs in lockstep.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from autopilot.core.controller import Controller
from autopilot.links.flight_log import FlightLog
from autopilot.links.mcap_log import McapRecorder
from autopilot.params import ControllerConfig, VehicleParams
from gcs_cli.cli import main
from gcs_cli.plot import Flight, load_flight, load_position
from tests.images import assert_real_png
from tests.procs import ROOT, free_port, programs
from vehicle_sim.dynamics import simulate

FIGURES = ("positions.png", "angles.png", "thrusts.png", "d_hat.png", "response.png", "path.png")


def write_flight_log(path: Path, seconds: float = 4.0, reference_m: tuple[float, float] = (2.0, 1.0)) -> Path:
    """A flight log of ``seconds`` of closed loop from rest at (0, 0), fields as autopilot.loop.flight writes them."""
    params, config = VehicleParams(), ControllerConfig()
    ctl = Controller(params, config)
    ctl.set_reference(reference_m)
    log = FlightLog(path, params, config)
    x = np.zeros(8)
    for k in range(int(round(seconds / config.dt_s))):
        r = ctl.step(x)
        log.write({"time_s": k * config.dt_s, "state": x, "reference_m": ctl.reference_m, "x_ref": r.x_ref,
                   "u_ref_n": r.u_ref, "d_hat": r.d_hat, "u_n": r.u_n, "cost": r.cost, "gamma": r.gamma,
                   "terminal_active": r.terminal_active, "estimator_ms": r.estimator_s * 1e3,
                   "ots_ms": r.ots_s * 1e3, "mpc_ms": r.mpc_s * 1e3, "compute_ms": r.total_s * 1e3,
                   "response_ms": r.total_s * 1e3 + 0.2, "deadline_ms": config.deadline_s * 1e3,
                   "source": r.source.value, "fallback": r.fallback, "status": r.status,
                   "mode": "OFFBOARD", "stale": False})
        x = simulate(x, r.u_n, params, config.dt_s)
    log.close()
    return path


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_flight_log(tmp_path_factory.mktemp("log") / "flight.jsonl")


def test_plot_writes_every_figure_and_prints_the_files(flight_log: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plot", str(flight_log), "--out", str(tmp_path / "figs")]) == 0
    printed = capsys.readouterr().out.split()
    assert [Path(p).name for p in printed] == list(FIGURES)
    for name in FIGURES:
        assert_real_png(tmp_path / "figs" / name)


def test_the_load_hangs_a_tether_length_below_and_beside_the_drone(flight_log: Path) -> None:
    flight = load_flight(flight_log)
    load = load_position(flight.state, flight.model.tether_length_m)
    offset = load - flight.state[:, :2]
    np.testing.assert_allclose(np.hypot(offset[:, 0], offset[:, 1]), 1.5, rtol=1e-12)
    np.testing.assert_allclose(np.arctan2(offset[:, 0], -offset[:, 1]), flight.state[:, 3], atol=1e-12)
    assert flight.config.psi_limit_rad == pytest.approx(np.pi / 6)


def test_animate_writes_a_gif_with_one_frame_per_period_of_its_fps(flight_log: Path, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flight.gif"
    assert main(["animate", str(flight_log), str(out), "--fps", "2"]) == 0  # 0, 0.5, .. 3.5 s of the 4 s log
    assert "8 frames" in capsys.readouterr().out
    assert out.read_bytes()[:6] == b"GIF89a" and out.stat().st_size > 20_000
    with Image.open(out) as gif:
        assert gif.n_frames == 8 and gif.info["duration"] == 500  # ms per frame: plays in real time


@pytest.mark.parametrize("content, message", [
    (None, "cannot read flight log"),
    ("", "is empty"),
    ('{"format": "other"}\n', "is not a tethered-sitl-flight-log"),
    ('{"format": "tethered-sitl-flight-log", "version": 1, "model": {}, "controller": {}}\n', "no cycles"),
    ('{"format": "tethered-sitl-flight-log", "version": 1, "model": {"mass": 1}, "controller": {}}\n{}\n',
     "unknown VehicleParams key"),
    ('{"format": "tethered-sitl-flight-log", "version": 1, "model": {}, "controller": {}}\n{"time_s": 0}\n',
     "column 'state' is missing"),
    ("not json\n", "malformed JSON"),
])
def test_a_bad_log_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                          content: str | None, message: str) -> None:
    log = tmp_path / "bad.jsonl"
    if content is not None:
        log.write_text(content)
    for argv in (["plot", str(log), "--out", str(tmp_path)], ["animate", str(log), str(tmp_path / "a.gif")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"gcs {argv[0]}: ") and message in err, err


def test_animate_refuses_an_unknown_format(flight_log: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["animate", str(flight_log), str(tmp_path / "a.avi")]) == 2
    assert "use .gif or .mp4" in capsys.readouterr().err


def test_plot_of_a_log_from_the_real_programs_in_lockstep(tmp_path: Path) -> None:
    sim_port, gcs_port = free_port(), free_port()
    log = tmp_path / "flight.jsonl"
    with programs(tmp_path) as start:
        sim = start("vehicle_sim", "vehicle_sim", "--link", f"udpin:127.0.0.1:{sim_port}", "--lockstep",
                    "--duration", "4", "--no-zenoh")
        pilot = start("autopilot", "autopilot", "--sim", f"udpout:127.0.0.1:{sim_port}", "--gcs",
                      f"udpin:127.0.0.1:{gcs_port}", "--lockstep", "--no-zenoh", "--flight-log", str(log),
                      "--duration", "4")
        assert pilot.wait(60) == 0, pilot.stderr()
        sim.wait(20)
    flight: Flight = load_flight(log)
    assert flight.time_s.size >= 30 and flight.time_s[-1] >= 3.0
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "gcs_cli", "plot", str(log), "--out", str(tmp_path / "figs")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    for name in FIGURES:
        assert_real_png(tmp_path / "figs" / name, min_bytes=5000)


def test_an_mcap_recording_plots_the_same_flight_as_the_flight_log(tmp_path: Path) -> None:
    """The same closed loop written both ways (payloads as the flight loop publishes them) reads back equal."""
    params, config = VehicleParams(), ControllerConfig()
    ctl = Controller(params, config)
    ctl.set_reference((2.0, 1.0))
    log = FlightLog(tmp_path / "f.jsonl", params, config)
    rec = McapRecorder(tmp_path / "f.mcap", 1, {"model": dataclasses.asdict(params),
                                                 "controller": dataclasses.asdict(config)})
    x_ref, u_ref = ctl.target
    rec.record("target", {"reference_x_m": 2.0, "reference_y_m": 1.0, "x_ref": x_ref, "u_ref_n": u_ref,
                          "gamma": ctl.gamma, "mode": "OFFBOARD"}, 0.0)
    x = np.zeros(8)
    for k in range(30):
        r, t = ctl.step(x), k * config.dt_s
        log.write({"time_s": t, "state": x, "reference_m": ctl.reference_m, "u_ref_n": u_ref, "d_hat": r.d_hat,
                   "u_n": r.u_n, "response_ms": 0.5 + k})
        rec.record("state", {"time_s": t, **dict(zip(("x_m", "y_m", "psi_rad", "theta_rad", "vx_m_s", "vy_m_s",
                                                        "psi_dot_rad_s", "theta_dot_rad_s"), x, strict=True)),
                             "u_n": r.u_n, "mode": "OFFBOARD", "stale": False}, t)
        rec.record("d_hat", {"time_s": t, "d_hat": r.d_hat}, t)
        rec.record("cycle", {"time_s": t, "response_ms": 0.5 + k}, t)
        x = simulate(x, r.u_n, params, config.dt_s)
    log.close()
    rec.close()
    a, b = load_flight(tmp_path / "f.jsonl"), load_flight(tmp_path / "f.mcap")
    assert a.model == b.model and a.config == b.config
    for name in ("time_s", "state", "reference_m", "u_n", "u_ref_n", "d_hat", "response_ms"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=1e-12, err_msg=name)


def test_a_truncated_mcap_is_refused_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "bad.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 40)
    assert main(["plot", str(tmp_path / "bad.mcap"), "--out", str(tmp_path)]) == 2
    assert "bad.mcap" in capsys.readouterr().err
