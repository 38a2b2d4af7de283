"""`gcs status`, `gcs hold` and `gcs param` against the scripted autopilot on loopback."""

from __future__ import annotations

import json
import time

import pytest
from fake_autopilot import FakeAutopilot, FakeVehicle

from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.modes import FlightMode
from gcs_cli.cli import main
from gcs_cli.exit_codes import ExitCode


def test_status_json_has_every_section(capsys: pytest.CaptureFixture[str]) -> None:
    vehicle = FakeVehicle(position_m=[1.5, -0.5], reference=(1.5, -0.5))
    with FakeAutopilot(vehicle) as fa:
        code = main(["status", "--json", "--link", fa.endpoint])
    assert code == ExitCode.OK
    snap = json.loads(capsys.readouterr().out)
    assert snap["system_id"] == 1 and snap["link"] == fa.endpoint and snap["missing"] == []
    assert snap["mode"]["name"] == "HOLD" and snap["mode"]["armed"] is True
    assert snap["position"]["x_m"] == pytest.approx(1.5, abs=1e-4)
    assert snap["position"]["y_m"] == pytest.approx(-0.5, abs=1e-4)
    assert snap["load"]["theta_rad"] == pytest.approx(0.05)
    assert snap["target"] == {"x_m": pytest.approx(1.5), "y_m": pytest.approx(-0.5)}
    assert snap["health"]["sensors_healthy"] is True and snap["health"]["load_percent"] == pytest.approx(2.0)
    assert snap["controller"] == {"solve_ms": 1.5, "misses": 0.0, "fallbacks": 0.0, "gamma": 2.0,
                                  "d_hat_x": pytest.approx(0.01), "d_hat_y": pytest.approx(-0.02)}


def test_status_table_and_a_second_instance(capsys: pytest.CaptureFixture[str]) -> None:
    with FakeAutopilot(FakeVehicle(system_id=2)) as fa:
        assert main(["status", "--instance", "1", "--link", fa.endpoint]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "vehicle 2" in out and "HOLD" in out and "theta 0.0500 rad" in out


def test_hold_is_acknowledged() -> None:
    vehicle = FakeVehicle()
    vehicle.offer_setpoint((1.0, 1.0), time.monotonic())
    assert vehicle.request_mode(FlightMode.OFFBOARD) is None
    with FakeAutopilot(vehicle) as fa:
        assert main(["hold", "--link", fa.endpoint]) == ExitCode.OK
        assert fa.commands_seen == [(M.MAV_CMD_DO_SET_MODE, 0)] and vehicle.mode is FlightMode.HOLD


def test_param_set_and_list(capsys: pytest.CaptureFixture[str]) -> None:
    with FakeAutopilot() as fa:
        assert main(["param", "set", "MPC_HORIZON", "30", "--link", fa.endpoint]) == ExitCode.OK
        assert fa.vehicle.config.horizon == 30
        assert main(["param", "list", "--json", "--link", fa.endpoint]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "MPC_HORIZON = 30" in out
    listed = json.loads(out[out.index("{"):])
    assert listed["MPC_HORIZON"] == 30 and listed["MPC_Q_THETA"] == 20 and len(listed) == 21


def test_param_set_refusal_prints_the_reason_and_exits_3(capsys: pytest.CaptureFixture[str]) -> None:
    with FakeAutopilot() as fa:
        code = main(["param", "set", "MPC_HORIZON", "500", "--link", fa.endpoint])
        assert fa.vehicle.config.horizon == 40
    assert code == ExitCode.REFUSED
    err = capsys.readouterr().err
    assert "param set refused: MPC_HORIZON = 500 steps" in err and "MPC_HORIZON is still 40" in err


def test_unknown_parameter_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with FakeAutopilot() as fa:
        assert main(["param", "set", "NO_SUCH", "1", "--link", fa.endpoint]) == ExitCode.REFUSED
    assert "unknown parameter 'NO_SUCH'" in capsys.readouterr().err


def test_param_name_longer_than_16_is_usage_error() -> None:
    with FakeAutopilot() as fa:
        assert main(["param", "set", "A" * 17, "1", "--link", fa.endpoint]) == ExitCode.USAGE
