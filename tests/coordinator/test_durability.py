"""Durability before acknowledgement, idempotent retries, the horizon and the decoders' bounds (issue 11)."""

from __future__ import annotations

import time

import msgpack
import pytest

from coordinator.ledger import Ledger
from coordinator.service import Config, Query, Service, Topic
from shared.clock import WorldClock
from shared.errors import WireError
from shared.wire import MAX_ITEMS, MAX_MESSAGE_BYTES, MAX_STR_LEN, decode
from tests.coordinator.helpers import agent_rows, submit
from tests.coordinator.test_service_hold import FakeQuery, Pub
from tests.coordinator.test_state import A, B, make, replies, run_round


class RecordingLedger(Ledger):
    """An in-memory ledger that logs each save into a shared log (to check it comes before the reply)."""

    def __init__(self, log: list, fail: bool = False) -> None:
        super().__init__(":memory:")
        self.log, self.fail = log, fail

    def save(self, recs) -> None:
        if self.fail:
            raise OSError("disk full")
        super().save(recs)
        self.log.append(("saved", sorted(r.task.id for r in recs)))


class LoggingQuery(FakeQuery):
    def __init__(self, log: list) -> None:
        super().__init__()
        self.log = log

    def reply(self, key, data) -> None:
        super().reply(key, data)
        self.log.append(("reply", self.replies[-1].task))


def service(st, ledger):
    clock = WorldClock()
    clock.update(5.0, 0.0)
    svc = Service(Config(ledger=":memory:", world=False), None, st, ledger, clock)
    for name in ("request", "assign", "events", "hold"):
        setattr(svc, f"pub_{name}", Pub(name, []))
    return svc


def plan_once(svc, st, regs):
    svc.tick()
    req = st.round.request
    for rid in req.robots:
        assert st.add_rows(agent_rows(req, regs[rid]), time.monotonic()) is None
    svc.tick()


def test_file_ledger_runs_in_wal_mode_with_synchronous_full(tmp_path):
    led = Ledger(tmp_path / "l.sqlite")
    assert str(led.pragma("journal_mode")).lower() == "wal"
    assert led.pragma("synchronous") == 2  # FULL: each commit is fsync'd before save() returns
    led.close()


def test_accepted_reply_goes_out_only_after_the_ledger_write():
    log: list = []
    st = make(A, B)
    svc = service(st, RecordingLedger(log))
    q = LoggingQuery(log)
    assert st.submit(submit((1, 0), (3, 0), 40.0, tid="t1"), 5.0, time.monotonic(), Query(Topic.SUBMIT, q)) is None
    plan_once(svc, st, {"A": A, "B": B})
    assert q.replies and q.replies[0].accepted
    assert ("saved", ["t1"]) in log and log.index(("saved", ["t1"])) < log.index(("reply", "t1")), log


def test_a_failed_ledger_write_never_answers_accepted():
    log: list = []
    st = make(A, B)
    svc = service(st, RecordingLedger(log, fail=True))
    q = LoggingQuery(log)
    st.submit(submit((1, 0), (3, 0), 40.0, tid="t1"), 5.0, time.monotonic(), Query(Topic.SUBMIT, q))
    plan_once(svc, st, {"A": A, "B": B})
    assert q.replies and not q.replies[0].accepted and q.replies[0].code == "busy"
    assert "ledger" in q.replies[0].reason
    assert "t1" in st._dirty  # kept for the next write


def test_identical_retry_after_the_delivery_time_repeats_the_original_answer():
    st = make(A)
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    run_round(st, [A])
    late = st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 50.0, 0.0, "again")  # after its delivery time
    assert late is not None and late.accepted and late.robot == "A" and late.task == "t1"
    other = st.submit(submit((1, 0), (3, 0), 21.0, tid="t1"), 50.0, 0.0, "changed")
    assert other is not None and not other.accepted and other.code == "invalid"  # a different task: judged anew


def test_identical_retry_of_a_rejected_task_repeats_the_rejection():
    st = make(A)
    st.submit(submit((1, 0), (3, 0), 20.0, skills=["cold"], tid="t1"), 0.0, 0.0, "tok")
    first = replies(run_round(st, [A])[1])["t1"]
    again = st.submit(submit((1, 0), (3, 0), 20.0, skills=["cold"], tid="t1"), 1.0, 0.0, "tok2")
    assert again is not None and not again.accepted and again.code == first.code and again.reason == first.reason


@pytest.mark.parametrize("t,relative", [(1e12, True), (3601.0, True), (4000.0, False)])
def test_delivery_beyond_the_horizon_is_refused_with_a_reason(t, relative):
    st = make(A)
    rep = st.submit(submit((1, 0), (3, 0), t, tid="far", relative=relative), 0.0, 0.0, "tok")
    assert rep is not None and not rep.accepted and rep.code == "invalid" and "horizon of 3600" in rep.reason
    assert st.pending == [] and "far" not in st.tasks


def test_horizon_is_configurable():
    st = make(A, horizon=10_000.0)
    assert st.submit(submit((1, 0), (3, 0), 4000.0, tid="ok"), 0.0, 0.0, "tok") is None


@pytest.mark.parametrize("payload", [
    msgpack.packb({"v": 1, "kind": "error", "body": {"reason": "x" * (MAX_STR_LEN + 1)}}),
    msgpack.packb({"v": 1, "kind": "error", "body": {"reason": [0] * (MAX_ITEMS + 1)}}),
    b"\x00" * (MAX_MESSAGE_BYTES + 1),
])
def test_decoder_bounds_sizes_and_lengths(payload):
    with pytest.raises(WireError, match="limit|exceeds"):
        decode(payload)


def test_input_before_the_world_clock_waits_for_it_so_no_event_is_stamped_zero():
    from coordinator.service import Alive
    from coordinator.state import CoordinatorState
    from tests.coordinator.helpers import register

    st = CoordinatorState(None, initial_delay=0.0)
    clock = WorldClock()
    svc = Service(Config(ledger=":memory:"), None, st, Ledger(":memory:"), clock)
    log: list = []
    for name in ("request", "assign", "events", "hold"):
        setattr(svc, f"pub_{name}", Pub(name, log))
    svc.handle(Alive("A", True))
    svc.handle(sample_of(register("A")))
    svc.tick()
    assert st.robots == {} and svc._held
    clock.update(120.0, 0.0)
    svc.tick()
    assert st.robots["A"].candidate
    joined = [m for k, m in log if k == "events" and m.kind == "robot_joined"]
    assert joined and all(ev.t == 120.0 for ev in joined), joined


def sample_of(msg):
    from coordinator.service import Sample
    from shared.keys import DEFAULT_NS, Keys
    from shared.msgs_fleet import AgentReport, Register
    from shared.wire import encode

    k = Keys(DEFAULT_NS)
    if isinstance(msg, Register):
        return Sample(Topic.REGISTER, k.agent_register(msg.robot), encode(msg))
    assert isinstance(msg, AgentReport)
    return Sample(Topic.REPORT, k.agent_report(msg.robot), encode(msg))


def test_a_report_from_a_live_agent_before_its_register_asks_for_it_and_is_no_bad_message():
    from coordinator.service import Alive
    from coordinator.state import CoordinatorState
    from shared.msgs_fleet import AgentReport

    st = CoordinatorState(None, initial_delay=0.0)
    svc = service(st, Ledger(":memory:"))
    log: list = []
    for name in ("request", "assign", "events", "hold"):
        setattr(svc, f"pub_{name}", Pub(name, log))
    svc._hello_wall = -10.0
    svc.handle(Alive("A", True))
    log.clear()
    svc._hello_wall = -10.0
    svc.handle(sample_of(AgentReport("A", "state", 5.0, (0.0, 0.0))))
    svc.flush()
    assert any(type(m).__name__ == "Hello" for k, m in log if k == "request"), log
    assert not [m for k, m in log if k == "events" and m.kind == "bad_message"]
    # A report from a robot that never registers is a bad message once the wait is over, naming it.
    svc.handle(sample_of(AgentReport("Z", "state", 5.0, (0.0, 0.0))))
    svc.expire_early(time.monotonic())
    svc.flush()
    assert not [m for k, m in log if k == "events" and m.kind == "bad_message"]
    svc.expire_early(time.monotonic() + svc.UNREGISTERED_WAIT + 1.0)
    svc.flush()
    bad = [m for k, m in log if k == "events" and m.kind == "bad_message"]
    assert any(ev.robot == "Z" and "'Z'" in ev.detail and "never registered" in ev.detail for ev in bad), bad


def test_a_journal_replay_that_overtakes_the_register_is_taken_once_it_registers():
    from coordinator.state import CoordinatorState
    from shared.msgs_fleet import AgentReport
    from tests.coordinator.helpers import register

    st = CoordinatorState(None, initial_delay=0.0, require_heard=True)
    st.restore(__import__("tests.coordinator.test_reconcile", fromlist=["x"]).ledger_recs())
    svc = service(st, Ledger(":memory:"))
    svc.handle(sample_of(AgentReport("A", "delivered", 20.0, (3.0, 0.0), "t1", 5, None, "actual=20.000", True, 20.0)))
    svc.handle(sample_of(AgentReport("A", "state", 25.0, (3.0, 0.0))))
    assert st.tasks["t1"].state.value == "accepted" and "A" in svc._early
    svc.handle(sample_of(register("A")))
    assert st.tasks["t1"].state.value == "delivered" and st.tasks["t1"].actual == 20.0
    assert st.robots["A"].heard and "A" not in svc._early
