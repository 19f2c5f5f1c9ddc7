"""The pure driving loop shared by the tests and the benchmark, and the benchmark's entry point."""

from __future__ import annotations

import contextlib
import io

import pytest

from robot_agent.follower import Follower
from shared.maps import OccupancyMap, default_map_path
from sim2d.world import RobotSpec, World
from tests.bench import bench_world
from tests.harness import control_tick, neighbours_of


@pytest.fixture(scope="module")
def warehouse():
    return OccupancyMap.load(default_map_path())


def test_neighbours_are_the_others_within_range(warehouse):
    w = World(warehouse, dt=0.1, substeps=5)
    for rid, p in {"a": (10.0, 3.0), "b": (12.0, 3.0), "c": (20.0, 3.0)}.items():
        w.add_robot(RobotSpec(rid, 0.3 if rid != "b" else 0.4), p)
    nb = neighbours_of(w, "a", w.poses(), sense=4.0)
    assert [(n.id, n.x, n.radius) for n in nb] == [("b", 12.0, 0.4)]


def test_control_tick_commands_followers_and_leaves_failed_robots_alone(warehouse):
    w = World(warehouse, dt=0.1, substeps=5)
    w.add_robot(RobotSpec("a"), (10.0, 3.0))
    w.add_robot(RobotSpec("f"), (10.0, 2.0))
    fa = Follower([(10.0, 3.0), (14.0, 3.0)], 1.0, 1.0, 0.3)
    ff = Follower([(10.0, 2.0), (14.0, 2.0)], 1.0, 1.0, 0.3)
    w.fail_robot("f")
    for _ in range(20):
        control_tick(w, {"a": fa, "f": ff})
    assert w.pose("a")[0] > 10.5
    assert w.pose("f")[:2] == (10.0, 2.0)
    assert w.time == pytest.approx(2.0)


def test_bench_world_main_prints_a_section_with_a_total_row():
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = bench_world.main(["--quick", "--no-speed", "--seeds", "1,2"])
    out = buf.getvalue()
    assert out.startswith("## sim2d")
    assert "| 1 |" in out and "| 2 |" in out and "| **all 2** |" in out
    total = next(line for line in out.splitlines() if line.startswith("| **all 2** |")).split("|")
    assert int(total[6]) == 0, out  # robot-robot contacts over both seeds
    # Whether the targets are met depends on the machine's load (the speed target): not checked here, but
    # the exit code must say what the section says.
    verdict = next(line for line in out.splitlines() if line.startswith("Targets ("))
    assert ("): met;" in verdict) == (rc == 0) and rc in (0, 1), (rc, verdict)
