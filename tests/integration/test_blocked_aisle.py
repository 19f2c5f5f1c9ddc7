"""Issue 11, failed bodies (the gaps): a body that closes an AISLE, not a station. On a map of three rooms
(walls at x = 10 m with one 1 m aisle, at x = 20 m with two), robots r1 and r3 rest in an aisle each and are
killed there: a task whose only way runs through r1's aisle is rejected at submission with a reason naming
r1's body; a task whose way runs through r3's aisle but has the other one is accepted, routed around r3
and delivered (the world's pose record shows the robot in the free aisle, never in r3's).
Real processes (router, world, coordinator, agents) on that map."""

from __future__ import annotations

import json
import math
import signal

import numpy as np
import pytest

from shared.maps import OccupancyMap
from shared.msgs_fleet import SubmitTask
from tests.integration.stations import TERMINAL

pytestmark = pytest.mark.integration
RES = 0.1
STATIONS = {"pickup": {"P0": (4.0, 5.0), "P1": (15.0, 8.0)}, "packing": {"K0": (15.0, 5.0), "K1": (25.0, 5.0)},
            "charging": {"C0": (15.0, 2.0)}}
AISLE_1 = (10.0, 5.0)  # the only way between room 1 and room 2
AISLE_2A, AISLE_2B = (20.0, 3.0), (20.0, 7.0)  # two ways between room 2 and room 3


def rooms_map(path) -> str:
    grid = np.zeros((int(10 / RES), int(30 / RES)), dtype=bool)  # rows: y, columns: x
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = True
    for x, aisles in ((10.0, [AISLE_1]), (20.0, [AISLE_2A, AISLE_2B])):
        c = int(round(x / RES))
        grid[:, c - 2:c + 2] = True  # a 0.4 m wall
        for _, y in aisles:
            grid[int(round((y - 0.5) / RES)):int(round((y + 0.5) / RES)), c - 2:c + 2] = False  # 1 m wide
    OccupancyMap(grid, RES, stations=STATIONS).save(path)
    return str(path)


def test_a_body_closing_the_only_aisle_rejects_tasks_across_it_naming_it_and_one_with_a_way_around_is_done(
        fleet, tmp_path):
    omap = rooms_map(tmp_path / "rooms.yaml")
    record = tmp_path / "poses.jsonl"
    fleet.start_router()
    fleet.start_world("10", "--map", omap, "--record", str(record))
    fleet.start_coordinator("--map", omap, "--overdue-grace", "2")
    for rid, (x, y) in (("r1", AISLE_1), ("r3", AISLE_2A)):  # resting in an aisle: their charger is there
        fleet.start_agent(rid, (x, y), "--map", omap, charger=f"{x},{y}", mode="rest", journal="none")
    fleet.start_agent("r2", STATIONS["charging"]["C0"], "--map", omap, journal="none")
    fleet.wait_for(lambda: (st := fleet.status()) is not None and all(
        (r := st.robots.get(rid)) is not None and r.live and r.speed for rid in ("r1", "r2", "r3")), 60,
        "agents up")
    for rid in ("r1", "r3"):
        c = fleet.by_name[f"agent-{rid}"]
        c.signal(signal.SIGKILL)
        c.proc.wait(5)
    fleet.wait_for(lambda: (s := fleet.status()) and all(s.robots[r].mode == "failed" for r in ("r1", "r3")), 30,
                   "r1 and r3 declared failed")
    fleet.wait_for(lambda: len(fleet.world_status().closures) == 2, 20, "both bodies in the planning map")
    # Across r1's aisle: no way around. The stations themselves are free: the reason names the body.
    rep = fleet.wait_for(lambda: (r := fleet.submit(SubmitTask(STATIONS["pickup"]["P0"], STATIONS["packing"]["K0"],
                                                               120.0, True, 1.0, 1.0, [], "across"))) and r, 30,
                         "an answer for the task across r1's aisle")
    assert not rep.accepted and rep.code == "unreachable", rep
    assert "closed by failed robot r1's body" in rep.reason, rep.reason
    assert "pickup station P0" in rep.reason and "packing station K0" in rep.reason, rep.reason
    # Across r3's aisle: the other aisle is free, so it is planned round r3 and delivered.
    ok = fleet.submit(SubmitTask(STATIONS["pickup"]["P1"], STATIONS["packing"]["K1"], 120.0, True, 1.0, 1.0, [],
                                 "around"))
    assert ok.accepted and ok.robot == "r2", ok
    done = fleet.wait_for(lambda: (s := fleet.status()) and s.tasks["around"].state in TERMINAL and s, 120,
                          "the task round r3")
    assert done.tasks["around"].state == "delivered", done.tasks["around"]
    fleet.by_name["world"].stop()
    seen = [tuple(d["poses"]["r2"][:2]) for d in map(json.loads, record.read_text().splitlines())
            if "r2" in d["poses"]]

    def near(p, q, r):
        return math.hypot(p[0] - q[0], p[1] - q[1]) < r

    assert any(near(p, AISLE_2B, 0.6) for p in seen), "r2 never went through the free aisle"
    assert not any(near(p, AISLE_2A, 0.7) for p in seen), "r2 drove into r3's aisle"
