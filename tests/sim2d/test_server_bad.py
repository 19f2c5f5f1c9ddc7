"""The world's request handling refuses, counts and survives what it cannot use (issue 11 fuzzing), without Zenoh."""

from __future__ import annotations

import math

import pytest

from shared.maps import OccupancyMap, default_map_path
from shared.msgs_world import SpawnRobot, VelocityCmd, WorldClock, WorldHold
from sim2d.server import Service
from sim2d.world import World


def service():
    return Service(World(OccupancyMap.load(default_map_path())), 10.0)


def test_a_request_the_physics_refuses_is_a_refusal_not_a_crash(monkeypatch):
    svc = service()

    def boom(*a, **k):
        raise RuntimeError("chipmunk says no")

    monkeypatch.setattr(svc.world, "add_robot", boom)
    rep = svc.control(SpawnRobot("r9", 2.0, 2.0))
    assert not rep.ok and "RuntimeError" in rep.reason and "chipmunk says no" in rep.reason


def test_commands_for_no_body_or_another_robot_are_counted_per_key():
    svc = service()
    svc.command("ghost", VelocityCmd("ghost", 1.0, 0.0), "k/world/cmd/ghost")
    svc.command("r1", VelocityCmd("r2", 1.0, 0.0), "k/world/cmd/r1")
    st = svc.status()
    assert st.bad_messages == {"k/world/cmd/ghost": 1, "k/world/cmd/r1": 1} and st.refused_cmds == {"r1": 1}


@pytest.mark.parametrize("make", [
    lambda: VelocityCmd("r1", math.nan, 0.0),
    lambda: WorldClock(math.inf, 1.0),
    lambda: WorldClock(1.0, -1.0),
    lambda: WorldHold("x", math.nan),
    lambda: WorldHold("x", 1.0, -5.0),
    lambda: SpawnRobot("r1", 1.0, 1.0, radius=-0.3),
    lambda: SpawnRobot("r1", math.nan, 1.0),
])
def test_world_messages_refuse_nonfinite_and_negative_values(make):
    with pytest.raises(ValueError):
        make()


def test_a_release_hold_is_still_valid():
    assert WorldHold("x", math.inf).until == math.inf
