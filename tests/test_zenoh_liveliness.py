"""Zenoh liveliness after kill -9, and Zenoh JSON5 config files passed through ``--zenoh-config``.

Real programs on fresh loopback ports, killed by pid; every wait is on Zenoh samples with a deadline.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import zenoh

from autopilot.links.telemetry import make_config
from tests.procs import Ports, free_port, programs
from tests.zenoh_watch import Watch, topic_is

DETECT_S = 1.0


def test_a_monitor_sees_each_killed_program_leave_and_return(tmp_path: Path) -> None:
    ports = Ports()
    measured: dict[str, tuple[float, float]] = {}
    with Watch(make_config(connect=[ports.zenoh_endpoint])) as watch, programs(tmp_path) as start:
        args = {"autopilot": ["autopilot", *ports.autopilot_args()],
                "vehicle-sim": ["vehicle_sim", *ports.sim_args()]}
        procs = {name: start(name, *a) for name, a in args.items()}
        assert watch.wait(topic_is("truth"), 20.0) is not None
        assert watch.wait(topic_is("state"), 20.0) is not None, procs["autopilot"].stderr()
        for name, data_topic in (("autopilot", "state"), ("vehicle-sim", "truth")):
            assert watch.wait(topic_is(f"alive/{name}"), 5.0) is not None  # history=True: the live token
            mark = watch.mark()
            killed = time.monotonic()
            procs[name].kill()
            gone = watch.wait(topic_is(f"alive/{name}", "DELETE"), 5.0, mark)
            assert gone is not None
            mark = watch.mark()
            restarted = time.monotonic()
            procs[name] = start(f"{name}-2", *args[name])
            back = watch.wait(topic_is(f"alive/{name}"), 20.0, mark)
            data = watch.wait(topic_is(data_topic), 20.0, mark)
            assert back is not None and data is not None, procs[name].stderr()
            measured[name] = (gone.t - killed, max(back.t, data.t) - restarted)
    print("\n" + "; ".join(f"{name}: liveliness DELETE {d * 1e3:.0f} ms after kill -9, token and data back "
                           f"{r:.2f} s after restart" for name, (d, r) in measured.items()))
    assert all(d <= DETECT_S for d, _ in measured.values()), measured


def _write_json5(path: Path, config: dict) -> Path:
    """``config`` as a JSON5 file (JSON is JSON5), for ``--zenoh-config`` and ``zenoh.Config.from_file``."""
    path.write_text(json.dumps(config, indent=2) + "\n")
    return path


def test_config_files_pass_through_to_router_and_peers(tmp_path: Path) -> None:
    ports = Ports()  # its MAVLink ports; the Zenoh endpoint comes from the files only
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    off = {"multicast": {"enabled": False}}
    router = _write_json5(tmp_path / "router.json5",
                          {"mode": "router", "listen": {"endpoints": [endpoint]}, "scouting": off})
    peer = _write_json5(tmp_path / "peer.json5",
                        {"mode": "peer", "connect": {"endpoints": [endpoint]},
                         "listen": {"endpoints": ["tcp/127.0.0.1:0"]}, "scouting": off})
    with Watch(zenoh.Config.from_file(str(peer))) as watch, programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", "--sim", f"udpout:127.0.0.1:{ports.sim}",
                   "--gcs", f"udpin:127.0.0.1:{ports.gcs}", "--zenoh-config", str(router))
        sim = start("vehicle-sim", "vehicle_sim", "--link", f"udpin:127.0.0.1:{ports.sim}",
                    "--zenoh-config", str(peer))
        state = watch.wait(topic_is("state"), 20.0)
        truth = watch.wait(topic_is("truth"), 20.0)
        assert state is not None, ap.stderr()
        assert truth is not None, sim.stderr()
    print(f"\nconfig files: state and truth received through router {endpoint}")
