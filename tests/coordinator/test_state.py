"""The coordinator's state machine without Zenoh: rounds, shards, reports, failures, rejoin, t_ref."""

from __future__ import annotations

import pytest

from coordinator.records import COMMITTED, TaskRec, TaskState, Trigger
from coordinator.state import CoordinatorState
from shared.model import Mode, Task
from shared.msgs_fleet import AgentReport, Availability, ReportKind, chain_from_links
from shared.plan import RejectCode
from tests.coordinator.helpers import agent_rows, register, submit


def make(*regs, **kw):
    kw.setdefault("initial_delay", 0.0)
    st = CoordinatorState(None, speed_factor=1.0, row_deadline=0.5, **kw)
    for r in regs:
        st.on_alive(r.robot, True, 0.0)
        assert st.on_register(r, 0.0) is None
    return st


def run_round(st, regs, now=0.0, wall=0.0, answer=None):
    """One full round; `answer` limits which agents reply (default: all candidates)."""
    rnd = st.begin_round(now, wall)
    assert rnd is not None
    by_id = {r.robot: r for r in regs}
    for rid in rnd.request.robots:
        if answer is None or rid in answer:
            assert st.add_rows(agent_rows(rnd.request, by_id[rid]), wall) is None
    wall_done = wall if st.round_ready(wall) else rnd.deadline_wall
    assert st.round_ready(wall_done)
    return rnd, st.finish_round(now, wall_done)


def replies(res):
    return {rep.task: rep for _, rep in res.replies}


A = register("A", (0, 0))
B = register("B", (10, 0))


def test_feasible_task_is_accepted_with_robot_and_times():
    st = make(A, B)
    assert st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok") is None
    rnd, res = run_round(st, [A, B])
    rep = replies(res)["t1"]
    assert rep.accepted and rep.robot == "A"
    assert rep.planned["deliver"] == 20.0 and rep.planned["arrive_pickup"] == pytest.approx(1.0)
    assert res.assignment.first == {"A": "t1"} and res.assignment.plan_id == rnd.plan_id
    assert st.tasks["t1"].state == TaskState.PLANNED
    assert [ev.kind for ev in st.drain_events()].count("task_accepted") == 1


def test_missing_skill_is_rejected_naming_the_skill():
    st = make(A, B)
    st.submit(submit((1, 0), (3, 0), 20.0, skills=["cold"], tid="t1"), 0.0, 0.0, "tok")
    _, res = run_round(st, [A, B])
    rep = replies(res)["t1"]
    assert not rep.accepted and rep.code == RejectCode.MISSING_SKILL.value and "cold" in rep.reason
    assert st.tasks["t1"].state == TaskState.REJECTED


def test_invalid_and_past_tasks_are_answered_at_once():
    st = make(A)
    rep = st.submit(submit((1, 0), (3, 0), -5.0, tid="old"), 0.0, 0.0, "tok")
    assert rep is not None and not rep.accepted and rep.code == "invalid" and "not after now" in rep.reason
    assert st.pending == []


def test_duplicate_task_id_is_rejected_and_identical_retry_repeats_the_answer():
    st = make(A)
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    run_round(st, [A])
    dup = st.submit(submit((5, 0), (6, 0), 30.0, tid="t1"), 0.0, 0.0, "tok2")
    assert dup is not None and not dup.accepted and dup.code == "duplicate_id" and "t1" in dup.reason
    same = st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok3")
    assert same is not None and same.accepted and same.robot == "A"
    # Also while the first submission is still pending.
    st.submit(submit((1, 0), (3, 0), 40.0, tid="t2"), 0.0, 0.0, "a")
    dup2 = st.submit(submit((1, 0), (3, 0), 41.0, tid="t2"), 0.0, 0.0, "b")
    assert dup2.code == "duplicate_id"


@pytest.mark.parametrize("sizes,m", [((1,), 7), ((3,), 10), ((2, 3), 11), ((4, 1, 2), 5), ((3,), 2)])
def test_shards_cover_every_row_of_every_class_exactly_once(sizes, m):
    regs = []
    for c, n in enumerate(sizes):
        regs += [register(f"c{c}r{i}", speed=1.0 + c) for i in range(n)]
    classes = {r.robot: make(r).robots[r.robot].robot_class() for r in regs}
    shards = CoordinatorState.shards(classes, m)
    for c, _n in enumerate(sizes):
        members = [r.robot for r in regs if r.robot.startswith(f"c{c}")]
        rows = sorted(k for rid in members for k in shards[rid])
        assert rows == list(range(m))  # every row once
        counts = [len(shards[rid]) for rid in members]
        assert max(counts) - min(counts) <= 1  # round-robin: balanced


def test_missing_agent_is_left_out_and_its_shard_computed_locally():
    st = make(A, B)
    for i in range(4):
        st.submit(submit((2 * i, 1), (2 * i + 1, 1), 30.0 + 10 * i, tid=f"t{i}"), 0.0, 0.0, i)
    rnd, res = run_round(st, [A, B], answer={"A"})
    assert res.missing == ["B"] and res.assignment.missing == ["B"]
    assert res.local_rows == len(rnd.request.shards["B"]) > 0
    assert all(rep.accepted and rep.robot == "A" for rep in replies(res).values())
    assert "B" not in res.assignment.first


def test_stale_and_foreign_rows_are_ignored():
    st = make(A, B)
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    rnd1, _ = run_round(st, [A, B])
    st.submit(submit((1, 1), (3, 1), 40.0, tid="t2"), 0.0, 0.0, "tok")
    rnd2 = st.begin_round(0.0, 1.0)
    old = agent_rows(rnd1.request, A)
    err = st.add_rows(old, 1.0)
    assert err and "stale" in err and st.stale_rows == 1 and "A" not in rnd2.rows
    ghost = agent_rows(rnd2.request, A)
    ghost.robot = "Z"
    assert "not a candidate" in st.add_rows(ghost, 1.0)
    short = agent_rows(rnd2.request, A)
    short.first = short.first[:-1]
    assert "entries" in st.add_rows(short, 1.0)
    assert rnd2.rows == {}


def test_t_ref_projects_the_planning_delay_in_world_time():
    st = make(A, initial_delay=0.2)
    st.submit(submit((1, 0), (3, 0), 50.0, tid="t1"), 10.0, 0.0, "tok")
    rnd = st.begin_round(10.0, 0.0, speed=10.0)
    assert rnd.request.t_ref == pytest.approx(10.0 + 0.2 * 10.0)
    assert rnd.request.robots["A"].time == pytest.approx(12.0)  # idle: available at t_ref
    st.add_rows(agent_rows(rnd.request, A), 0.0)
    st.finish_round(10.0, 0.1)  # took 0.1 s wall: the EWMA moves towards it
    assert 0.1 < st.delay_wall < 0.2
    # A committed robot is available at its delivery point after unloading.
    st.on_report(AgentReport("A", ReportKind.STARTED, 12.0, (0, 0), "t1"), 12.0)
    st.submit(submit((5, 0), (6, 0), 90.0, tid="t2"), 12.0, 1.0, "tok")
    rnd = st.begin_round(12.0, 1.0, speed=10.0)
    av = rnd.request.robots["A"]
    assert av.committed == "t1" and tuple(av.pose) == (3.0, 0.0) and av.time == pytest.approx(50.0)
    assert rnd.request.tasks.ids == ["t2"]  # committed tasks are not planned again


def chain_of(res, rid):
    return chain_from_links(rid, res.assignment.first, res.assignment.next)


def test_failure_reopens_unloaded_tasks_and_fails_the_loaded_one():
    st = make(A, B)
    st.submit(submit((1, 0), (2, 0), 10.0, tid="t1"), 0.0, 0.0, 1)
    st.submit(submit((2, 0), (3, 0), 20.0, tid="t2"), 0.0, 0.0, 2)
    st.submit(submit((3, 0), (4, 0), 30.0, tid="t3"), 0.0, 0.0, 3)
    _, res = run_round(st, [A, B])
    assert chain_of(res, "A") == ["t1", "t2", "t3"]
    st.on_report(AgentReport("A", ReportKind.STARTED, 0.5, (0, 0), "t1"), 0.5)
    st.on_report(AgentReport("A", ReportKind.PICKED, 1.0, (1, 0), "t1"), 1.0)
    st.drain_events()
    st.on_alive("A", False, 2.0)
    t1, t2, t3 = (st.tasks[t] for t in ("t1", "t2", "t3"))
    assert t1.state == TaskState.FAILED and t1.reason == "robot A failed with the item on board"
    assert t2.state == t3.state == TaskState.ACCEPTED and t2.robot is None
    assert st.robots["A"].mode == Mode.FAILED and Trigger.ROBOT_LOST in st.triggers
    kinds = [(e.kind, e.task) for e in st.drain_events()]
    assert ("robot_failed", None) in kinds and ("task_failed", "t1") in kinds
    _, res = run_round(st, [A, B], now=2.0, wall=1.0)
    assert chain_of(res, "B") == ["t2", "t3"] and "A" not in res.assignment.first
    assert st.tasks["t2"].robot == "B"


def test_failure_during_a_round_leaves_the_robot_out():
    st = make(A, B)
    st.submit(submit((1, 0), (2, 0), 30.0, tid="t1"), 0.0, 0.0, 1)
    rnd = st.begin_round(0.0, 0.0)
    st.add_rows(agent_rows(rnd.request, A), 0.0)
    st.on_alive("B", False, 0.1)
    assert st.round_ready(0.1)  # B is no longer awaited
    res = st.finish_round(0.1, 0.1)
    assert replies(res)["t1"].robot == "A" and res.missing == []


def test_restarted_agent_rejoins_as_rest():
    st = make(A, B)
    st.on_alive("A", False, 1.0)
    assert st.robots["A"].mode == Mode.FAILED and not st.robots["A"].candidate
    st.on_alive("A", True, 5.0)
    st.on_register(register("A", (0, 0), mode="active"), 5.0)
    a = st.robots["A"]
    assert a.mode == Mode.REST and a.candidate
    assert any(e.kind == "robot_joined" and "rest" in e.detail for e in st.drain_events())
    # A rest robot is woken only when needed: one task near A, B far away but able.
    st.submit(submit((1, 0), (2, 0), 8.0, tid="t1"), 5.0, 0.0, 1)
    _, res = run_round(st, [A, B], now=5.0)
    assert res.assignment.first == {"A": "t1"} and res.assignment.activated == ["A"]


def test_reports_from_unknown_robots_and_for_unknown_tasks_are_errors():
    st = make(A)
    assert "unknown robot" in st.on_report(AgentReport("Z", ReportKind.IDLE, 0.0, (0, 0)), 0.0)
    assert "unknown task" in st.on_report(AgentReport("A", ReportKind.PICKED, 0.0, (0, 0), "nope"), 0.0)
    with pytest.raises(ValueError, match="report kind 'dance' is not one of"):  # refused on decode already
        AgentReport("A", "dance", 0.0, (0, 0))  # type: ignore[arg-type]  # an unknown kind, on purpose


def test_delivery_on_time_late_and_early():
    st = make(A, tolerance=0.5)
    for i, t in enumerate((10.0, 20.0, 30.0)):
        st.submit(submit((i, 0), (i + 0.5, 0), t, tid=f"t{i}"), 0.0, 0.0, i)
    run_round(st, [A])
    st.triggers.clear()
    for tid in ("t0",):
        st.on_report(AgentReport("A", ReportKind.STARTED, 1.0, (0, 0), tid), 1.0)
        st.on_report(AgentReport("A", ReportKind.PICKED, 2.0, (0, 0), tid), 2.0)
        st.on_report(AgentReport("A", ReportKind.DELIVERED, 10.2, (0.5, 0), tid), 10.2)
    assert st.tasks["t0"].state == TaskState.DELIVERED and st.tasks["t0"].actual == 10.2
    assert not st.triggers  # within tolerance: no replan
    st.on_report(AgentReport("A", ReportKind.STARTED, 11.0, (0.5, 0), "t1"), 11.0)
    st.on_report(AgentReport("A", ReportKind.DELIVERED, 21.5, (1.5, 0), "t1"), 21.5)
    assert st.tasks["t1"].state == TaskState.LATE and Trigger.DELIVERY_OFF_PLAN in st.triggers
    st.triggers.clear()
    st.on_report(AgentReport("A", ReportKind.STARTED, 22.0, (1.5, 0), "t2"), 22.0)
    st.on_report(AgentReport("A", ReportKind.DELIVERED, 28.0, (2.5, 0), "t2"), 28.0)
    assert st.tasks["t2"].state == TaskState.DELIVERED and Trigger.DELIVERY_OFF_PLAN in st.triggers
    kinds = [e.kind for e in st.drain_events()]
    assert kinds.count("delivered") == 2 and kinds.count("late") == 1


def test_a_new_task_never_displaces_an_accepted_one():
    st = make(A)
    st.submit(submit((10, 0), (11, 0), 12.0, tid="old"), 0.0, 0.0, 1)
    assert replies(run_round(st, [A])[1])["old"].accepted
    # Same time window far away: A cannot do both; the new one is refused, the old one stays.
    st.submit(submit((-10, 0), (-11, 0), 12.0, tid="new"), 0.0, 0.0, 2)
    _, res = run_round(st, [A])
    rep = replies(res)["new"]
    assert not rep.accepted and rep.code == RejectCode.FLEET_BUSY.value
    assert st.tasks["old"].state == TaskState.PLANNED and res.assignment.first == {"A": "old"}


def test_accepted_task_that_becomes_impossible_fails_with_the_reason():
    far = register("B", (100, 0))
    st = make(A, far)
    st.submit(submit((5, 0), (6, 0), 8.0, tid="t1"), 0.0, 0.0, 1)
    assert replies(run_round(st, [A, far])[1])["t1"].robot == "A"
    st.drain_events()
    st.on_alive("A", False, 1.0)  # B is far too far away to make it by t=8
    run_round(st, [A, far], now=1.0)
    rec = st.tasks["t1"]
    assert rec.state == TaskState.FAILED and "no longer feasible" in rec.reason and "B" in rec.reason
    assert any(e.kind == "task_failed" and e.task == "t1" for e in st.drain_events())


def test_without_any_robot_accepted_tasks_wait_and_submissions_are_told_why():
    st = make(A)
    st.submit(submit((5, 0), (6, 0), 80.0, tid="t1"), 0.0, 0.0, 1)
    run_round(st, [A])
    st.on_alive("A", False, 1.0)
    st.submit(submit((5, 0), (6, 0), 90.0, tid="t2"), 1.0, 0.0, 2)
    _, res = run_round(st, [], now=1.0)
    assert st.tasks["t1"].state == TaskState.ACCEPTED and st.tasks["t1"].reason == "waiting for a robot"
    rep = replies(res)["t2"]
    assert not rep.accepted and rep.code == "no_robots" and "no robot is available" in rep.reason
    st.on_alive("A", True, 2.0)  # back (as rest): the waiting task is planned again
    _, res = run_round(st, [A], now=2.0)
    assert st.tasks["t1"].state == TaskState.PLANNED and res.assignment.first == {"A": "t1"}


def test_plan_is_discarded_when_a_task_was_committed_elsewhere_meanwhile():
    st = make(A, B)
    st.submit(submit((1, 0), (2, 0), 30.0, tid="t1"), 0.0, 0.0, 1)
    run_round(st, [A, B])  # planned for A
    st.submit(submit((9, 1), (9, 2), 40.0, tid="t2"), 0.0, 0.0, 2)
    rnd = st.begin_round(0.0, 0.0)
    for reg in (A, B):
        st.add_rows(agent_rows(rnd.request, reg), 0.0)
    st.on_report(AgentReport("B", ReportKind.STARTED, 0.1, (10, 0), "t1"), 0.1)  # B took it (agent's truth)
    res = st.finish_round(0.1, 0.1)
    assert res.discarded and st.tasks["t1"].state in COMMITTED and st.tasks["t1"].robot == "B"
    assert [p.task.id for p in st.pending] == ["t2"] and Trigger.STALE_PLAN in st.triggers
    _, res = run_round(st, [A, B], now=0.2, wall=0.2)
    assert replies(res)["t2"].accepted


def test_own_first_task_started_during_round_is_spliced_off():
    st = make(A)
    st.submit(submit((1, 0), (2, 0), 10.0, tid="t1"), 0.0, 0.0, 1)
    st.submit(submit((2, 0), (3, 0), 20.0, tid="t2"), 0.0, 0.0, 2)
    run_round(st, [A])
    st.submit(submit((3, 0), (4, 0), 30.0, tid="t3"), 0.0, 0.0, 3)
    rnd = st.begin_round(0.0, 0.0)
    st.add_rows(agent_rows(rnd.request, A), 0.0)
    st.on_report(AgentReport("A", ReportKind.STARTED, 0.0, (0, 0), "t1"), 0.0)
    res = st.finish_round(0.0, 0.0)
    assert not res.discarded and res.assignment.first == {"A": "t2"} and res.assignment.next == {"t2": "t3"}
    assert st.tasks["t1"].state == TaskState.STARTED and st.robots["A"].chain == ["t2", "t3"]


def test_conflict_report_commits_the_agents_task_and_replans():
    st = make(A, B)
    st.submit(submit((1, 0), (2, 0), 30.0, tid="t1"), 0.0, 0.0, 1)
    run_round(st, [A, B])
    st.triggers.clear()
    err = st.on_report(AgentReport("B", ReportKind.CONFLICT, 1.0, (10, 0), "t1",
                                   availability=Availability((2, 0), 30.0, Mode.ACTIVE, "t1")), 1.0)
    assert err is None and st.tasks["t1"].robot == "B" and st.tasks["t1"].state == TaskState.STARTED
    assert Trigger.CONFLICT in st.triggers and st.robots["A"].chain == []


def test_a_raced_start_names_the_winner_in_the_next_assignment_and_the_release_is_accepted():
    st = make(A, B)
    st.submit(submit((1, 0), (2, 0), 30.0, tid="t1"), 0.0, 0.0, 1)
    run_round(st, [A, B])
    assert st.tasks["t1"].robot == "A"
    # A started t1 under the first plan; B (under a plan made before A's report) started it too
    assert st.on_report(AgentReport("A", ReportKind.STARTED, 1.0, (0, 0), "t1"), 1.0) is None
    err = st.on_report(AgentReport("B", ReportKind.STATE, 1.1, (10, 0), None,
                                   availability=Availability((2, 0), 30.0, Mode.ACTIVE, "t1")), 1.1)
    assert err is not None and "committed to A" in err and st.tasks["t1"].robot == "A"
    _, res = run_round(st, [A, B], now=1.2, wall=1.2)
    assert res.assignment.committed == {"A": "t1"}  # B learns that A holds it, and gives it up
    assert st.on_report(AgentReport("B", ReportKind.RELEASED, 1.3, (10, 0), "t1", detail="committed to A"), 1.3) is None
    assert st.tasks["t1"].robot == "A" and st.tasks["t1"].state == TaskState.STARTED
    assert "released" in [ev.kind for ev in st.drain_events()]


def test_a_round_that_every_agent_misses_is_retried_and_its_tasks_stay_accepted():
    # e.g. the map changed between the request and the rows: every row is for the old version
    st = make(A, B)
    for i, x in enumerate((1, 2)):
        st.submit(submit((x, 0), (3, 0), 100.0 + i, tid=f"t{i}"), 0.0, 0.0, i)
    run_round(st, [A, B])
    assert {st.tasks[t].state for t in ("t0", "t1")} == {TaskState.PLANNED}
    st.triggers.add(Trigger.MAP_CHANGE)
    for k in range(st.retry_limit):
        _, res = run_round(st, [A, B], now=1.0 + k, wall=10.0 + k, answer=set())
        assert {st.tasks[t].state for t in ("t0", "t1")} == {TaskState.ACCEPTED}
        assert Trigger.RETRY in st.triggers, f"no retry after missed round {k + 1}"
    _, res = run_round(st, [A, B], now=5.0, wall=20.0, answer=set())
    assert not st.wants_round()  # bounded: the next trigger (or check_overdue) takes them from here
    st.triggers.add(Trigger.ROBOT_JOINED)
    _, res = run_round(st, [A, B], now=6.0, wall=30.0)
    assert {st.tasks[t].state for t in ("t0", "t1")} == {TaskState.PLANNED}


def _rep(rid, kind, t, task=None, pose=(0, 0)):
    return AgentReport(rid, kind, t, pose, task)


def test_utilisation_counts_a_robot_from_its_first_start_to_its_last_unloading_end():
    st = make(A, B)  # both registered active at t=0, with nothing to do: not active yet
    st.submit(submit((1, 0), (3, 0), 10.0, tid="t1", unload=2.0), 0.0, 0.0, 1)
    st.submit(submit((11, 0), (13, 0), 12.0, tid="t2"), 0.0, 0.0, 2)
    run_round(st, [A, B])
    assert st.tasks["t1"].robot == "A" and st.tasks["t2"].robot == "B"
    assert st.on_report(_rep("A", "started", 2.0, "t1"), 2.0) is None
    assert st.on_report(_rep("B", "started", 4.0, "t2"), 4.0) is None
    assert st.on_report(_rep("A", "delivered", 10.0, "t1", (3, 0)), 10.0) is None
    # A drives to its charger and reports resting much later: still inactive since 12 (10 + unload 2)
    assert st.on_report(_rep("A", "state", 11.0), 11.0) is None
    assert st.status(11.0).robots["A"].working and not st.status(12.5).robots["A"].working
    st.on_alive("B", False, 20.0)  # B fails at 20 (t2 on board): inactive from then on
    assert st.on_report(_rep("A", "resting", 25.0), 25.0) is None
    s = st.status(30.0).utilisation
    assert s.robot_active_seconds == {"A": 10.0, "B": 16.0}
    # 0-2: none, 2-4: A, 4-12: A and B, 12-20: B, 20-30: none
    assert s.seconds_by_active == {"0": 12.0, "1": 10.0, "2": 8.0}


def test_restore_reopens_planned_and_reconciles_absent_robots():
    def rec(tid, state, robot=None):
        return TaskRec(Task(tid, (0, 0), (1, 0), 50.0), state, robot)

    st = CoordinatorState(None)
    st.restore([rec("p", TaskState.PLANNED, "A"), rec("s", TaskState.STARTED, "A"),
                rec("k", TaskState.PICKED, "B"), rec("d", TaskState.DELIVERED, "A")])
    assert st.tasks["p"].state == TaskState.ACCEPTED and Trigger.STARTUP in st.triggers
    st.on_alive("A", True, 1.0)
    st.on_register(register("A"), 1.0)
    st.reconcile_absent(3.0)  # B never came back
    assert st.tasks["k"].state == TaskState.FAILED and "item on board" in st.tasks["k"].reason
    assert st.tasks["s"].state == TaskState.STARTED and st.tasks["s"].robot == "A"


def test_submission_rejected_while_its_agents_were_missing_is_retried_not_rejected():
    # Only B can make t1 in time (it is next to it); B's rows are late: the round must not reject t1.
    st = make(A, B)
    st.submit(submit((11, 0), (12, 0), 3.0, tid="t1"), 0.0, 0.0, "tok")
    _, res = run_round(st, [A, B], answer={"A"})
    assert res.missing == ["B"] and res.replies == [] and res.deferred == ["t1"]
    assert "t1" not in st.tasks and [p.task.id for p in st.pending] == ["t1"]
    assert Trigger.RETRY in st.triggers
    plan_ev = [e for e in st.drain_events() if e.kind == "plan"][-1]
    assert "missing ['B']" in plan_ev.detail and "0 rejected" in plan_ev.detail and "deferred" in plan_ev.detail
    _, res2 = run_round(st, [A, B], wall=0.1)  # B's rows arrive this time
    rep = replies(res2)["t1"]
    assert rep.accepted and rep.robot == "B" and rep.task == "t1"


def test_retries_of_a_submission_are_bounded_and_the_rejection_names_the_missing_agents():
    st = make(A, B, retry_limit=2)
    st.submit(submit((11, 0), (12, 0), 3.0, tid="t1"), 0.0, 0.0, "tok")
    for k in range(2):
        _, res = run_round(st, [A, B], wall=0.1 * k, answer={"A"})
        assert res.replies == []
    _, res = run_round(st, [A, B], wall=0.3, answer={"A"})
    rep = replies(res)["t1"]
    assert not rep.accepted and st.tasks["t1"].state == TaskState.REJECTED and st.pending == []


def test_submission_no_missing_agent_could_serve_is_rejected_at_once():
    st = make(A, B)  # B (missing) lacks the skill too
    st.submit(submit((1, 0), (2, 0), 30.0, skills=["cold"], tid="t1"), 0.0, 0.0, "tok")
    _, res = run_round(st, [A, B], answer={"A"})
    assert not replies(res)["t1"].accepted and st.pending == []


def test_submission_is_not_retried_past_the_submit_timeout():
    st = make(A, B, submit_timeout=1.0)
    st.submit(submit((11, 0), (12, 0), 3.0, tid="t1"), 0.0, 0.0, "tok")
    _, res = run_round(st, [A, B], wall=2.0, answer={"A"})
    assert not replies(res)["t1"].accepted


def test_committed_task_without_delivery_report_fails_after_tolerance_and_grace():
    st = make(A, B, overdue_grace=5.0)  # tolerance 1.0
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    run_round(st, [A, B])
    assert st.on_report(AgentReport("A", ReportKind.STARTED, 1.0, (0, 0), "t1"), 1.0) is None
    assert st.on_report(AgentReport("A", ReportKind.PICKED, 3.0, (1, 0), "t1"), 3.0) is None
    st.triggers.clear()
    assert st.check_overdue(26.0) == []  # 20 + 1 + 5 = 26: not yet
    assert st.check_overdue(26.5) == ["t1"]
    rec = st.tasks["t1"]
    assert rec.state == TaskState.FAILED and rec.code == "overdue"
    assert rec.reason.startswith("no delivery report by 26.0 s") and "A" in rec.reason
    assert st.robots["A"].committed is None and st.robots["A"].loaded is None
    assert Trigger.OVERDUE in st.triggers
    ev = [e for e in st.drain_events() if e.kind == "task_failed"]
    assert ev and ev[-1].task == "t1"
    # the agent still claims it for a moment (it gives up by itself): no error, no resurrection
    rep = AgentReport("A", ReportKind.STATE, 27.0, (1, 0), None,
                      availability=Availability((3, 0), 21.0, Mode.ACTIVE, "t1"))
    assert st.on_report(rep, 27.0) is None and st.tasks["t1"].state == TaskState.FAILED
    assert st.check_overdue(40.0) == []


def test_planned_task_nobody_started_also_fails_when_overdue():
    st = make(A, overdue_grace=2.0)
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    run_round(st, [A])
    assert st.tasks["t1"].state == TaskState.PLANNED
    assert st.check_overdue(23.5) == ["t1"] and st.tasks["t1"].state == TaskState.FAILED


def test_a_refused_claim_replans_once_not_on_every_state_report():
    # B claims t1 (started under an older plan) while t1 is committed to A: refused, with an event, and
    # one replan; the same claim in each of B's next state reports must not replan again (that kept 20
    # agents replanning back to back), a new claim does.
    st = make(A, B)
    st.submit(submit((1, 0), (3, 0), 20.0, tid="t1"), 0.0, 0.0, "tok")
    st.submit(submit((9, 0), (8, 0), 30.0, tid="t2"), 0.0, 0.0, "tok")
    run_round(st, [A, B])
    assert st.on_report(AgentReport("A", ReportKind.STARTED, 1.0, (0, 0), "t1"), 1.0) is None
    st.triggers.clear()
    claim = AgentReport("B", ReportKind.STATE, 1.5, (10, 0), None, 0, Availability((10, 0), 1.5, Mode.ACTIVE, "t1"))
    err = st.on_report(claim, 1.5)
    assert err and "committed to A" in err and st.wants_round()
    assert any(e.kind == "conflict" and e.task == "t1" for e in st.drain_events())
    run_round(st, [A, B], wall=0.1)
    assert not st.wants_round()
    for k in range(3):
        assert "committed to A" in st.on_report(claim, 2.0 + k)
        assert not st.wants_round()
    assert st.tasks["t1"].robot == "A" and st.tasks["t1"].state == TaskState.STARTED
    other = AgentReport("B", ReportKind.STATE, 6.0, (10, 0), None, 0, Availability((9, 0), 6.0, Mode.ACTIVE, "t2"))
    assert st.on_report(other, 6.0) is None and st.wants_round()
    assert st.tasks["t2"].robot == "B" and st.tasks["t2"].state == TaskState.STARTED


def test_an_accepted_task_only_missing_agents_can_serve_stays_accepted_past_the_retries():
    # Only B (next to it) can make t1; B misses the deadline round after round: t1 must not be failed as
    # "no longer feasible" once the retries are used up, and B plans it when it answers again.
    st = make(A, B, retry_limit=1)
    st.submit(submit((11, 0), (12, 0), 4.0, tid="t1"), 0.0, 0.0, "tok")
    _, res = run_round(st, [A, B])
    assert replies(res)["t1"].robot == "B"
    for k in range(3):
        st._trigger(Trigger.CONFLICT)
        _, res = run_round(st, [A, B], wall=0.1 * (k + 1), answer={"A"})
        assert res.missing == ["B"] and st.tasks["t1"].state == TaskState.ACCEPTED, st.tasks["t1"]
    assert not any(e.kind == "task_failed" for e in st.drain_events())
    st._trigger(Trigger.CONFLICT)
    run_round(st, [A, B], wall=1.0)
    assert st.tasks["t1"].state == TaskState.PLANNED and st.tasks["t1"].robot == "B"
