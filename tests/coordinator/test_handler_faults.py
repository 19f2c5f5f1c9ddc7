"""Handler bugs the fuzzing of issue 11 looked for (tests/integration/test_fuzz.py), pinned without Zenoh:
(a) a query whose handler raises is answered with an error reply, not left to the caller's timeout;
(b) a duplicate explicit task id submitted while a round is in flight is answered as a duplicate (it
used to wait, and the next round's task table refused the two equal ids outside any error handling);
(c) a submission that has waited exactly the submit timeout is still deferred and still pending, one
that waited longer is neither (expire_pending and the round's deferral agree on the boundary)."""

from __future__ import annotations

import time

from coordinator.ledger import Ledger
from coordinator.service import Config, Query, Service, Topic
from shared.clock import WorldClock
from shared.msgs_fleet import FleetEvent, StatusQuery
from shared.wire import ErrorReply, decode, encode
from tests.coordinator.helpers import submit
from tests.coordinator.test_state import A, B, make, replies, run_round


class FakeQuery:
    def __init__(self, payload: bytes = b"") -> None:
        self.ok: list = []
        self.err: list = []
        self.dropped = 0
        self.payload = _Payload(payload)

    def reply(self, key, data) -> None:
        self.ok.append(decode(data))

    def reply_err(self, data) -> None:
        self.err.append(decode(data, ErrorReply))

    def drop(self) -> None:
        self.dropped += 1


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class Pub:
    def __init__(self, log: list) -> None:
        self.log = log

    def put(self, data: bytes) -> None:
        self.log.append(decode(data))


def service(st):
    clock = WorldClock()
    clock.update(5.0, 1.0)
    svc = Service(Config(ledger=":memory:"), None, st,  # type: ignore[arg-type]  # no Zenoh session here
                  Ledger(":memory:"), clock)
    log: list = []
    for name in ("request", "assign", "events", "hold"):
        setattr(svc, f"pub_{name}", Pub(log))
    return svc, log


def test_a_query_whose_handler_raises_gets_an_error_reply(monkeypatch):
    st = make(A)
    svc, _ = service(st)

    def boom(now):
        raise RuntimeError("status exploded")

    monkeypatch.setattr(st, "status", boom)
    q = FakeQuery(encode(StatusQuery()))
    svc.handle(Query(Topic.STATUS, q))
    assert q.ok == [] and len(q.err) == 1 and q.dropped == 1
    assert "internal error handling the status query" in q.err[0].reason and "status exploded" in q.err[0].reason
    # and a submission whose validation raises is answered too (not left to the caller's timeout)
    monkeypatch.setattr(st, "submit", lambda *a: 1 / 0)
    q2 = FakeQuery(encode(submit((1, 0), (3, 0), 40.0, tid="x")))
    svc.handle(Query(Topic.SUBMIT, q2))
    assert len(q2.err) == 1 and "ZeroDivisionError" in q2.err[0].reason and q2.dropped == 1


def test_bad_message_events_name_their_key_and_count():
    st = make(A)
    svc, log = service(st)
    from coordinator.service import Sample
    key = f"jitfleet/{svc.cfg.ns}/agent/A/report"
    svc.handle(Sample(Topic.REPORT, key, b"\x93junk"))
    svc.flush()
    bad = [e for e in log if isinstance(e, FleetEvent) and e.kind == "bad_message"]
    assert len(bad) == 1 and bad[0].data == {"key": key, "count": 1} and key in bad[0].detail


def test_a_flood_of_bad_messages_is_a_few_events_per_key_and_every_message_is_counted(monkeypatch):
    from coordinator import service as service_mod
    from coordinator.service import Sample

    wall = [1000.0]
    monkeypatch.setattr(service_mod.time, "monotonic", lambda: wall[0])
    st = make(A)
    svc, log = service(st)
    keys = [f"jitfleet/{svc.cfg.ns}/agent/{r}/report" for r in ("A", "B")]
    n = 500
    for k in range(n):
        for key in keys:
            svc.handle(Sample(Topic.REPORT, key, b"\x93junk%d" % k))
    svc.flush()

    def bad_events():
        out = [e for e in log if isinstance(e, FleetEvent) and e.kind == "bad_message"]
        log.clear()
        return out
    told = bad_events()
    per = service_mod.BAD_EVENTS_PER_WINDOW
    assert sorted(e.data["key"] for e in told) == sorted(keys * per)  # the first of each key, one by one
    wall[0] += service_mod.BAD_WINDOW_S / 2
    svc.flush_bad(wall[0])
    svc.flush()
    assert bad_events() == []  # the window has not ended
    wall[0] += service_mod.BAD_WINDOW_S / 2
    svc.flush_bad(wall[0])
    svc.flush()
    summary = bad_events()
    assert sorted(e.data["key"] for e in summary) == sorted(keys)
    assert all(e.data["count"] == n - per and f"{n - per} more bad message(s) on {e.data['key']}" in e.detail
               for e in summary)
    assert sum(e.data["count"] for e in told + summary) == 2 * n  # none lost from the count
    svc.handle(Sample(Topic.REPORT, keys[0], b"\x93junk"))  # a new window: told at once again
    svc.flush()
    (again,) = bad_events()
    assert again.data == {"key": keys[0], "count": 1} and "more bad message" not in again.detail
    assert set(svc._bad_rate) == {keys[0]}  # ended windows are forgotten


def test_input_held_before_the_world_clock_is_bounded_and_what_was_dropped_is_told(monkeypatch):
    from coordinator import service as service_mod
    from coordinator.service import Alive
    from coordinator.state import CoordinatorState

    monkeypatch.setattr(service_mod, "HELD_MAX", 50)
    st = CoordinatorState(None, initial_delay=0.0)
    clock = WorldClock()
    svc = Service(Config(ledger=":memory:"), None, st, Ledger(":memory:"), clock)  # type: ignore[arg-type]
    log: list = []
    for name in ("request", "assign", "events", "hold"):
        setattr(svc, f"pub_{name}", Pub(log))
    for k in range(80):
        svc.handle(Alive(f"r{k}", True))
    assert len(svc._held) == 50 and svc.held_dropped == 30
    assert [a.robot for a in svc._held][:2] == ["r30", "r31"]  # the newest are kept
    clock.update(5.0, 1.0)
    svc.tick()
    svc.flush()
    (ev,) = [e for e in log if isinstance(e, FleetEvent) and e.kind == "bad_message"]
    assert ev.data == {"count": 30} and "30 message(s) dropped while waiting for the world clock" in ev.detail
    assert not svc._held and svc.held_dropped == 0 and set(st.robots) == {f"r{k}" for k in range(30, 80)}


def test_unknown_robots_reports_are_bounded_and_all_counted():
    st = make(A)
    svc, log = service(st)
    from coordinator.service import Sample
    from shared.msgs_fleet import AgentReport, ReportKind
    n_robots = svc.EARLY_ROBOTS + 5
    for i in range(n_robots):
        rid = f"ghost{i}"
        data = encode(AgentReport(rid, ReportKind.STATE, 1.0, (0.0, 0.0)))
        svc.handle(Sample(Topic.REPORT, f"jitfleet/{svc.cfg.ns}/agent/{rid}/report", data))
    assert len(svc._early) == svc.EARLY_ROBOTS  # the rest were bad at once, not kept
    for _ in range(svc.EARLY_REPORTS + 10):
        svc.handle(Sample(Topic.REPORT, f"jitfleet/{svc.cfg.ns}/agent/ghost0/report",
                          encode(AgentReport("ghost0", ReportKind.STATE, 1.0, (0.0, 0.0)))))
    assert len(svc._early["ghost0"]) == svc.EARLY_REPORTS
    svc.expire_early(time.monotonic() + svc.UNREGISTERED_WAIT + 1.0)
    svc.flush()
    bad = [e for e in log if isinstance(e, FleetEvent) and e.kind == "bad_message"]
    assert sum(e.data["count"] for e in bad) == n_robots + svc.EARLY_REPORTS + 10
    assert all(e.data["key"].endswith("/report") for e in bad)


def test_a_duplicate_id_submitted_while_its_round_is_in_flight_is_a_duplicate():
    st = make(A, B)
    assert st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "k1") is None
    rnd = st.begin_round(0.0, 0.0)
    assert rnd is not None and [t.id for t in rnd.tasks] == ["t1"]
    rep = st.submit(submit((5, 0), (6, 0), 30.0, tid="t1"), 0.0, 0.0, "k2")
    assert rep is not None and not rep.accepted and rep.code == "duplicate_id", rep
    assert "already exists" in rep.reason and st.pending == []
    # an id the coordinator names is never one of the round's either
    st.book._task_seq = 0
    assert st.submit(submit((1, 0), (3, 0), 25.0, tid="T1"), 0.0, 0.0, "k3") is None
    st.round.pending += st.book.take_pending()
    assert st.submit(submit((1, 0), (3, 0), 26.0), 0.0, 0.0, "k4") is None
    assert [p.task.id for p in st.pending] == ["T2"]


def test_a_duplicate_submitted_while_a_round_is_discarded_does_not_break_the_next_round():
    st = make(A, B)
    assert st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "k1") is None
    rnd = st.begin_round(0.0, 0.0)
    assert st.submit(submit((5, 0), (6, 0), 30.0, tid="t1"), 0.0, 0.0, "k2").code == "duplicate_id"
    st.book.requeue_first(rnd.pending)  # as a discarded (stale) round does
    st.round = None
    _, res = run_round(st, [A, B])  # TaskTable.of raised "ids must be distinct" here before
    assert replies(res)["t1"].accepted


def test_submit_timeout_boundary_deferral_and_expiry_agree():
    # Only B can make t1 in time; B's rows are missing. The round ends at its deadline: wall 0.5 + 0.5.
    st = make(A, B, submit_timeout=1.0)
    st.submit(submit((11, 0), (12, 0), 3.0, tid="t1"), 0.0, 0.0, "tok")
    _, res = run_round(st, [A, B], wall=0.5, answer={"A"})  # finishes at wall 1.0: waited exactly 1.0
    assert res.deferred == ["t1"] and res.replies == [], res
    assert st.expire_pending(1.0) == [] and [p.task.id for p in st.pending] == ["t1"]  # exactly: still waiting
    out = st.expire_pending(1.0 + 1e-6)
    assert [(tok, rep.code) for tok, rep in out] == [("tok", "busy")] and st.pending == []
    # just past the timeout when its round ends: neither deferred nor left pending, answered
    st2 = make(A, B, submit_timeout=1.0)
    st2.submit(submit((11, 0), (12, 0), 3.0, tid="t2"), 0.0, 0.0, "tok2")
    _, res2 = run_round(st2, [A, B], wall=0.5 + 1e-6, answer={"A"})
    assert res2.deferred == [] and not replies(res2)["t2"].accepted and st2.pending == []


def test_a_token_that_never_registered_vanishes_without_failures():
    st = make(A)
    st.on_alive("ghost", True, 1.0)
    st.on_alive("ghost", False, 2.0)
    assert st.check_unreachable(1e6) == []
    kinds = [e.kind for e in st.drain_events() if e.robot == "ghost"]
    assert "robot_unreachable" not in kinds and "robot_failed" not in kinds, kinds
    assert not st.robots["ghost"].live
    # a registered robot's token that vanishes is still unreachable (not failed at once)
    st.on_alive("A", False, 3.0)
    assert st.robots["A"].unreachable_since == 3.0
