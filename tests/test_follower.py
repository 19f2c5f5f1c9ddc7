"""The path follower in the pure world: arrival, stopping, timing, and avoidance between robots."""

from __future__ import annotations

import math

import pytest

from robot_agent.avoidance import Neighbour, WallField, orca
from robot_agent.follower import Follower, cruise_speed, travel_time
from shared.maps import OccupancyMap, default_map_path
from shared.paths import GridPaths
from sim2d.harness import drive_until_done
from sim2d.world import RobotSpec, World

R = 0.3


@pytest.fixture(scope="module")
def warehouse():
    return OccupancyMap.load(default_map_path())


@pytest.fixture(scope="module")
def planner(warehouse):
    return GridPaths(warehouse, R + 0.2)


@pytest.fixture(scope="module")
def walls(warehouse):
    return WallField(warehouse)


def make(world, planner, walls, rid, start, goal, **kw):
    world.add_robot(RobotSpec(rid, R, 1.0, 1.0), start)
    path = planner.path(start, goal)
    assert path is not None
    return Follower(path, 1.0, 1.0, R, 0.1, dt=world.dt, walls=walls, **kw)


def test_reaches_goal_across_the_warehouse_and_stops(warehouse, planner, walls):
    w = World(warehouse, dt=0.1, substeps=5)
    f = make(w, planner, walls, "a", (1.2, 3.0), (31.0, 15.5))  # charger -> pick-up in the top aisle
    assert drive_until_done(w, {"a": f}, 120.0)
    x, y, vx, vy = w.pose("a")
    assert math.hypot(x - 31.0, y - 15.5) < 0.1
    assert math.hypot(vx, vy) < 0.1
    assert w.counts == {"robot-robot": 0, "robot-wall": 0, "robot-failed": 0}
    assert f.arrived_at < travel_time(f.length, 1.0, 1.0) * 1.3 + 2.0
    w.run_until(w.time + 3.0)  # stays stopped
    for _ in range(20):
        w.set_velocity("a", *f.command(w.pose("a")[:2], w.pose("a")[2:], (), w.time))
        w.step()
    assert math.hypot(w.pose("a")[0] - 31.0, w.pose("a")[1] - 15.5) < 0.1


def test_cruise_speed_arrives_before_the_deadline():
    L, a = 20.0, 1.0
    v = cruise_speed(L, now=0.0, deadline=40.0, max_speed=1.0, max_accel=a, margin=5.0)
    assert 0.5 < v < 1.0
    assert travel_time(L, v, a) == pytest.approx(35.0, abs=1e-6)
    assert cruise_speed(L, 0.0, 10.0, 1.0, a) == 1.0  # cannot be met: as fast as allowed
    assert cruise_speed(L, 0.0, None, 1.0, a) == 1.0
    assert cruise_speed(0.0, 0.0, 10.0, 1.0, a) == 0.0
    assert cruise_speed(1.0, 0.0, 1000.0, 1.0, a, min_speed=0.2) == 0.2


def test_timed_arrival_waits_and_is_before_deadline(warehouse, planner, walls):
    w = World(warehouse, dt=0.1, substeps=5)
    f = make(w, planner, walls, "a", (10.0, 4.0), (30.0, 1.2))
    deadline = 45.0
    f.arrive_by(deadline, margin=3.0)
    assert drive_until_done(w, {"a": f}, 60.0)
    assert deadline - 6.0 < f.arrived_at < deadline  # used the time: not at full speed, not late


def test_orca_is_the_preferred_velocity_when_alone_and_yields_head_on():
    assert orca((0, 0), (1, 0), R, (1.0, 0.0), 1.0, []) == (1.0, 0.0)
    v = orca((0, 0), (1, 0), R, (1.0, 0.0), 1.0, [Neighbour(2.0, 0.0, -1.0, 0.0, R)])
    assert v[1] < -0.05  # passes on the right (negative y when heading +x)
    still = orca((0, 0), (1, 0), R, (1.0, 0.0), 1.0, [Neighbour(1.0, 0.0, 0.0, 0.0, R)])
    assert math.hypot(*still) < 1.0 and abs(still[1]) > 0.05  # around a parked robot, not through it


@pytest.mark.parametrize("layout", ["head-on in an aisle", "crossing at the cross aisle", "four ways"])
def test_followers_crossing_aisles_arrive_without_contact(warehouse, planner, walls, layout):
    cases = {
        "head-on in an aisle": {"a": ((10.0, 7.0), (30.0, 7.0)), "b": ((30.0, 7.2), (10.0, 7.0))},
        "crossing at the cross aisle": {"a": ((15.5, 10.0), (26.0, 10.0)), "b": ((20.5, 4.5), (20.5, 16.0))},
        "four ways": {"a": ((14.0, 13.0), (27.0, 13.0)), "b": ((27.0, 13.0), (14.0, 13.0)),
                      "c": ((20.5, 7.0), (20.5, 19.0)), "d": ((20.5, 19.0), (20.5, 7.0))},
    }[layout]
    w = World(warehouse, dt=0.1, substeps=5)
    fs = {rid: make(w, planner, walls, rid, s, g) for rid, (s, g) in cases.items()}
    assert drive_until_done(w, fs, 90.0), {r: (f.done, w.pose(r)) for r, f in fs.items()}
    assert w.counts["robot-robot"] == 0, w.contacts
    for rid, (s, g) in cases.items():
        x, y, _, _ = w.pose(rid)
        assert math.hypot(x - g[0], y - g[1]) < 0.1


def test_without_avoidance_the_same_crossing_collides(warehouse, planner, walls):
    """The avoidance test above can fail: with avoidance off the head-on pair does collide."""
    w = World(warehouse, dt=0.1, substeps=5)
    fs = {"a": make(w, planner, walls, "a", (10.0, 7.0), (30.0, 7.0), avoid=False, lane_offset=0.0, safety=False),
          "b": make(w, planner, walls, "b", (30.0, 7.0), (10.0, 7.0), avoid=False, lane_offset=0.0, safety=False)}
    drive_until_done(w, fs, 40.0)
    assert w.counts["robot-robot"] >= 1
