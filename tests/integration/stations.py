"""The default warehouse map's stations, as the integration tests address them (one place, not a copy per
test file), and the task states a test waits for as an end."""

from __future__ import annotations

from shared.maps import OccupancyMap, default_map_path

MAP = OccupancyMap.load(default_map_path())
PICK = MAP.station_points("pickup")
PACK = MAP.station_points("packing")
CHG = MAP.station_points("charging")
TERMINAL = ("delivered", "late", "failed", "rejected")  # a task's record ends in one of these
