"""Defence in depth on a secured fleet (issue 12): what the processes check on top of the router's access
control, each with a forged message sent by a raw session holding real credentials the ACL lets through.

- the world refuses a velocity command whose robot is not its key's robot;
- the coordinator refuses rows naming another robot than their key's (a bad_message, not in the plan);
- an agent ignores plan requests and assignments from a coordinator other than the one it follows;
- deploy/drive_demo.py spawns through its own body key with its own credentials (and not with another's).
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deploy.process import Child, free_port, python_module
from deploy.secrets import make_secrets
from shared.bus.session import client_config
from shared.costs import KAPPA
from shared.keys import Keys
from shared.maps import OccupancyMap, default_map_path
from shared.msgs_fleet import (
    AgentStatus,
    Assignment,
    CostRows,
    FleetEvent,
    PlanRequest,
    StatusQuery,
    StatusReply,
    SubmitReply,
    SubmitTask,
)
from shared.msgs_world import ControlReply, SpawnRobot, StatusRequest, VelocityCmd, WorldStatus
from shared.wire import WireError, decode, encode

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]


def wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.1)  # polling a remote process's status (bounded by the deadline)
    raise AssertionError(f"timed out waiting for {what}")


class Secured:
    """A secured router (generated secrets for robots r1, r2) and the processes a test starts on it."""

    def __init__(self, tmp: Path) -> None:
        self.ns = f"d{uuid.uuid4().hex[:8]}"
        self.keys = Keys(self.ns)
        self.sec = make_secrets(tmp / "secrets", self.ns, ["r1", "r2"], f"tcp/127.0.0.1:{free_port()}")
        self.ep = self.sec.endpoint
        self.children: list[Child] = []
        self.sessions: list[zenoh.Session] = []
        self.start("router", python_module("deploy.router", "--listen", self.ep, "--config",
                                           str(self.sec.router_config)))

    def start(self, name: str, args: list[str], ready: bool = True) -> Child:
        c = Child(name, args, cwd=str(ROOT))
        self.children.append(c)
        if ready:
            c.wait_ready(90)
        return c

    def auth(self, user: str) -> list[str]:
        return ["--auth", str(self.sec.auth(user))]

    def session(self, user: str) -> zenoh.Session:
        s = zenoh.open(client_config(self.ep, auth=str(self.sec.auth(user))))
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in self.sessions:
            s.close()
        for c in reversed(self.children):
            c.stop(grace=5.0)


def ask(s: zenoh.Session, key: str, msg, typ, timeout: float = 5.0):
    for r in s.get(key, payload=encode(msg), timeout=timeout):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), typ)
    return None


@pytest.fixture
def secured(tmp_path):
    f = None
    try:
        f = Secured(tmp_path)
        yield f
    finally:
        if f is not None:
            f.close()


def test_world_refuses_commands_naming_another_robot_and_drive_demo_uses_its_own_body(secured):
    f, k = secured, secured.keys
    f.start("world", python_module("sim2d.server", "--connect", f.ep, "--ns", f.ns, *f.auth("world"), "--speed", "3"))
    # the drive demo on a secured fleet: r1's credentials, r1's body key
    drive = f.start("drive-r1", python_module("deploy.drive_demo", "--connect", f.ep, "--ns", f.ns, *f.auth("r1"),
                                              "--id", "r1", "--start", "15.5,7.0", "--goal", "19.0,7.0",
                                              "--timeout", "60"), ready=False)
    drive.wait_ready(60)
    drive.wait_for(lambda ln: ln.startswith("ARRIVED"), timeout=60)
    assert drive.proc.wait(20) == 0, drive.lines[-10:]
    # with r2's credentials it cannot spawn r1's body: refused in one line
    other = f.start("drive-as-r2", python_module("deploy.drive_demo", "--connect", f.ep, "--ns", f.ns, *f.auth("r2"),
                                                 "--id", "r1", "--start", "15.5,9.0", "--goal", "19.0,9.0"),
                    ready=False)
    assert other.proc.wait(60) == 2
    assert any("spawn refused" in ln for ln in other.lines) and not any("Traceback" in ln for ln in other.lines)

    r2 = f.session("r2")
    rep = ask(r2, k.world_body("r2"), SpawnRobot("r2", 20.5, 2.0), ControlReply)
    assert rep is not None and rep.ok, rep

    def status() -> WorldStatus | None:
        return ask(r2, k.world_status, StatusRequest(), WorldStatus)

    def pose(st: WorldStatus) -> tuple[float, float]:
        b = next(b for b in st.robots if b.id == "r2")
        return (b.x, b.y)

    p0 = pose(status())
    # r2's session on its own key (the ACL allows it) naming r1: refused, r2's body does not move
    pub = r2.declare_publisher(k.world_cmd("r2"))
    for _ in range(20):
        pub.put(encode(VelocityCmd("r1", 0.0, 0.8)))
    st = wait(lambda: (s := status()) is not None and s.refused_cmds.get("r2", 0) >= 20 and s, 20,
              "20 refused commands")
    assert math.dist(pose(st), p0) < 0.02, (pose(st), p0)
    # the same command naming r2: it drives
    deadline = time.monotonic() + 20
    moved = None
    while time.monotonic() < deadline and moved is None:
        pub.put(encode(VelocityCmd("r2", 0.0, 0.8)))
        s = status()
        if s is not None and pose(s)[1] > p0[1] + 0.3:
            moved = s
    assert moved is not None, "r2 did not move on its own commands"
    assert moved.refused_cmds.get("r2") == st.refused_cmds["r2"]


def test_coordinator_refuses_forged_rows_and_agents_ignore_another_coordinator(secured):
    f, k = secured, secured.keys
    omap = OccupancyMap.load(default_map_path())
    chargers = sorted(omap.station_points("charging").values())
    near, far = chargers[0], chargers[-1]
    f.start("coordinator", python_module("coordinator.service", "--connect", f.ep, "--ns", f.ns,
                                         *f.auth("coordinator"), "--no-world", "--ledger", ":memory:"))
    for rid, p in (("r1", near), ("r2", far)):
        f.start(f"agent-{rid}", python_module("robot_agent.agent", "--id", rid, "--connect", f.ep, "--ns", f.ns,
                                              *f.auth(rid), "--no-world", "--pose", f"{p[0]},{p[1]}",
                                              "--charger", f"{p[0]},{p[1]}"))
    op = f.session("operator")

    def status() -> StatusReply | None:
        return ask(op, k.status, StatusQuery(), StatusReply)

    wait(lambda: (st := status()) is not None and all(st.robots.get(r) and st.robots[r].live for r in ("r1", "r2")),
         60, "both agents registered")
    events: queue.Queue[FleetEvent] = queue.Queue()
    op.declare_subscriber(k.events, lambda s: events.put(decode(s.payload.to_bytes(), FleetEvent)))

    # r1 (its real credentials, its own rows key: the ACL lets it through) answers each plan request with rows
    # that name r2 and make r2 free for every task
    r1 = f.session("r1")
    requests: queue.Queue[PlanRequest] = queue.Queue()

    def on_request(s: zenoh.Sample) -> None:
        try:
            requests.put(decode(s.payload.to_bytes(), PlanRequest))
        except WireError:
            pass  # a Hello

    r1.declare_subscriber(k.plan_request, on_request)
    pickup = min(omap.station_points("pickup").values(), key=lambda p: math.dist(p, near))
    delivery = min(omap.station_points("packing").values(), key=lambda p: math.dist(p, pickup))
    got: list[SubmitReply] = []
    th = threading.Thread(target=lambda: got.append(ask(op, k.tasks, SubmitTask(pickup, delivery, 120.0, True,
                                                                                id="t1"), SubmitReply, 30.0)))
    th.start()
    req = requests.get(timeout=30)
    m = len(req.tasks)
    zeros = np.zeros(m)
    forged = CostRows(req.plan_id, "r2", req.map_version, zeros, zeros, zeros - 100.0,
                      {i: zeros for i in req.shards.get("r2", [])}, KAPPA, 0.0)
    r1.put(k.plan_rows("r1"), encode(forged))
    th.join(40)
    assert got and got[0] is not None and got[0].accepted and got[0].robot == "r1", got

    def bad_event() -> FleetEvent | None:
        while True:
            try:
                ev = events.get(timeout=0.2)
            except queue.Empty:
                return None
            if ev.kind == "bad_message" and "names robot 'r2'" in (ev.detail or ""):
                return ev

    ev = wait(bad_event, 20, "a bad_message event for the forged rows")
    assert ev.robot == "r1"
    st = wait(status, 10, "status")
    assert st.tasks["t1"].robot == "r1" and st.tasks["t1"].state in ("planned", "started", "picked")

    # an assignment from another coordinator's session (the coordinator's credentials: a stale or a
    # second coordinator) giving r1 a plan 9999: the agents ignore it
    def agent(rid: str) -> AgentStatus | None:
        return ask(op, k.agent_status(rid), StatusQuery(), AgentStatus)

    a0 = wait(lambda: agent("r1"), 20, "r1's status")
    assert a0.coordinator.startswith("coordinator-") and a0.plan_id > 0 and "t1" in a0.chain, a0
    other = f.session("coordinator")
    other.put(k.assignment, encode(Assignment(9999, time.time(), {}, {}, [], [], ["r1", "r2"],
                                              coordinator="coordinator-stale")))
    a1 = wait(lambda: (a := agent("r1")) is not None and a.ignored >= 1 and a, 20, "r1 ignored the assignment")
    assert a1.plan_id != 9999 and "t1" in a1.chain and a1.coordinator == a0.coordinator, a1
    a2 = wait(lambda: (a := agent("r2")) is not None and a.ignored >= 1 and a, 20, "r2 ignored the assignment")
    assert a2.plan_id != 9999
    assert all(c.alive() for c in f.children), [c.name for c in f.children if not c.alive()]


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
