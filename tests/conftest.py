"""Test tiers, applied here so that one table says which tests start processes.

``unit``      pure functions and in-process loops on a fake clock or in-process sockets; `make test-fast`.
``process``   starts the programs (or other processes) and talks to them over loopback sockets.
``realtime``  a process test that flies in real time (slower; its figures belong to the benchmarks).
``interop``   a process test that flies the vehicle with a third-party ground station (MAVSDK, MAVProxy).

A test outside the process tier that tries to start a process fails and says so, so the table
cannot fall behind the tests.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator

import pytest

# Under xdist the workers share the cores: one BLAS thread each, or OpenBLAS's spinning threads
# spend CPU the other worker needs (imported before any test module imports numpy).
if os.environ.get("PYTEST_XDIST_WORKER"):
    import autopilot.ui.one_blas_thread  # noqa: F401

# Modules whose every test starts processes, and single tests in otherwise fast modules.
PROCESS_MODULES = frozenset({
    "test_autopilot_cli.py", "test_autopilot_sitl.py", "test_bad_commands.py", "test_end_to_end.py",
    "test_hostile_mavlink.py", "test_interop.py", "test_lossy_link.py", "test_peer_death.py", "test_sim_link.py",
    "test_solver_faults.py", "test_zenoh_liveliness.py", "test_mission_flight.py", "test_tlog.py",
    "test_foxglove.py", "test_dependencies.py",
})
PROCESS_TESTS = frozenset({
    "test_signing.py::test_signed_links_refuse_and_count_unsigned_forged_replayed_and_stale",
    "test_gcs_plot.py::test_plot_of_a_log_from_the_real_programs_in_lockstep",
    "test_gcs_goto.py::test_sigint_stops_streaming_and_the_vehicle_holds_the_target",
    "test_sim_cli.py::test_the_module_entry_point_exits_2_on_a_missing_file",
    "test_mcap.py::test_a_lockstep_flight_records_every_topic_with_one_state_per_cycle",
    "test_docs.py::test_the_envelope_benchmark_flies_a_tree_against_itself_and_finds_no_change",
})
REALTIME_MODULES = frozenset({"test_autopilot_sitl.py", "test_peer_death.py", "test_hostile_mavlink.py",
                              "test_lossy_link.py"})
INTEROP_MODULES = frozenset({"test_interop.py"})


def pytest_configure(config: pytest.Config) -> None:
    for name, text in (("unit", "fast: pure functions and in-process loops (make test-fast)"),
                       ("process", "starts processes and talks to them over loopback sockets"),
                       ("realtime", "a process test flown in real time"),
                       ("interop", "a process test with a third-party ground station")):
        config.addinivalue_line("markers", f"{name}: {text}")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    del config
    for item in items:
        module = item.path.name
        test = f"{module}::{item.name.split('[', 1)[0]}"
        if module in PROCESS_MODULES or test in PROCESS_TESTS or item.get_closest_marker("process"):
            item.add_marker(pytest.mark.process)
            if module in REALTIME_MODULES:
                item.add_marker(pytest.mark.realtime)
            if module in INTEROP_MODULES:
                item.add_marker(pytest.mark.interop)
        else:
            item.add_marker(pytest.mark.unit)


@pytest.fixture(autouse=True)
def _no_processes_in_the_fast_tier(request: pytest.FixtureRequest,
                                   monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    if request.node.get_closest_marker("process") is None:
        def refuse(*args: object, **kwargs: object) -> None:
            raise AssertionError(f"{request.node.nodeid} starts a process: list it in tests/conftest.py "
                                 "(PROCESS_MODULES or PROCESS_TESTS)")
        monkeypatch.setattr(subprocess.Popen, "__init__", refuse)
    yield
