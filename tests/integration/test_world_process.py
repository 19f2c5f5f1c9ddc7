"""The world process over a real router on loopback, driven by two follower processes crossing aisles."""

from __future__ import annotations

import queue
import signal
import sys
import time
import uuid

import pytest
import zenoh

from deploy.process import Child, free_port, python_module
from shared.bus.session import client_config
from shared.keys import Keys
from shared.msgs_world import CloseRoad, ControlReply, FailRobot, MapChange, SpawnRobot, StatusRequest, WorldStatus
from shared.wire import decode, encode

pytestmark = pytest.mark.integration

# A router: a plain Python zenoh session in router mode (no zenohd binary), stopped by SIGTERM.
ROUTER = """
import json, signal, sys, threading, zenoh
c = zenoh.Config()
c.insert_json5("mode", json.dumps("router"))
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
s = zenoh.open(c)
try:
    print("READY router", flush=True)
    while not stop.wait(0.2):
        pass
finally:
    s.close()
"""


def query_status(endpoint: str, ns: str):
    with zenoh.open(client_config(endpoint)) as s:
        for r in s.get(Keys(ns).world_status, payload=encode(StatusRequest()), timeout=5.0):
            if r.ok:
                return decode(r.ok.payload.to_bytes(), WorldStatus)
    return None


@pytest.fixture
def fleet():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    ns = f"t{uuid.uuid4().hex[:8]}"
    children: list[Child] = []
    try:
        router = Child("router", [sys.executable, "-c", ROUTER, endpoint])
        children.append(router)
        router.wait_ready(15)
        world = Child("world", python_module("sim2d.server", "--connect", endpoint, "--ns", ns, "--speed", "3",
                                             "--rate", "20"))
        children.append(world)
        world.wait_ready(20)
        yield endpoint, ns, children
    finally:
        codes = {c.name: c.stop(grace=5.0) for c in reversed(children)}
        for c in children:
            assert not c.alive(), f"{c.name} still running"
        # the world must stop cleanly on SIGTERM (0), not be killed
        if "world" in codes:
            assert codes["world"] == 0, f"world exit code {codes['world']}: {children[1].lines[-10:]}"


def test_two_followers_cross_aisles_without_contact(fleet):
    endpoint, ns, children = fleet
    t0 = time.monotonic()
    # r1 drives east along the aisle y = 7 (between shelf rows 5-6 and 8-9); r2 drives north up the
    # cross aisle x = 20.5 and crosses r1's aisle; both reach the crossing at about the same time.
    drives = {
        "r1": ("15.5,7.0", "30.0,7.0"),
        "r2": ("20.5,2.0", "20.5,12.5"),
    }
    for rid, (start, goal) in drives.items():
        d = Child(f"drive-{rid}", python_module("deploy.drive_demo", "--connect", endpoint, "--ns", ns, "--id", rid,
                                                "--start", start, "--goal", goal, "--timeout", "25"))
        children.append(d)
    drivers = children[2:]
    for d in drivers:
        d.wait_ready(15)
    arrived = {}
    for d in drivers:
        line = d.wait_for(lambda ln: ln.startswith("ARRIVED"), timeout=30)
        arrived[d.name] = line
        assert d.proc.wait(10) == 0, d.lines[-10:]
    status = query_status(endpoint, ns)
    assert status is not None, "the world's status queryable did not answer"
    assert status.contacts_robot_robot == 0
    assert status.contacts_robot_wall == 0
    poses = {r.id: r for r in status.robots}
    assert abs(poses["r1"].x - 30.0) < 0.15 and abs(poses["r1"].y - 7.0) < 0.15
    assert abs(poses["r2"].x - 20.5) < 0.15 and abs(poses["r2"].y - 12.5) < 0.15
    assert status.t > 5.0 and status.speed == 3.0
    assert time.monotonic() - t0 < 30


def test_world_answers_control_and_stops_on_sigterm(fleet):
    endpoint, ns, children = fleet
    k = Keys(ns)

    maps: queue.Queue[MapChange] = queue.Queue()
    with zenoh.open(client_config(endpoint)) as s:
        sub = s.declare_subscriber(k.world_map, lambda smp: maps.put(decode(smp.payload.to_bytes(), MapChange)))

        def ask(msg) -> ControlReply:
            for r in s.get(k.world_control, payload=encode(msg), timeout=5.0):
                if r.ok:
                    return decode(r.ok.payload.to_bytes(), ControlReply)
            raise AssertionError("no control reply")

        assert ask(SpawnRobot("a", 2.0, 2.0)).ok
        dup = ask(SpawnRobot("a", 3.0, 2.0))
        assert not dup.ok and "already exists" in dup.reason
        wall = ask(SpawnRobot("b", 0.1, 0.1))
        assert not wall.ok and "overlaps" in wall.reason
        assert ask(FailRobot("a")).ok
        assert not ask(FailRobot("nobody")).ok
        closed = ask(CloseRoad(19.5, 6.0, 21.5, 8.0))
        assert closed.ok and closed.closure and closed.map_version == 1
        ev = maps.get(timeout=5.0)
        assert ev.version == 1 and ev.closures == [[19.5, 6.0, 21.5, 8.0]]
        bad = None
        for r in s.get(k.world_control, payload=b"\x01garbage", timeout=5.0):
            assert r.ok is not None, "the world answers a bad request with an error reply, not an error"
            bad = decode(r.ok.payload.to_bytes(), ControlReply)
        assert bad is not None and not bad.ok and "bad control request" in bad.reason
        del sub
    status = query_status(endpoint, ns)
    assert [r.failed for r in status.robots if r.id == "a"] == [True]
    world = children[1]
    world.signal(signal.SIGTERM)
    assert world.proc.wait(10) == 0
