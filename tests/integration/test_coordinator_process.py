"""The coordinator as a real process: router + coordinator (--no-world) + two fake agents, on loopback.

The fake agents are small scripts (sys.executable -c) that declare a liveliness token, register, and
answer each PlanRequest with rows computed by shared.costs on the same map, as a real agent does.
Clients are run through the `jitfleet` command line where the test checks what a user sees.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from coordinator.service import parse_args
from coordinator.state import DEFAULT_SPEED_FACTOR, CoordinatorState
from deploy.clients import fetch_status, status_dict
from deploy.process import Child, free_port, python_module
from shared.bus.session import client_config
from shared.costs import KAPPA
from shared.keys import Keys
from shared.maps import OccupancyMap
from shared.msgs_fleet import CostRows, FleetEvent, StatusReply
from shared.wire import ErrorReply, decode, encode, pack

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
NS = "itest"

AGENT = r'''
import json, queue, sys
import zenoh
from shared.bus.session import client_config
from shared.costs import KAPPA, first_row, subsequent_rows
from shared.keys import Keys
from shared.maps import OccupancyMap
from shared.model import Mode, Robot
from shared.msgs_fleet import CostRows, Hello, PlanRequest, Register
from shared.paths import oracle_for
from shared.spec import RobotSpec
from shared.wire import WireError, decode, encode

cfg = json.loads(sys.argv[1])
rid, keys = cfg["id"], Keys(cfg["ns"])
omap = OccupancyMap.load(cfg["map"])
oracle = oracle_for(omap, cfg["radius"])
reg = Register(RobotSpec(rid, tuple(cfg["pose"]), cfg["speed"], 1.0, cfg["radius"], tuple(cfg["skills"]), "active",
                         tuple(cfg["pose"])))
inbox = queue.Queue()
with zenoh.open(client_config(cfg["endpoint"], lease_ms=1000)) as s:
    token = s.liveliness().declare_token(keys.alive(rid))
    sub = s.declare_subscriber(keys.plan_request, lambda smp: inbox.put(smp.payload.to_bytes()))
    s.put(keys.agent_register(rid), encode(reg))
    print("READY agent", rid, flush=True)
    while True:
        try:
            msg = decode(inbox.get(), PlanRequest, Hello)
        except WireError:
            continue
        if isinstance(msg, Hello):
            s.put(keys.agent_register(rid), encode(reg))
            continue
        a = msg.robots.get(rid)
        if a is None:
            continue
        tasks = msg.tasks.tasks()
        me = reg.spec.robot(tuple(a.pose), a.time, Mode(a.mode))
        fr = first_row(me, tasks, oracle, msg.t_ref, msg.speed_factor)
        shard = msg.shards.get(rid, [])
        rows = subsequent_rows(me.robot_class, tasks, shard, oracle, msg.speed_factor) if shard else []
        s.put(keys.plan_rows(rid), encode(CostRows(msg.plan_id, rid, msg.map_version, fr.cost.tolist(),
              fr.distance.tolist(), fr.late.tolist(), {k: list(map(float, rows[i])) for i, k in enumerate(shard)},
              KAPPA, 0.0)))
'''


def small_map(path: Path) -> Path:
    grid = np.zeros((100, 100), dtype=bool)  # 20 m x 20 m at 0.2 m
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = True
    grid[40:60, 50] = True  # one wall in the middle
    yaml_path = path / "small.yaml"
    OccupancyMap(grid, 0.2, name="small").save(yaml_path)
    return yaml_path


class Fleet:
    def __init__(self, tmp: Path, agents: int = 2) -> None:
        self.tmp = tmp
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.map = small_map(tmp)
        self.ledger = tmp / "runs" / "ledger.sqlite"
        self.children: list[Child] = []
        self.n_agents = agents
        self.agents: dict[str, Child] = {}

    def launch(self) -> None:
        """Router, coordinator, agents; called inside the fixture's try, so a failed start is torn down."""
        self.router = self.start(Child("router", python_module("deploy.router", "--listen", self.endpoint),
                                       cwd=str(ROOT)))
        self.coordinator = self.start_coordinator()
        for rid, pose in (("A", (2.0, 2.0)), ("B", (16.0, 16.0)))[:self.n_agents]:
            self.agents[rid] = self.start_agent(rid, pose)

    def start(self, child: Child) -> Child:
        self.children.append(child)
        child.wait_ready(20)
        return child

    def start_child(self, child: Child) -> Child:
        """A child without a readiness line (a client), torn down with the rest."""
        self.children.append(child)
        return child

    def start_coordinator(self) -> Child:
        return self.start(Child("coordinator", python_module(
            "deploy.cli", "coordinator", "--connect", self.endpoint, "--ns", NS, "--map", str(self.map),
            "--no-world", "--ledger", str(self.ledger), "--speed-factor", "1.0", "--row-deadline", "0.5"),
            cwd=str(ROOT)))

    def start_agent(self, rid: str, pose) -> Child:
        cfg = {"id": rid, "ns": NS, "endpoint": self.endpoint, "map": str(self.map), "pose": list(pose),
               "speed": 2.0, "radius": 0.3, "skills": []}
        return self.start(Child(f"agent-{rid}", [sys.executable, "-c", AGENT, json.dumps(cfg)], cwd=str(ROOT)))

    def cli(self, *args: str, timeout: float = 5.0) -> subprocess.CompletedProcess:
        return subprocess.run(python_module("deploy.cli", *args, "--connect", self.endpoint, "--ns", NS,
                                            "--timeout", str(timeout)),
                              cwd=ROOT, capture_output=True, text=True, timeout=timeout + 15)

    def status(self) -> dict:
        p = self.cli("status", "--json")
        assert p.returncode == 0, p.stderr
        return json.loads(p.stdout)

    def wait_status(self, pred, timeout: float, what: str) -> dict:
        """Poll the coordinator's status (one in-process session) until `pred` holds."""
        args = argparse.Namespace(connect=self.endpoint, ns=NS, timeout=2.0)
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            rep = fetch_status(args)
            assert isinstance(rep, StatusReply), f"the coordinator refused a status query: {rep}"
            last = status_dict(rep)
            if pred(last):
                return last
        raise AssertionError(f"{what} not seen within {timeout} s; last status: {json.dumps(last)[:2000]}")

    def stop(self) -> None:
        for c in reversed(self.children):
            c.stop(grace=5)


@pytest.fixture
def fleet(tmp_path):
    f = Fleet(tmp_path)  # starts nothing
    try:
        f.launch()
        yield f
    finally:
        f.stop()
        alive = [c.name for c in f.children if c.alive()]
        assert not alive, f"still running: {alive}"


def both_live(d) -> bool:
    return all(d["robots"].get(r, {}).get("live") and d["robots"][r]["speed"] for r in ("A", "B"))


def test_accept_reject_status_and_kill(fleet):
    fleet.wait_status(both_live, 10, "both agents registered")
    ok = fleet.cli("submit", "4,4", "8,4", "+20", "--id", "near", "--json")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    rep = json.loads(ok.stdout)
    assert rep["accepted"] and rep["robot"] == "A" and rep["task"] == "near"
    assert rep["planned"]["arrive_pickup"] < rep["planned"]["arrive_delivery"] <= rep["planned"]["deliver"]

    bad = fleet.cli("submit", "4,4", "8,4", "+20", "--skills", "cold", "--id", "cold1")
    assert bad.returncode == 3, bad.stdout + bad.stderr
    assert "rejected cold1 (missing_skill)" in bad.stdout and "cold" in bad.stdout

    d = fleet.status()
    assert d["tasks"]["near"]["state"] == "planned" and d["tasks"]["near"]["robot"] == "A"
    assert d["tasks"]["cold1"]["state"] == "rejected" and "cold" in d["tasks"]["cold1"]["reason"]
    assert d["last_plan"]["robots_used"] == 1 and d["last_plan"]["missing"] == []
    text = fleet.cli("status")
    assert text.returncode == 0 and "near" in text.stdout and "cold1" in text.stdout and "ROBOT" in text.stdout

    events = fleet.start_child(Child("events", python_module(
        "deploy.cli", "events", "--json", "--count", "20", "--connect", fleet.endpoint, "--ns", NS), cwd=str(ROOT)))
    events.wait_for(lambda ln: ln.startswith("streaming events"), 10)
    fleet.agents["A"].signal(signal.SIGKILL)
    t0 = time.monotonic()
    d = fleet.wait_status(lambda d: d["robots"]["A"]["mode"] == "failed", 2.0, "A failed")
    detected = time.monotonic() - t0
    assert not d["robots"]["A"]["live"] and detected < 2.0
    # Its unloaded task goes to B (2 m/s from (16,16): in time).
    d = fleet.wait_status(lambda d: d["tasks"]["near"]["robot"] == "B", 5.0, "near replanned to B")
    assert d["tasks"]["near"]["state"] == "planned" and d["events"].get("robot_failed") == 1
    line = events.wait_for(lambda ln: '"robot_failed"' in ln, 5)
    assert json.loads(line)["robot"] == "A"


def test_bad_input_never_crashes_and_duplicates_are_refused(fleet):
    fleet.wait_status(both_live, 10, "both agents registered")
    keys = Keys(NS)
    with zenoh.open(client_config(fleet.endpoint)) as s:
        errs = [decode(r.err.payload.to_bytes(), ErrorReply).reason
                for r in s.get(keys.tasks, payload=b"\x93garbage", timeout=3.0) if r.err is not None]
        assert errs and "malformed submission" in errs[0]
        wrong = bytearray(encode(ErrorReply("x")))
        errs = [decode(r.err.payload.to_bytes(), ErrorReply).reason
                for r in s.get(keys.tasks, payload=bytes(wrong), timeout=3.0) if r.err is not None]
        assert errs and "expected submit" in errs[0]
        s.put(keys.plan_rows("A"), b"not msgpack at all")
        s.put(keys.agent_report("Z"), b"\x80")
        bad_rows_are_refused_with_their_reason(s, keys)
    first = fleet.cli("submit", "4,4", "8,4", "+30", "--id", "dup", "--json")
    assert json.loads(first.stdout)["accepted"]
    again = fleet.cli("submit", "10,10", "12,12", "+40", "--id", "dup", "--json")
    rep = json.loads(again.stdout)
    assert again.returncode == 3 and rep["code"] == "duplicate_id" and "already exists" in rep["reason"]
    past = fleet.cli("submit", "4,4", "8,4", "5", "--json")  # absolute time 5 s: long past (Unix clock)
    assert json.loads(past.stdout)["code"] == "invalid"
    wall = fleet.cli("submit", "10,9", "8,4", "+30", "--json")  # pick-up inside the wall
    rep = json.loads(wall.stdout)
    assert rep["code"] == "unreachable" and "obstacle" in rep["reason"]
    d = fleet.wait_status(lambda d: d["events"].get("bad_message", 0) >= 8, 3, "bad messages counted")
    assert fleet.coordinator.alive() and d["tasks"]["dup"]["state"] == "planned"
    assert d["last_plan"]["stale_rows"] >= 1


def bad_rows_are_refused_with_their_reason(s, keys) -> None:
    """Packed rows that are malformed (wrong length, wrong dtype, NaN) or for a stale plan: each is a
    bad_message event naming the reason; the coordinator keeps running (checked by the caller)."""
    got: queue.Queue[bytes] = queue.Queue()
    sub = s.declare_subscriber(keys.events, lambda smp: got.put(smp.payload.to_bytes()))
    stale = CostRows(1, "A", 0, np.array([1.0]), np.array([1.0]), np.array([0.0]), {}, KAPPA,
                     0.1)  # plan 1: long before this coordinator

    def with_first(first) -> bytes:
        raw = msgpack.unpackb(encode(stale), raw=False, strict_map_key=False)
        raw["body"]["first"] = first
        return msgpack.packb(raw, use_bin_type=True)

    want = {"stale plan 1": encode(stale),
            "bytes do not hold shape": with_first({"dtype": "<f8", "shape": [2], "data": b"\0" * 8}),
            "dtype '<i8' is not one of": with_first({"dtype": "<i8", "shape": [1], "data": b"\0" * 8}),
            "first holds NaN": with_first(pack(np.array([np.nan])))}
    for payload in want.values():
        s.put(keys.plan_rows("A"), payload)
    seen: list[str] = []
    deadline = time.monotonic() + 5.0
    while any(not any(w in d for d in seen) for w in want) and time.monotonic() < deadline:
        try:
            ev = decode(got.get(timeout=max(0.01, deadline - time.monotonic())), FleetEvent)
        except queue.Empty:
            break
        if ev.kind == "bad_message":
            seen.append(ev.detail)
    sub.undeclare()
    missing = [w for w in want if not any(w in d for d in seen)]
    assert not missing, f"no bad_message event for {missing}; got {seen}"


def test_restart_keeps_accepted_tasks(fleet):
    fleet.wait_status(both_live, 10, "both agents registered")
    ok = fleet.cli("submit", "4,4", "8,4", "+60", "--id", "keep", "--json")
    assert json.loads(ok.stdout)["accepted"]
    assert fleet.coordinator.stop(grace=5) == 0  # SIGTERM: clean exit
    fleet.children.remove(fleet.coordinator)
    fleet.coordinator = fleet.start_coordinator()
    d = fleet.wait_status(lambda d: d["tasks"].get("keep", {}).get("state") == "planned" and both_live(d), 10,
                          "reloaded task replanned")
    assert d["tasks"]["keep"]["robot"] in ("A", "B")  # whoever registered first may take it


def test_clients_say_plainly_when_no_coordinator_answers(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cmd = python_module("deploy.cli", "status", "--connect", endpoint, "--ns", NS, "--timeout", "1")
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=20)
    assert p.returncode == 1 and f"no coordinator answered on {endpoint} within 1 s" in p.stderr
    router = Child("router", python_module("deploy.router", "--listen", endpoint), cwd=str(ROOT))
    try:
        router.wait_ready(20)
        for args in (["status"], ["submit", "1,1", "2,2", "+10"], ["events", "--count", "1"]):
            p = subprocess.run(python_module("deploy.cli", *args, "--connect", endpoint, "--ns", NS, "--timeout", "1"),
                               cwd=ROOT, capture_output=True, text=True, timeout=20)
            assert p.returncode == 1, (args, p.stdout, p.stderr)
            assert f"no coordinator answered on {endpoint} within 1 s" in p.stderr, (args, p.stderr)
    finally:
        router.stop()
    assert not router.alive()


def test_default_speed_factor_is_the_measured_one():
    assert parse_args([]).speed_factor == DEFAULT_SPEED_FACTOR == 0.7
    assert CoordinatorState(None).speed_factor == DEFAULT_SPEED_FACTOR
    assert parse_args([]).overdue_grace == 10.0
