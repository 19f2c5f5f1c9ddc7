"""The path follower in the pure world: arrival, stopping, timing, and avoidance between robots."""

from __future__ import annotations

import math
import random

import pytest

from robot_agent.avoidance import Neighbour, WallField, orca
from robot_agent.follower import Follower, cruise_speed, travel_time
from shared.maps import OccupancyMap, default_map_path
from shared.paths import GridPaths
from sim2d.world import RobotSpec, World
from tests.harness import control_tick, drive_until_done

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
    for rid, (_s, g) in cases.items():
        x, y, _, _ = w.pose(rid)
        assert math.hypot(x - g[0], y - g[1]) < 0.1


def test_without_avoidance_the_same_crossing_collides(warehouse, planner, walls):
    """The avoidance test above can fail: with avoidance off the head-on pair does collide."""
    w = World(warehouse, dt=0.1, substeps=5)
    fs = {"a": make(w, planner, walls, "a", (10.0, 7.0), (30.0, 7.0), avoid=False, lane_offset=0.0, safety=False),
          "b": make(w, planner, walls, "b", (30.0, 7.0), (10.0, 7.0), avoid=False, lane_offset=0.0, safety=False)}
    drive_until_done(w, fs, 40.0)
    assert w.counts["robot-robot"] >= 1


# --- the safety layer, corridor centring and detours --------------------------------------------------

from robot_agent.avoidance import brake_speed, safety_filter  # noqa: E402
from robot_agent.follower import centre_path  # noqa: E402


def test_safety_filter_alone_keeps_a_head_on_pair_apart(warehouse, planner, walls):
    """No ORCA, no lanes: the same head-on pair that collides above stops short of each other."""
    w = World(warehouse, dt=0.1, substeps=5)
    fs = {"a": make(w, planner, walls, "a", (10.0, 7.0), (30.0, 7.0), avoid=False, lane_offset=0.0),
          "b": make(w, planner, walls, "b", (30.0, 7.0), (10.0, 7.0), avoid=False, lane_offset=0.0)}
    drive_until_done(w, fs, 40.0)
    assert w.counts["robot-robot"] == 0, w.contacts
    (ax, ay, _, _), (bx, by, _, _) = w.pose("a"), w.pose("b")
    assert math.hypot(ax - bx, ay - by) > 2 * R  # they stand apart, facing each other


def test_safety_filter_reaches_a_safe_velocity_within_one_period():
    """Drifting toward a wall while the command turns away: the velocity reached after one period (at most
    max_accel * dt from the current one) must not approach the wall faster than allowed."""

    class OneWall:  # a wall along y = 6.0, below the robot
        def near(self, x, y, reach):
            return [(y - 6.0, 0.0, -1.0)] if y - 6.0 <= reach else []

    def reached(pos, vel, cmd):
        c = safety_filter(pos, vel, R, cmd, 1.0, 1.0, (), OneWall(), dt=0.1)
        dvx, dvy = c[0] - vel[0], c[1] - vel[1]
        k = min(1.0, 0.1 / max(math.hypot(dvx, dvy), 1e-12))
        return vel[1] + dvy * k  # y velocity after one period

    cmd = (-0.186, -0.151)  # satisfies the wall limit itself, but the body would get there along -x
    pos, vel = (9.3, 6.45), (0.654, -0.40)
    allowed = brake_speed(pos[1] - 6.0 - R - 0.05, 0.75, 0.1)
    assert -(vel[1] + (cmd[1] - vel[1]) * 0.1 / math.hypot(cmd[0] - vel[0], cmd[1] - vel[1])) > allowed
    assert -reached(pos, vel, cmd) <= allowed + 1e-6
    # too fast to fix in one period: the hardest braking toward safety (the full max_accel * dt)
    pos, vel = (9.3, 6.375), (0.654, -0.26)
    assert -reached(pos, vel, cmd) <= 0.26 - 0.1 + 1e-6
    # and the same command is left alone far from the wall
    assert safety_filter((9.3, 9.0), vel, R, cmd, 1.0, 1.0, (), OneWall(), dt=0.1) == cmd


@pytest.mark.parametrize("filtered", [True, False])
def test_random_commands_through_the_filter_never_touch(warehouse, walls, filtered):
    """Six robots in one aisle and its cross-aisle corner driven by random commands for 60 s: through the
    safety filter no robot touches another or a wall; without it they do (so the test can fail)."""
    rng = random.Random(7)
    w = World(warehouse, dt=0.1, substeps=5)
    starts = [(17.0, 6.6), (18.5, 7.4), (20.5, 6.0), (20.5, 8.5), (22.5, 7.0), (24.0, 6.6)]
    for i, p in enumerate(starts):
        w.add_robot(RobotSpec(f"r{i}", R, 1.0, 1.0), p)
    cmds = {rid: (0.0, 0.0) for rid in w.robots}
    for tick in range(600):
        poses = w.poses()
        for rid, (x, y, vx, vy) in poses.items():
            if tick % 10 == 0:  # a new random wish every second, toward the robots around
                ang = rng.uniform(-math.pi, math.pi)
                cmds[rid] = (math.cos(ang), math.sin(ang))
            c = cmds[rid]
            if filtered:
                nbrs = [Neighbour(ox, oy, ovx, ovy, R, oid) for oid, (ox, oy, ovx, ovy) in poses.items() if oid != rid]
                c = safety_filter((x, y), (vx, vy), R, c, 1.0, 1.0, nbrs, walls, dt=0.1)
            w.set_velocity(rid, *c)
        w.step()
    total = w.counts["robot-robot"] + w.counts["robot-wall"]
    if filtered:
        assert total == 0, w.contacts[:5]
    else:
        assert total > 0


def test_centre_path_moves_an_aisle_path_to_the_middle_and_keeps_the_ends(warehouse, walls):
    path = [(10.0, 6.5), (31.0, 6.5)]  # along the station line of the aisle 6..8, 0.5 m from the shelf
    c = centre_path(path, walls)
    assert c[0] == (10.0, 6.5) and c[-1] == (31.0, 6.5)
    mids = [p for p in c if 12.0 < p[0] < 18.0 or 23.0 < p[0] < 30.0]
    assert all(abs(p[1] - 7.0) < 0.05 for p in mids), c
    assert len(c) < 20  # few long segments, not one per sample


def test_detour_passes_a_standing_robot_on_the_open_side(warehouse, planner, walls):
    """A robot stands at P51 (14, 19), 1 m above a shelf top; the planned path runs right through it.
    The follower goes around on the open side (above), not into the 0.7 m gap by the shelf."""
    w = World(warehouse, dt=0.1, substeps=5)
    w.add_robot(RobotSpec("parked", R, 1.0, 1.0), (14.0, 19.0))
    f = make(w, planner, walls, "a", (10.0, 19.0), (18.0, 19.0))
    ys = []
    t_end = 30.0
    while w.time < t_end and not f.done:
        control_tick(w, {"a": f})
        x, y, _, _ = w.pose("a")
        if 13.0 < x < 15.0:
            ys.append(y)
    assert f.done and f.arrived_at < travel_time(8.0, 1.0, 1.0) + 4.0
    assert w.counts["robot-robot"] == 0 and w.counts["robot-wall"] == 0
    assert min(ys) > 19.0


def test_three_robots_pass_a_robot_parked_in_an_aisle_without_gridlock(warehouse, planner, walls):
    """The layout of the gridlock seen in the benchmark: a robot waits at P21 (14, 9.5) in the aisle
    9..11, two robots drive through it one way and one the other way: all arrive, nobody touches anybody.
    A regression check only (the follower before the safety filter passes this layout too; the 20-robot
    stream in tests/bench/bench_world.py is what showed the gridlock)."""
    w = World(warehouse, dt=0.1, substeps=5)
    w.add_robot(RobotSpec("parked", R, 1.0, 1.0), (14.0, 9.5))
    cases = {"a": ((9.0, 10.0), (19.0, 10.0)), "b": ((7.0, 10.0), (18.0, 9.5)),
             "c": ((19.0, 10.2), (9.0, 10.0))}
    fs = {rid: make(w, planner, walls, rid, s, g) for rid, (s, g) in cases.items()}
    assert drive_until_done(w, fs, 60.0), {r: (f.done, w.pose(r)) for r, f in fs.items()}
    assert w.counts == {"robot-robot": 0, "robot-wall": 0, "robot-failed": 0}, w.contacts
