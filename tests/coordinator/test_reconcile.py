"""A restarted coordinator reconciles its ledger with the agents' journals before it plans (issue 11)."""

from __future__ import annotations

from coordinator.records import TaskRec, TaskState
from coordinator.state import CoordinatorState
from shared.model import Task
from shared.msgs_fleet import AgentReport, Availability
from tests.coordinator.helpers import register
from tests.coordinator.test_state import A, B, make, run_round


def ledger_recs() -> list[TaskRec]:
    t1 = Task("t1", (1.0, 0.0), (3.0, 0.0), 20.0)
    t2 = Task("t2", (11.0, 0.0), (13.0, 0.0), 30.0)
    t3 = Task("t3", (2.0, 0.0), (4.0, 0.0), 90.0)
    return [TaskRec(t1, TaskState.PLANNED, "A", {"deliver": 20.0}, plan_id=5),
            TaskRec(t2, TaskState.PICKED, "B", {"deliver": 30.0}, plan_id=5),
            TaskRec(t3, TaskState.PLANNED, "A", {"deliver": 90.0}, plan_id=5)]


def restarted() -> CoordinatorState:
    st = CoordinatorState(None, speed_factor=1.0, initial_delay=0.0, require_heard=True)
    st.restore(ledger_recs())
    return st


def rep(robot, kind, t, task=None, committed=None, replay=False, pose=(0.0, 0.0)):
    return AgentReport(robot, kind, t, pose, task, 5, Availability(pose, t, "active", committed),
                       f"actual={t:.3f}" if kind == "delivered" else "", replay)


def test_no_plan_and_no_robot_planned_before_it_reported_since_start():
    st = restarted()
    for r in (A, B):
        st.on_alive(r.robot, True, 25.0)
        assert st.on_register(r, 25.0) is None
    assert not st.settled() and st.candidates() == []  # registered, but not heard: not plannable
    assert st.begin_round(25.0, 0.0) is None
    # A replays: it delivered t1 at 20.02 while the coordinator was down, then reports its state.
    assert st.on_report(rep("A", "started", 10.0, "t1", replay=True), 25.0) is None
    assert st.on_report(rep("A", "picked", 12.0, "t1", replay=True), 25.0) is None
    assert st.on_report(rep("A", "delivered", 20.02, "t1", replay=True), 25.0) is None
    assert st.tasks["t1"].state == TaskState.DELIVERED and st.tasks["t1"].actual == 20.02
    assert [c.id for c in st.candidates()] == ["A"] and not st.settled()
    # B is still carrying t2: its state report says so; then everyone the ledger names has been heard.
    assert st.on_report(rep("B", "state", 25.0, committed="t2", pose=(12.0, 0.0)), 25.0) is None
    assert st.settled() and st.tasks["t2"].state == TaskState.PICKED and st.robots["B"].committed == "t2"
    rnd = st.begin_round(25.0, 0.0)
    assert rnd is not None and [t.id for t in rnd.tasks] == ["t3"]  # t1 done, t2 committed: only t3 open
    assert rnd.request.robots["B"].committed == "t2"


def test_replayed_facts_already_known_are_quiet_and_change_nothing():
    st = make(A, B)
    from tests.coordinator.helpers import submit
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    run_round(st, [A, B])
    holder = st.tasks["t1"].robot
    other = "B" if holder == "A" else "A"
    for kind, t in (("started", 1.0), ("picked", 2.0), ("delivered", 20.0)):
        assert st.on_report(rep(holder, kind, t, "t1"), t) is None
    st.drain_events()
    for kind, t in (("started", 1.0), ("picked", 2.0), ("delivered", 20.0), ("released", 2.0)):
        assert st.on_report(rep(holder, kind, t, "t1", replay=True), 30.0) is None
        assert st.on_report(rep(other, kind, t, "t1", replay=True), 30.0) is None  # another's old history
    assert st.tasks["t1"].state == TaskState.DELIVERED and st.tasks["t1"].robot == holder
    assert [e.kind for e in st.drain_events() if e.kind in ("bad_message", "delivered", "reconciled")] == []


def test_the_robots_delivery_report_wins_over_a_presumed_failure():
    st = make(A)
    from tests.coordinator.helpers import submit
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    run_round(st, [A])
    assert st.check_overdue(40.0) == ["t1"] and st.tasks["t1"].code == "overdue"
    assert st.on_report(rep("A", "delivered", 20.1, "t1", replay=True), 41.0) is None
    rec = st.tasks["t1"]
    assert rec.state == TaskState.DELIVERED and rec.actual == 20.1 and rec.code == "" and rec.robot == "A"
    # A real failure reported by the agent itself is not presumed: a later delivery claim is refused.
    st.submit(submit((1, 0), (3, 0), 60.0, tid="t2"), 41.0, 0.0, "tok")
    run_round(st, [A], now=41.0)
    assert st.on_report(rep("A", "failed", 45.0, "t2"), 45.0) is None
    assert "already failed" in st.on_report(rep("A", "delivered", 60.0, "t2"), 61.0)


def test_a_lost_robot_is_planned_again_only_after_it_reports():
    st = CoordinatorState(None, speed_factor=1.0, initial_delay=0.0, require_heard=True)
    reg = register("A")
    st.on_alive("A", True, 0.0)
    st.on_register(reg, 0.0)
    st.on_report(rep("A", "state", 0.0), 0.0)
    assert [c.id for c in st.candidates()] == ["A"]
    st.on_alive("A", False, 1.0)
    st.on_alive("A", True, 2.0)
    assert st.candidates() == []
    st.on_report(rep("A", "state", 2.5), 2.5)
    assert [c.id for c in st.candidates()] == ["A"]


def test_a_replay_for_another_task_of_the_same_id_or_an_unknown_one_changes_nothing():
    st = make(A)
    from tests.coordinator.helpers import submit
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    run_round(st, [A])
    stale = AgentReport("A", "delivered", 420.0, (3.0, 0.0), "t1", 1, None, "actual=420.000", True, 421.0)
    assert st.on_report(stale, 5.0) is None and st.tasks["t1"].state == TaskState.PLANNED
    gone = AgentReport("A", "delivered", 9.0, (3.0, 0.0), "zz", 1, None, "actual=9.000", True, 9.0)
    assert st.on_report(gone, 5.0) is None and "zz" not in st.tasks
    same = AgentReport("A", "delivered", 20.0, (3.0, 0.0), "t1", 1, None, "actual=20.000", True, 20.0)
    assert st.on_report(same, 21.0) is None and st.tasks["t1"].state == TaskState.DELIVERED


def test_a_task_taken_from_an_unreachable_robot_that_no_one_else_could_do_is_its_own_if_it_delivers():
    """Found by the chaos run (a link cut between the coordinator's site and the robots'): r1 had started c033,
    its pick-up report was lost in the cut, the coordinator took the task back ("unreachable before loading
    it"), no other robot could make it ("no longer feasible"), while r1, which had only lost the coordinator,
    picked it and delivered on time; its replayed delivery was refused ("already failed")."""
    from tests.coordinator.helpers import submit

    far = register("C", (80.0, 0.0))
    st = make(A, far)
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    run_round(st, [A, far])
    assert st.tasks["t1"].robot == "A"
    assert st.on_report(rep("A", "started", 0.5, "t1"), 0.5) is None
    st.on_alive("A", False, 2.0)
    assert st.tasks["t1"].state == TaskState.ACCEPTED  # taken back: not loaded as far as the record knows
    run_round(st, [far], now=2.0, wall=1.0)
    rec = st.tasks["t1"]
    assert rec.state == TaskState.FAILED and "no longer feasible" in rec.reason, rec
    st.on_alive("A", True, 21.0)
    for kind, t in (("started", 0.5), ("picked", 3.0), ("delivered", 20.05)):
        assert st.on_report(rep("A", kind, t, "t1", replay=True), 21.0) is None, kind
    assert rec.state == TaskState.DELIVERED and rec.robot == "A" and rec.actual == 20.05 and rec.code == ""
    # Another robot's claim on a failure that was not presumed for it is still refused.
    st.submit(submit((1, 0), (3, 0), 60.0, tid="t2"), 21.0, 0.0, "tok")
    run_round(st, [A, far], now=21.0, wall=2.0)
    assert st.on_report(rep("A", "failed", 25.0, "t2"), 25.0) is None
    assert "already failed" in st.on_report(rep("C", "delivered", 60.0, "t2"), 61.0)
