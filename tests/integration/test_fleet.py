"""The distributed fleet with real processes over a real router on loopback (issue 4).

Each test gets a free port and its own namespace; every process is torn down by the `fleet` fixture
(tests/integration/conftest.py) even when the test fails.
"""

from __future__ import annotations

import signal
import time

import pytest

from shared.maps import OccupancyMap, default_map_path
from shared.msgs_fleet import Assignment, SubmitTask, TaskMsg
from shared.wire import encode

pytestmark = pytest.mark.integration

MAP = OccupancyMap.load(default_map_path())
PICK = MAP.station_points("pickup")
PACK = MAP.station_points("packing")
CHG = MAP.station_points("charging")


def actual_of(report) -> float:
    return float(report.detail.rsplit("actual=", 1)[1])


def test_agent_drives_its_body_in_the_world_and_delivers_at_the_exact_time(fleet):
    """No coordinator: a scripted assignment; the agent's body goes pick-up -> delivery in sim2d."""
    fleet.start_router()
    fleet.start_world("10")
    fleet.start_agent("r1", CHG["C01"])
    t0 = fleet.wait_for(lambda: fleet.reports_of("state", "r1"), 10, "a state report")[-1].t
    task = TaskMsg("a", PICK["P00"], PACK["K0"], t0 + 40.0, 2.0, 2.0)
    fleet.session.put(fleet.keys.assignment, encode(Assignment(1, t0, {"r1": "a"}, {}, [task], [], [])))
    d = fleet.wait_for(lambda: fleet.reports_of("delivered", "r1", "a"), 15, "the delivery")[0]
    assert abs(actual_of(d) - task.delivery_time) <= 0.5, d.detail
    kinds = [r.kind for r in fleet.reports_of(robot="r1") if r.kind != "state"]
    assert kinds[:3] == ["started", "picked", "delivered"]
    picked = fleet.reports_of("picked", "r1", "a")[0]
    assert abs(picked.pose[0] - PICK["P00"][0]) < 0.3 and abs(picked.pose[1] - PICK["P00"][1]) < 0.3
    assert abs(d.pose[0] - PACK["K0"][0]) < 0.3 and abs(d.pose[1] - PACK["K0"][1]) < 0.3
    # after unloading it goes to rest at its charger
    fleet.wait_for(lambda: fleet.reports_of("resting", "r1"), 15, "resting at the charger")
