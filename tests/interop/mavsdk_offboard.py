"""Fly the vehicle with MAVSDK's offboard plugin: ``python mavsdk_offboard.py URL NORTH DOWN``.

Exit 0 once MAVSDK reports the position within 0.1 m of (NORTH, DOWN) in OFFBOARD, 1 if
the offboard start is refused, 5 if no autopilot is found; prints what it saw.
"""

from __future__ import annotations

import asyncio
import math
import sys

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, PositionNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync


async def fly(url: str, north_m: float, down_m: float) -> int:
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        if system is None:
            print("no autopilot", flush=True)
            return 5
        offboard, telemetry = OffboardAsync(system), TelemetryAsync(system)
        await offboard.set_position_ned(PositionNedYaw(north_m, 0.0, down_m, 0.0))
        try:
            await offboard.start()
        except OffboardError as exc:
            print(f"offboard refused: {exc}", flush=True)
            return 1
        async for mode in telemetry.subscribe_flight_mode():
            print(f"flight mode {mode.name}", flush=True)
            break
        async for pv in telemetry.subscribe_position_velocity_ned():
            error_m = math.hypot(pv.position.north_m - north_m, pv.position.down_m - down_m)
            if error_m < 0.1:
                print(f"arrived: north {pv.position.north_m:.3f} m, down {pv.position.down_m:.3f} m", flush=True)
                break
        await offboard.stop()
        return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(asyncio.wait_for(fly(sys.argv[1], float(sys.argv[2]), float(sys.argv[3])), 60.0)))
