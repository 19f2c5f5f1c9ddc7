"""coordinator/controls.py driven directly on a coordinator state (no Zenoh): cancel before its pick-up, refused
once picked or ended, decommission then recommission, clear only a failed robot; and the ledger's controls
table (recorded, kept across a reopen)."""

from __future__ import annotations

from coordinator import controls
from coordinator.ledger import Ledger
from coordinator.records import TaskState, Trigger
from shared.model import Mode
from shared.msgs_fleet import AgentReport, ControlAction, ControlCode, EventKind, ReportKind
from tests.coordinator.helpers import register, submit
from tests.coordinator.test_state import A, B, chain_of, make, run_round


def planned_two():
    """A and B, A planned t1 then t2 (both near A), B idle."""
    st = make(A, B)
    st.submit(submit((1, 0), (2, 0), 30.0, tid="t1"), 0.0, 0.0, 1)  # late enough for B (10 m away) too
    st.submit(submit((2, 0), (3, 0), 45.0, tid="t2"), 0.0, 0.0, 2)
    _, res = run_round(st, [A, B])
    assert chain_of(res, "A") == ["t1", "t2"]
    st.drain_events()
    st.triggers.clear()
    return st


def kinds(st):
    return [(e.kind, e.robot, e.task) for e in st.drain_events()]


def cancel(st, tid, now=1.0):
    return controls.cancel(tid, now, st.book, st.registry, st.out, [])


def test_cancel_a_planned_task_drops_it_and_replans():
    st = planned_two()
    res = cancel(st, "t2")
    assert res.ok and res.action == ControlAction.CANCEL and res.code == ControlCode.NONE
    assert "cancelled (planned)" in res.reason and res.detail == {"was": "planned"}  # not A's head: no release
    assert st.tasks["t2"].state == TaskState.CANCELLED and "operator" in st.tasks["t2"].reason
    assert st.robots["A"].chain == ["t1"] and "A" not in st.registry.releases
    assert Trigger.OPERATOR in st.triggers
    assert (EventKind.TASK_CANCELLED, "A", "t2") in kinds(st)
    # the next round no longer plans it
    _, res2 = run_round(st, [A, B], now=1.0, wall=1.0)
    assert "t2" not in chain_of(res2, "A") + chain_of(res2, "B")


def test_cancel_a_started_task_releases_its_robot():
    st = planned_two()
    st.on_report(AgentReport("A", ReportKind.STARTED, 0.5, (0, 0), "t1"), 0.5)
    assert st.tasks["t1"].state == TaskState.STARTED
    res = cancel(st, "t1")
    assert res.ok and res.detail == {"was": "started", "released": "A"}
    assert st.registry.releases == {"A": "t1"} and st.robots["A"].committed is None
    assert st.tasks["t1"].state == TaskState.CANCELLED


def test_cancel_after_pick_up_is_refused_and_changes_nothing():
    st = planned_two()
    st.on_report(AgentReport("A", ReportKind.STARTED, 0.5, (0, 0), "t1"), 0.5)
    st.on_report(AgentReport("A", ReportKind.PICKED, 1.0, (1, 0), "t1"), 1.0)
    st.drain_events()
    res = cancel(st, "t1", 1.5)
    assert not res.ok and res.code == ControlCode.PICKED and "on board A" in res.reason
    assert st.tasks["t1"].state == TaskState.PICKED and st.robots["A"].committed == "t1"
    assert not st.registry.releases and Trigger.OPERATOR not in st.triggers
    evs = st.drain_events()
    assert [e.kind for e in evs] == [EventKind.CONTROL_REFUSED] and evs[0].data["code"] == "picked"


def test_cancel_of_an_ended_or_unknown_or_undecided_task_is_refused():
    st = planned_two()
    assert cancel(st, "t2").ok
    again = cancel(st, "t2")
    assert not again.ok and again.code == ControlCode.ENDED and "cancelled" in again.reason
    st.on_report(AgentReport("A", ReportKind.STARTED, 0.5, (0, 0), "t1"), 0.5)
    st.on_report(AgentReport("A", ReportKind.PICKED, 1.0, (1, 0), "t1"), 1.0)
    st.on_report(AgentReport("A", ReportKind.DELIVERED, 29.0, (2, 0), "t1", detail="actual=29.0"), 29.0)
    assert st.tasks["t1"].state in (TaskState.DELIVERED, TaskState.LATE)
    done = cancel(st, "t1", 29.5)
    assert not done.ok and done.code == ControlCode.ENDED
    assert cancel(st, "nope").code == ControlCode.NOT_FOUND
    st.submit(submit((1, 0), (2, 0), 90.0, tid="t9"), 29.5, 1.0, 9)  # waits for a plan
    assert cancel(st, "t9", 29.6).code == ControlCode.PENDING


def test_decommission_replans_its_tasks_then_recommission_takes_work_again():
    st = planned_two()
    st.on_report(AgentReport("A", ReportKind.STARTED, 0.5, (0, 0), "t1"), 0.5)
    st.drain_events()
    res = controls.decommission("A", 1.0, st.book, st.registry, st.out)
    assert res.ok and sorted(res.detail["replanned"]) == ["t1", "t2"] and res.detail["keeps"] == ""
    a = st.robots["A"]
    assert a.decommissioned and not a.candidate and a.chain == [] and a.committed is None
    assert st.registry.releases == {"A": "t1"}  # it gives up the started one
    assert all(st.tasks[t].state == TaskState.ACCEPTED and st.tasks[t].robot is None for t in ("t1", "t2"))
    ev = kinds(st)
    assert (EventKind.ROBOT_DECOMMISSIONED, "A", None) in ev and (EventKind.TASK_REOPENED, "A", "t2") in ev
    again = controls.decommission("A", 1.1, st.book, st.registry, st.out)
    assert not again.ok and again.code == ControlCode.ALREADY
    # the next round plans both on B only
    st.on_report(AgentReport("A", ReportKind.RELEASED, 1.2, (0.5, 0), "t1"), 1.2)
    _, res2 = run_round(st, [A, B], now=1.5, wall=1.0)
    assert sorted(chain_of(res2, "B")) == ["t1", "t2"] and "A" not in res2.assignment.first
    back = controls.recommission("A", 2.0, st.registry, st.out)
    assert back.ok and not st.robots["A"].decommissioned and st.robots["A"].candidate
    assert (EventKind.ROBOT_RECOMMISSIONED, "A", None) in kinds(st)
    assert controls.recommission("A", 2.1, st.registry, st.out).code == ControlCode.ALREADY
    assert controls.recommission("Z", 2.1, st.registry, st.out).code == ControlCode.NOT_FOUND
    assert controls.decommission("Z", 2.1, st.book, st.registry, st.out).code == ControlCode.NOT_FOUND


def test_decommission_keeps_the_item_on_board():
    st = planned_two()
    st.on_report(AgentReport("A", ReportKind.STARTED, 0.5, (0, 0), "t1"), 0.5)
    st.on_report(AgentReport("A", ReportKind.PICKED, 1.0, (1, 0), "t1"), 1.0)
    res = controls.decommission("A", 1.5, st.book, st.registry, st.out)
    assert res.ok and res.detail == {"replanned": ["t2"], "keeps": "t1"} and "delivers t1" in res.reason
    assert st.tasks["t1"].state == TaskState.PICKED and st.robots["A"].committed == "t1"
    assert "A" not in st.registry.releases


def test_clear_only_a_failed_robot():
    st = make(A, B, register("C", (5, 5)))
    live = controls.clear("B", 1.0, st.registry, st.out)
    assert not live.ok and live.code == ControlCode.NOT_FAILED and "B" in st.robots
    assert controls.clear("Z", 1.0, st.registry, st.out).code == ControlCode.NOT_FOUND
    st.on_alive("B", False, 2.0)
    assert st.robots["B"].mode == Mode.FAILED
    st.drain_events()
    done = controls.clear("B", 3.0, st.registry, st.out)
    assert done.ok and "B" not in st.robots
    assert (EventKind.ROBOT_CLEARED, "B", None) in kinds(st)
    assert controls.clear("B", 3.1, st.registry, st.out).code == ControlCode.NOT_FOUND


def test_ledger_records_controls_and_keeps_them_across_a_reopen(tmp_path):
    path = tmp_path / "ledger.sqlite"
    led = Ledger(path)
    led.record_control("cancel", "t1", True, "", "task t1 cancelled (planned)", 3.0)
    led.record_control("decommission", "r2", False, "already", "robot r2 is decommissioned already", 4.0)
    assert led.controls() == [("cancel", "t1", True, "", "task t1 cancelled (planned)"),
                              ("decommission", "r2", False, "already", "robot r2 is decommissioned already")]
    led.close()
    again = Ledger(path)
    try:
        got = again.controls()
        assert [c[:3] for c in got] == [("cancel", "t1", True), ("decommission", "r2", False)]
        again.record_control("clear", "r3", True, "", "cleared", 5.0)
        assert [c[0] for c in again.controls()] == ["cancel", "decommission", "clear"]
    finally:
        again.close()
