"""Upload and fly a mission with MAVSDK's mission plugin: ``python mavsdk_mission.py URL LAT LON ALT X1 Y1 X2 Y2 ...``.

LAT LON ALT is the autopilot's home; each X Y a planar waypoint (north, up) in m, sent as
MAVSDK sends waypoints (latitude, longitude, altitude above home). Exit 0 once MAVSDK
reports the mission finished and the downloaded mission matches; 1 on a refusal, 5 if no
autopilot is found; prints what it saw.
"""

from __future__ import annotations

import asyncio
import math
import sys

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionError, MissionItem, MissionPlan

EARTH_RADIUS_M = 6_378_137.0


async def fly(url: str, home: tuple[float, float, float], points_m: list[tuple[float, float]]) -> int:
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        if system is None:
            print("no autopilot", flush=True)
            return 5
        mission = MissionAsync(system)
        items = [MissionItem(latitude_deg=home[0] + math.degrees(x / EARTH_RADIUS_M), longitude_deg=home[1],
                             relative_altitude_m=y, acceptance_radius_m=0.2, loiter_time_s=0.0)
                 for x, y in points_m]
        try:
            await mission.upload_mission(MissionPlan(items))
            print(f"uploaded {len(items)} items", flush=True)
            downloaded = await mission.download_mission()
            same = len(downloaded.mission_items) == len(items) and all(
                abs(a.latitude_deg - b.latitude_deg) < 2e-7
                and abs(a.relative_altitude_m - b.relative_altitude_m) < 1e-3
                for a, b in zip(downloaded.mission_items, items, strict=True))
            print(f"downloaded {len(downloaded.mission_items)} items, same: {same}", flush=True)
            await mission.start_mission()
            print("started", flush=True)
        except MissionError as exc:
            print(f"mission refused: {exc}", flush=True)
            return 1
        async for progress in mission.subscribe_mission_progress():
            print(f"progress {progress.current}/{progress.total}", flush=True)
            if progress.current == progress.total and await mission.is_mission_finished():
                print("mission finished", flush=True)
                break
        return 0 if same else 1


if __name__ == "__main__":
    args = [float(a) for a in sys.argv[2:]]
    pairs = list(zip(args[3::2], args[4::2], strict=True))
    sys.exit(asyncio.run(asyncio.wait_for(fly(sys.argv[1], (args[0], args[1], args[2]), pairs), 90.0)))
