"""Early robots wait beside their delivery station, not on it (robot_agent.waiting + the executor)."""

from __future__ import annotations

import math

import pytest

from robot_agent.executor import Executor, default_follower_factory
from robot_agent.waiting import waiting_spot
from shared.maps import OccupancyMap, default_map_path
from shared.model import Task
from shared.paths import GridPaths, oracle_for
from sim2d.world import RobotSpec, World
from tests.harness import neighbours_of


@pytest.fixture(scope="module")
def warehouse():
    return OccupancyMap.load(default_map_path())


def stations(omap):
    return [p for kind in omap.stations.values() for p in kind.values()]


def test_spot_is_a_free_visible_cell_beside_the_station_away_from_other_stations(warehouse):
    for radius in (0.3, 0.4):
        paths = oracle_for(warehouse, radius)
        assert isinstance(paths, GridPaths)  # on a map: the grid planner, which has segment_free
        for name, st in warehouse.station_points("packing").items():
            others = [p for p in stations(warehouse) if p != st]
            spot = waiting_spot(paths, st, avoid=others)
            assert spot is not None, name
            d = math.hypot(spot[0] - st[0], spot[1] - st[1])
            assert 0.8 <= d <= 1.2 and warehouse.is_free(spot, radius) and paths.segment_free(st, spot)
            assert all(math.hypot(spot[0] - p[0], spot[1] - p[1]) >= 0.7 for p in others)


def test_spot_keeps_clear_of_other_robots_and_hugs_an_obstacle():
    omap = OccupancyMap.from_ascii("\n".join(["#" * 30] + ["#" + "." * 28 + "#"] * 8 + ["#" * 30]),
                                   resolution=0.25)  # a 7 m x 2 m corridor (walls 0.25 m)
    paths = oracle_for(omap, 0.3)
    st = (3.5, 1.25)  # on the corridor centre line
    spot = waiting_spot(paths, st)
    # off the centre line, towards a wall
    assert spot is not None and abs(spot[1] - 1.25) > 0.3
    blocker = waiting_spot(paths, st, avoid=[spot])
    assert blocker is not None and math.hypot(blocker[0] - spot[0], blocker[1] - spot[1]) >= 0.7


def test_no_map_no_spot():
    assert waiting_spot(oracle_for(None, 0.3), (1.0, 1.0)) is None


def drive(world, robots, t_end):
    """The agent loop on the pure world: executor -> velocity, every 0.1 s; returns every event."""
    events = []
    while world.time < t_end:
        poses = world.poses()
        for rid, ex in robots.items():
            x, y, vx, vy = poses[rid]
            v = ex.step((x, y), (vx, vy), neighbours_of(world, rid, poses), world.time)
            world.set_velocity(rid, *v)
            events += [(rid, e) for e in ex.drain()]
        world.step(2)
    return events


@pytest.mark.parametrize("hold_early", [True, False])  # False: the old behaviour, the control that shows the bug
def test_robot_early_at_a_station_does_not_block_one_due_there_earlier(warehouse, hold_early):
    k1 = warehouse.station_points("packing")["K1"]  # (15, 1.2)
    world = World(warehouse, dt=0.05)
    robots = {}
    starts = {"early": (13.0, 3.0), "due": (32.0, 2.5)}
    for rid, pose in starts.items():
        world.add_robot(RobotSpec(rid, 0.3, 1.0, 1.0), pose)
        robots[rid] = Executor(rid, oracle_for(warehouse, 0.3), pose,
                               default_follower_factory(1.0, 1.0, 0.3, warehouse, dt=0.1), pose=pose,
                               speed=1.0, accel=1.0, hold_early=hold_early, stations=stations(warehouse))
    # "early" is next to the station with the later delivery; "due" comes from 17 m away, 10 s before it
    robots["early"].apply(1, [Task("late_one", (14.0, 4.0), k1, 50.0, 1.0, 1.0)])
    robots["due"].apply(1, [Task("due_one", (31.0, 4.0), k1, 40.0, 1.0, 2.0)])
    events = drive(world, robots, 58.0)
    holding = [rid for rid, e in events if e.kind == "picked"]
    assert sorted(holding) == ["due", "early"]
    got = {e.task: e.data["actual"] for _, e in events if e.kind == "delivered"}
    if not hold_early:  # "early" waits on the station itself: "due" cannot reach it in time
        assert "due_one" not in got or abs(got["due_one"] - 40.0) > 0.5, got
        return
    assert got == {"due_one": pytest.approx(40.0, abs=0.5), "late_one": pytest.approx(50.0, abs=0.5)}
    assert not [e for _, e in events if e.kind == "failed"]
    assert world.counts["robot-robot"] == 0
