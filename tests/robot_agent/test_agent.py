"""The agent: costing and chains without Zenoh, then one agent process over a real router (--no-world)
driven by a scripted coordinator: rows for a plan request, its chain from an assignment, reports, status,
liveliness and a clean SIGTERM."""

from __future__ import annotations

import queue
import signal
import threading
import time

import numpy as np
import pytest

from deploy.process import Child, free_port, python_module
from robot_agent.agent import Agent, AgentConfig, chain_for, cost_rows, nearest_charger, parse_args
from shared.bus.session import open_client
from shared.costs import KAPPA, first_row, subsequent_rows
from shared.keys import Keys
from shared.maps import OccupancyMap, default_map_path
from shared.model import Mode, Robot, RobotClass
from shared.msgs_fleet import (
    AgentReport,
    AgentStatus,
    Assignment,
    Availability,
    CostRows,
    PlanRequest,
    Register,
    TaskMsg,
    TaskTable,
)
from shared.paths import FieldCache, GridPaths, oracle_for
from shared.spec import RobotSpec
from shared.wire import decode, encode

MAP = OccupancyMap.load(default_map_path())
ST = MAP.station_points("pickup")
PK = MAP.station_points("packing")


def tasks():
    return [
        TaskMsg("t0", ST["P00"], PK["K0"], 60.0, 2.0, 2.0),
        TaskMsg("t1", ST["P11"], PK["K1"], 120.0, 2.0, 2.0),
        TaskMsg("t2", ST["P22"], PK["K2"], 200.0, 2.0, 2.0, ["cold"]),
        TaskMsg("t3", ST["P33"], PK["K3"], 20.0, 2.0, 2.0),  # too soon for anyone at the chargers
    ]


def request(plan_id=7, shards=None):
    return PlanRequest(plan_id, 10.0, 0.5, 0, 0.8, tasks(),
                       {"r1": Availability((1.2, 3.0), 10.0, Mode.ACTIVE),
                        "r2": Availability((1.2, 6.0), 10.0, Mode.REST)},
                       shards if shards is not None else {"r1": [0, 2], "r2": [1, 3]})


def test_parse_args_and_defaults():
    cfg = parse_args(["--id", "r1", "--pose", "3.2,6", "--skills", "cold, heavy", "--mode", "rest", "--no-world"])
    sp = cfg.spec
    assert sp.pose == (3.2, 6.0) and sp.skills == ("cold", "heavy") and sp.mode == Mode.REST and not cfg.world
    assert cfg.bus.lease_ms == 1000 and sp.charger == nearest_charger(MAP, (3.2, 6.0))
    with pytest.raises(SystemExit):
        parse_args(["--id", "r1", "--pose", "3"])
    with pytest.raises(SystemExit):
        parse_args(["--id", "r1", "--speed", "-1"])
    assert nearest_charger(MAP, (3.0, 6.2)) == (3.2, 6.0)


def test_cost_rows_match_the_planning_core():
    cfg = RobotSpec("r1", (1.2, 3.0), speed=1.0, radius=0.3, skills=("cold",))
    oracle = oracle_for(MAP, 0.3)
    rows = cost_rows(cfg, request(), oracle, 0)
    assert rows is not None
    ts = [m.task() for m in tasks()]
    ref = first_row(Robot("r1", (1.2, 3.0), 1.0, 0.3, frozenset(["cold"]), available_at=10.0), ts, oracle, 10.0, 0.8)
    assert rows.plan_id == 7 and rows.robot == "r1" and rows.kappa == KAPPA
    np.testing.assert_allclose(rows.first, ref.cost)
    assert rows.first[3] == KAPPA and rows.first_late[3] > 0  # t3 cannot be reached in time
    assert sorted(rows.rows) == [0, 2]
    sub = subsequent_rows(RobotClass(1.0, 0.3, ("cold",)), ts, [0, 2], oracle, 0.8)
    np.testing.assert_allclose(rows.rows[0], sub[0])
    np.testing.assert_allclose(rows.rows[2], sub[1])
    # a robot without the skill: kappa for the cold task in its first row
    rows2 = cost_rows(RobotSpec("r2", (1.2, 6.0)), request(), oracle, 0)
    assert rows2 is not None
    assert rows2.first[2] == KAPPA and rows2.first[0] < KAPPA and sorted(rows2.rows) == [1, 3]
    # not a candidate of this plan: no rows
    assert cost_rows(RobotSpec("r9", (1.2, 6.0)), request(), oracle, 0) is None


def test_chain_for_builds_algorithm_2_chains():
    asg = Assignment(3, 10.0, {"r1": "t0", "r2": "t1"}, {"t0": "t2", "t1": "t3"}, tasks(), [], [])
    chain, elsewhere = chain_for("r1", asg)
    assert [t.id for t in chain] == ["t0", "t2"] and elsewhere == {"t1", "t3"}
    chain, elsewhere = chain_for("r3", asg)
    assert chain == [] and elsewhere == {"t0", "t1", "t2", "t3"}


# --- one agent process over a real router ---------------------------------------------------
@pytest.fixture
def fleet_bus():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = Child("router", python_module("deploy.router", "--listen", ep))
    procs = [router]
    session = None
    try:
        router.wait_ready(15)
        session = open_client(ep)
        yield ep, session, procs
    finally:
        if session is not None:
            session.close()
        for p in reversed(procs):
            p.stop()


def _recv(q, pred, timeout):
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("no matching message")
        try:
            m = q.get(timeout=left)
        except queue.Empty:
            continue
        if pred(m):
            return m


@pytest.mark.integration
def test_agent_process_rows_chain_status_and_clean_stop(fleet_bus):
    ep, s, procs = fleet_bus
    k = Keys("t1")
    got: queue.Queue = queue.Queue()
    alive: queue.Queue = queue.Queue()
    subs = [
        s.declare_subscriber(k.plan_rows_all, lambda x: got.put(decode(x.payload.to_bytes()))),
        s.declare_subscriber(k.agent_report_all, lambda x: got.put(decode(x.payload.to_bytes()))),
        s.declare_subscriber(k.agent_register_all, lambda x: got.put(decode(x.payload.to_bytes()))),
        s.liveliness().declare_subscriber(k.alive_all, lambda x: alive.put((str(x.key_expr), str(x.kind))),
                                          history=True),
    ]
    agent = Child("agent-r1", python_module("robot_agent.agent", "--id", "r1", "--connect", ep, "--ns", "t1",
                                            "--no-world", "--pose", "1.2,3", "--skills", "cold"))
    procs.append(agent)
    agent.wait_ready(20)
    reg = _recv(got, lambda m: isinstance(m, Register), 5)
    assert reg.robot == "r1" and reg.spec.skills == ("cold",) and reg.spec.charger == (1.2, 3.0)
    assert reg.pid == agent.pid
    key, kind = _recv(alive, lambda a: a[0].endswith("/alive/r1"), 5)
    assert "PUT" in kind.upper()

    t_sent = time.monotonic()
    s.put(k.plan_request, encode(request(11, {"r1": [0, 1, 2, 3]})))
    rows = _recv(got, lambda m: isinstance(m, CostRows), 5)
    assert time.monotonic() - t_sent < 2.0
    assert rows.plan_id == 11 and sorted(rows.rows) == [0, 1, 2, 3] and len(rows.first) == 4

    # its chain from the links; the task is delivered at its exact (wall-clock) time
    t_now = _recv(got, lambda m: isinstance(m, AgentReport), 5).t
    near = TaskMsg("n0", (2.2, 3.0), (3.2, 4.0), t_now + 6.0, 0.5, 0.5)
    asg = Assignment(12, t_now, {"r1": "n0", "r2": "t1"}, {}, TaskTable.of([near, tasks()[1]]), [], [])
    s.put(k.assignment, encode(asg))
    started = _recv(got, lambda m: isinstance(m, AgentReport) and m.kind in ("started",), 5)
    assert started.task == "n0" and started.availability.committed == "n0" and started.plan_id == 12
    st = _recv(got, lambda m: isinstance(m, AgentReport) and m.kind == "state" and m.plan_id == 12, 5)
    assert "n0" in st.detail and "t1" not in st.detail
    s.put(k.assignment, encode(asg))  # a repeated assignment changes nothing
    delivered = _recv(got, lambda m: isinstance(m, AgentReport) and m.kind == "delivered", 15)
    actual = float(delivered.detail.rsplit("actual=", 1)[1])
    assert abs(actual - near.delivery_time) < 0.15, delivered.detail

    replies = list(s.get(k.agent_status("r1"), timeout=3.0))
    assert len(replies) == 1 and replies[0].ok is not None
    status = decode(replies[0].ok.payload.to_bytes(), AgentStatus)
    assert status.robot == "r1" and status.plan_id == 12 and status.delivered == 1 and status.rows_sent == 1

    agent.signal(signal.SIGTERM)
    assert agent.proc.wait(10) == 0
    _recv(alive, lambda a: a[0].endswith("/alive/r1") and "DELETE" in a[1].upper(), 5)
    del subs


def test_warm_up_computes_every_station_field_before_the_first_round():
    cfg = AgentConfig(RobotSpec("w1", (1.2, 3.0), radius=0.3), world=False)
    agent = Agent(cfg, None, threading.Event())
    agent.oracle = GridPaths(agent.map, cfg.spec.radius, cache=FieldCache())  # a private, cold cache
    omap = agent.map
    pts = [cfg.spec.pose] + [p for k in ("pickup", "packing", "charging") for p in omap.station_points(k).values()]
    key = (omap.name, omap.version, round(cfg.spec.radius, 6))
    assert not any(agent.oracle.cache.get(key + (agent.oracle.node_of(p),)) is not None for p in pts)
    import time

    t0 = time.perf_counter()
    n, secs = agent.warm_up()
    elapsed = time.perf_counter() - t0
    assert n == len(pts) and 0.0 < secs <= elapsed  # its own wall time of the work, in seconds
    assert all(agent.oracle.cache.get(key + (agent.oracle.node_of(p),)) is not None for p in pts)
