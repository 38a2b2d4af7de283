"""Default endpoints of vehicle instance ``i``, so several vehicles run side by side.

Following PX4 SITL's habits:

==========================  =====================================  ===========================
link                        default for instance i                 who opens it
==========================  =====================================  ===========================
simulator link              ``udpin:127.0.0.1:4560+i``             vehicle-sim binds; autopilot
                                                                   sends to it (``udpout:``)
ground-station server       ``udpin:127.0.0.1:18570+i``            autopilot binds; ``gcs``
                                                                   sends to it (``udpout:``)
QGroundControl / MAVProxy   ``udpout:127.0.0.1:14550``             autopilot sends; the GCS
                                                                   listens (shared by all i)
offboard API (MAVSDK)       ``udpout:127.0.0.1:14540+i``           autopilot sends; MAVSDK
                                                                   listens (``udp://:14540``)
Zenoh                       ``tcp/127.0.0.1:7447+i``               autopilot listens; others
                                                                   connect
==========================  =====================================  ===========================

The MAVLink system id of instance i is ``1 + i``.
"""

from __future__ import annotations

__all__ = ["gcs_client", "gcs_server", "offboard_api", "qgc", "sim_autopilot_side", "sim_vehicle_side",
           "system_id"]

SIM_BASE_PORT = 4560
GCS_SERVER_BASE_PORT = 18570
QGC_PORT = 14550
OFFBOARD_BASE_PORT = 14540


def system_id(instance: int) -> int:
    return 1 + instance


def sim_vehicle_side(instance: int) -> str:
    return f"udpin:127.0.0.1:{SIM_BASE_PORT + instance}"


def sim_autopilot_side(instance: int) -> str:
    return f"udpout:127.0.0.1:{SIM_BASE_PORT + instance}"


def gcs_server(instance: int) -> str:
    return f"udpin:127.0.0.1:{GCS_SERVER_BASE_PORT + instance}"


def gcs_client(instance: int) -> str:
    return f"udpout:127.0.0.1:{GCS_SERVER_BASE_PORT + instance}"


def qgc(instance: int) -> str:
    del instance  # every instance reports to the one ground station on 14550
    return f"udpout:127.0.0.1:{QGC_PORT}"


def offboard_api(instance: int) -> str:
    return f"udpout:127.0.0.1:{OFFBOARD_BASE_PORT + instance}"
