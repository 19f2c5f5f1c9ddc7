"""The coordinator holds a lockstep world while a plan is in flight: hold before the plan request, release
after the assignment (coordinator/service.py, Service.tick), without Zenoh (a recording fake session)."""

from __future__ import annotations

import math
import time

from coordinator.ledger import Ledger
from coordinator.service import Config, Query, Service, Topic
from shared.clock import WorldClock
from shared.msgs_fleet import Assignment, PlanRequest
from shared.msgs_world import WorldHold
from shared.wire import decode
from tests.coordinator.helpers import agent_rows, submit
from tests.coordinator.test_state import A, B, make


class Pub:
    def __init__(self, key: str, log: list) -> None:
        self.key, self.log = key, log

    def put(self, data: bytes) -> None:
        self.log.append((self.key, decode(data)))


class FakeQuery:
    def __init__(self) -> None:
        self.replies: list = []

    def reply(self, key, data) -> None:
        self.replies.append(decode(data))

    def drop(self) -> None:
        pass


def test_world_is_held_from_plan_request_to_assignment():
    log: list = []
    st = make(A, B)
    clock = WorldClock()
    clock.update(5.0, 0.0)  # a lockstep world: speed 0, time moves only with its samples
    svc = Service(Config(ledger=":memory:"), None, st,  # type: ignore[arg-type]  # no Zenoh session here
                  Ledger(":memory:"), clock)
    for name in ("request", "assign", "events", "hold"):
        setattr(svc, f"pub_{name}", Pub(name, log))
    svc._map_heard = True  # the world's map message (it repeats it every second): planning may start
    q = FakeQuery()
    assert st.submit(submit((1, 0), (3, 0), 40.0, tid="t1"), 5.0, time.monotonic(), Query(Topic.SUBMIT, q)) is None
    svc.tick()
    kinds = [(k, type(m).__name__) for k, m in log]
    assert kinds[:2] == [("hold", "WorldHold"), ("request", "PlanRequest")], kinds
    hold = log[0][1]
    assert hold.holder == "coordinator" and hold.until == 5.0 and hold.lease > svc.cfg.row_deadline
    req = log[1][1]
    assert isinstance(req, PlanRequest)
    regs = {"A": A, "B": B}
    for rid in req.robots:
        assert st.add_rows(agent_rows(req, regs[rid]), time.monotonic()) is None
    log.clear()
    svc.tick()
    keys = [k for k, _ in log]
    assert "assign" in keys and "hold" in keys and keys.index("assign") < keys.index("hold"), keys
    rel = next(m for k, m in log if k == "hold")
    assert isinstance(rel, WorldHold) and rel.holder == "coordinator" and math.isinf(rel.until) and rel.until > 0
    assert isinstance(next(m for k, m in log if k == "assign"), Assignment)
    assert q.replies and q.replies[0].accepted


def test_a_coordinator_without_a_world_sends_no_hold():
    log: list = []
    st = make(A)
    clock = WorldClock()
    clock.update(0.0, 1.0)
    svc = Service(Config(ledger=":memory:", world=False), None, st,  # type: ignore[arg-type]  # no Zenoh session
                  Ledger(":memory:"), clock)
    for name in ("request", "assign", "events", "hold"):
        setattr(svc, f"pub_{name}", Pub(name, log))
    st.submit(submit((1, 0), (3, 0), 40.0, tid="t1"), 0.0, time.monotonic(), Query(Topic.SUBMIT, FakeQuery()))
    svc.tick()
    assert [k for k, _ in log if k == "hold"] == []
    assert any(k == "request" for k, _ in log)
