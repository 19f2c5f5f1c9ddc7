"""The pure world (no Zenoh): motion limits, walls, contacts, failures, closures, recording."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from shared.maps import OccupancyMap, Rect, default_map_path, merge_rects
from sim2d.errors import WorldError
from sim2d.world import RobotSpec, World


@pytest.fixture(scope="module")
def warehouse():
    return OccupancyMap.load(default_map_path())


def drive_to(w: World, rid: str, goal, speed=1.0, t_max=30.0):
    """A proportional controller toward goal (enough to test the world, not the follower)."""
    while w.time < t_max:
        x, y, _, _ = w.pose(rid)
        dx, dy = goal[0] - x, goal[1] - y
        d = math.hypot(dx, dy)
        if d < 0.02:
            w.set_velocity(rid, 0, 0)
            return True
        v = min(speed, 1.5 * d)
        w.set_velocity(rid, dx / d * v, dy / d * v)
        w.step()
    return False


def test_merge_rects_covers_exactly(warehouse):
    rects = merge_rects(warehouse.occupied)
    assert len(rects) < 40  # merged, not one shape per cell
    cover = np.zeros_like(warehouse.occupied, dtype=int)
    for c0, r0, c1, r1 in rects:
        cover[r0:r1, c0:c1] += 1
    assert (cover == warehouse.occupied.astype(int)).all()


def test_body_reaches_commanded_point_within_limits(warehouse):
    w = World(warehouse)
    w.add_robot(RobotSpec("a", 0.3, max_speed=1.0, max_accel=1.0), (2.0, 2.0))
    w.set_velocity("a", 5.0, 0.0)  # clipped to max speed, reached at the acceleration limit
    w.run_until(0.5)
    assert w.pose("a")[2] == pytest.approx(0.5, abs=0.03)
    w.run_until(2.0)
    assert w.pose("a")[2] == pytest.approx(1.0, abs=1e-3)
    assert drive_to(w, "a", (6.0, 3.0))
    x, y, _, _ = w.pose("a")
    assert math.hypot(x - 6.0, y - 3.0) < 0.03
    assert w.time == pytest.approx(w.steps * w.dt)


def test_wall_stops_a_robot(warehouse):
    w = World(warehouse)
    w.add_robot(RobotSpec("a", 0.3), (2.0, 2.0))
    w.set_velocity("a", 0.0, -1.0)  # the bottom wall's top face is y = 0.2
    w.run_until(5.0)
    x, y, vx, vy = w.pose("a")
    assert y == pytest.approx(0.5, abs=0.01)
    assert abs(vy) < 1e-3
    assert w.counts["robot-wall"] == 1 and w.contacts[0].kind == "robot-wall" and w.contacts[0].a == "a"


def test_world_is_closed_at_the_map_bounds():
    omap = OccupancyMap.from_ascii("\n".join(["." * 20] * 10), resolution=0.5)  # no walls at all
    w = World(omap)
    w.add_robot(RobotSpec("a", 0.3), (5.0, 2.5))
    w.set_velocity("a", 1.0, 0.0)
    w.run_until(10.0)
    assert w.pose("a")[0] == pytest.approx(10.0 - 0.3, abs=0.01)


def test_two_robots_driven_into_each_other_report_one_contact(warehouse):
    w = World(warehouse)
    w.add_robot(RobotSpec("a"), (2.0, 2.0))
    w.add_robot(RobotSpec("b"), (6.0, 2.0))
    w.set_velocity("a", 1.0, 0.0)
    w.set_velocity("b", -1.0, 0.0)
    w.run_until(4.0)
    assert w.counts["robot-robot"] == 1
    (c,) = w.drain_contacts()
    assert c.kind == "robot-robot" and {c.a, c.b} == {"a", "b"}
    assert c.x == pytest.approx(4.0, abs=0.05) and c.y == pytest.approx(2.0, abs=0.05)
    assert 1.5 < c.t < 2.5
    assert w.drain_contacts() == []
    xa, xb = w.pose("a")[0], w.pose("b")[0]
    assert xb - xa >= 0.6 - 0.01  # slop is small: no deep overlap


def test_failed_robot_is_a_static_obstacle(warehouse):
    w = World(warehouse)
    w.add_robot(RobotSpec("a"), (2.0, 2.0))
    w.add_robot(RobotSpec("b"), (4.0, 2.0))
    w.set_velocity("b", 1.0, 0.0)
    w.run_until(1.0)
    w.fail_robot("b")
    w.set_velocity("b", 1.0, 0.0)  # ignored
    w.run_until(2.0)
    bx = w.pose("b")[0]
    w.set_velocity("a", 1.0, 0.0)  # drive a into b: b must not move
    w.run_until(6.0)
    assert w.pose("b")[0] == pytest.approx(bx, abs=1e-6)
    assert w.pose("a")[0] == pytest.approx(bx - 0.6, abs=0.01)
    assert w.counts["robot-failed"] == 1 and w.counts["robot-robot"] == 0
    assert all(math.isfinite(v) for v in w.pose("a"))
    w.remove_robot("b")  # removing clears the way
    w.run_until(8.0)
    assert w.pose("a")[0] > bx
    with pytest.raises(WorldError):
        w.fail_robot("b")


def test_spawn_refused_inside_wall_or_duplicate(warehouse):
    w = World(warehouse)
    w.add_robot(RobotSpec("a"), (2.0, 2.0))
    with pytest.raises(WorldError, match="already exists"):
        w.add_robot(RobotSpec("a"), (3.0, 2.0))
    with pytest.raises(WorldError, match="overlaps"):
        w.add_robot(RobotSpec("b"), (10.0, 5.5))  # inside a shelf
    with pytest.raises(ValueError):
        RobotSpec("c", radius=-1)


def test_closed_road_blocks_a_path_and_opens_again(warehouse):
    w = World(warehouse)
    w.add_robot(RobotSpec("a"), (10.0, 7.0))
    cid = w.schedule_closure(Rect(14.0, 6.0, 15.0, 8.0), t_close=1.0, t_open=12.0)  # across the aisle
    assert w.map_version == 0 and w.closures == ()
    w.set_velocity("a", 1.0, 0.0)
    w.run_until(10.0)
    assert w.pose("a")[0] == pytest.approx(14.0 - 0.3, abs=0.02)  # stopped at the closure
    assert w.counts["robot-wall"] == 1
    ev = w.drain_map_events()
    assert [(e.version, e.closures) for e in ev] == [(1, (Rect(14.0, 6.0, 15.0, 8.0),))]
    assert w.map.version == 1 and w.map.blocked[w.map.cell_of((14.5, 7.0))]
    w.run_until(14.0)  # opened at 12 s
    assert w.map_version == 2 and w.closures == ()
    assert [e.version for e in w.drain_map_events()] == [2]
    assert w.pose("a")[0] > 15.0
    with pytest.raises(WorldError):
        w.open_road(cid)  # gone


def test_pose_recorder_writes_one_line_per_sample(warehouse):
    w = World(warehouse, dt=0.05)
    w.add_robot(RobotSpec("a"), (2.0, 2.0))
    buf = io.StringIO()
    w.record_to(buf, rate=10.0)
    w.set_velocity("a", 1.0, 0.0)
    w.run_until(2.0)
    lines = [json.loads(ln) for ln in buf.getvalue().splitlines()]
    assert [round(ln["t"], 2) for ln in lines] == [round(0.1 * i, 2) for i in range(21)]
    assert set(lines[-1]["poses"]) == {"a"} and len(lines[-1]["poses"]["a"]) == 4
    assert lines[-1]["poses"]["a"][0] > 2.5 and lines[-1]["failed"] == [] and lines[-1]["v"] == 0
