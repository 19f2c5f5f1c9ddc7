"""A (re)started coordinator plans only once it has heard the world's current map (coordinator/service.py,
Service.tick), or once --grace is over; without Zenoh (the recording fake session of test_service_hold)."""

from __future__ import annotations

import time

from coordinator.ledger import Ledger
from coordinator.service import Config, Query, Service, Topic
from shared.clock import WorldClock
from shared.msgs_world import MapChange
from shared.wire import encode
from tests.coordinator.helpers import submit
from tests.coordinator.test_service_hold import FakeQuery, Pub
from tests.coordinator.test_state import A, B, make


def service(grace: float = 30.0):
    log: list = []
    st = make(A, B)
    clock = WorldClock()
    clock.update(5.0, 0.0)
    svc = Service(Config(ledger=":memory:", grace=grace), None, st,  # type: ignore[arg-type]  # no Zenoh session
                  Ledger(":memory:"), clock)
    for name in ("request", "assign", "events", "hold"):
        setattr(svc, f"pub_{name}", Pub(name, log))
    st.submit(submit((1, 0), (3, 0), 40.0, tid="t1"), 5.0, time.monotonic(), Query(Topic.SUBMIT, FakeQuery()))
    return svc, log


def requests(log) -> int:
    return sum(1 for k, _ in log if k == "request")


def test_no_round_before_the_worlds_map_is_heard_then_on_its_version():
    from coordinator.service import Sample

    svc, log = service()
    svc.tick()
    assert requests(log) == 0  # it might be a version behind every agent: their rows would all be left out
    svc.on_sample(Sample(Topic.MAP, "jitfleet/demo/world/map", encode(MapChange(5.0, 3, [[20.0, 20.0, 21.0, 21.0]]))))
    svc.tick()
    reqs = [m for k, m in log if k == "request"]
    assert reqs and reqs[0].map_version == 3, reqs


def test_after_the_grace_it_plans_without_a_map_message():
    svc, log = service(grace=0.0)
    svc.tick()
    assert requests(log) == 1
