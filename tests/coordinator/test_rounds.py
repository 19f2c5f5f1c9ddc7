"""Coordinator rounds driven directly (no Zenoh): stale rows refused, map changes used, missing shards,
the local recompute when the agents' rows give a plan that fails verification, expiry of submissions."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from coordinator.records import TaskState, Trigger
from coordinator.state import CoordinatorState
from shared.costs import build_problem
from shared.maps import OccupancyMap, Rect
from shared.msgs_fleet import AgentReport, EventKind, ReplyCode
from shared.plan import RejectCode
from shared.verify import verify
from tests.coordinator.helpers import agent_rows, register, submit

A = register("A", (4.0, 1.0))
B = register("B", (16.0, 1.0))


def open_map():
    """20 m x 10 m, no walls inside."""
    return OccupancyMap.from_ascii("\n".join(["." * 40] * 20), resolution=0.5, name="rounds-open")


WALL = [9.5, 0.0, 10.5, 9.0]  # a closure up to 1 m below the top, whose gap a 0.3 m robot cannot pass


def make(omap=None, *regs, **kw):
    kw.setdefault("initial_delay", 0.0)
    kw.setdefault("speed_factor", 1.0)
    st = CoordinatorState(omap, row_deadline=0.5, **kw)
    for r in regs:
        st.on_alive(r.robot, True, 0.0)
        assert st.on_register(r, 0.0) is None
    return st


def answer_all(st, rnd, regs, wall=0.0, omap=None, edit=None):
    by_id = {r.robot: r for r in regs}
    errs = {}
    for rid in rnd.request.robots:
        rows = agent_rows(rnd.request, by_id[rid], omap)
        if edit is not None:
            rows = edit(rid, rows)
        if rows is not None:
            errs[rid] = st.add_rows(rows, wall)
    return errs


def finish(st, rnd, now=0.0):
    wall = rnd.started_wall if st.round_ready(rnd.started_wall) else rnd.deadline_wall
    assert st.round_ready(wall)
    return st.finish_round(now, wall)


def replies(res):
    return {rep.task: rep for _, rep in res.replies}


def two_tasks(st):
    # t1 near A; t2 10 s after t1 behind x = 10: 4 + 2 m straight from t1's delivery; no way past the wall.
    st.submit(submit((5, 1), (8, 1), 20.0, tid="t1"), 0.0, 0.0, "k1")
    st.submit(submit((12, 1), (14, 1), 30.0, tid="t2"), 0.0, 0.0, "k2")


# --- stale rows ---------------------------------------------------------------------------------------

def test_rows_for_another_map_version_are_refused_and_the_agent_counts_as_missing():
    omap = open_map()
    st = make(omap, A, B)
    assert st.on_map(omap.version + 1, [], 0.0) is None
    st.submit(submit((5, 1), (6, 1), 50.0, tid="t1"), 0.0, 0.0, "k")
    rnd = st.begin_round(0.0, 0.0)
    assert rnd.request.map_version == omap.version + 1

    def old_map(rid, rows):
        return dataclasses.replace(rows, map_version=omap.version) if rid == "A" else rows

    errs = answer_all(st, rnd, [A, B], omap=st.map, edit=old_map)
    assert errs["B"] is None
    assert errs["A"] == (f"rows from A for map version {omap.version}, plan {rnd.plan_id} is for "
                         f"{omap.version + 1}: left out")
    assert set(rnd.rows) == {"B"} and not st.round_ready(0.0)
    res = finish(st, rnd)
    assert res.missing == ["A"]
    assert replies(res)["t1"].robot == "B"  # A's (stale) rows did not make it the closer robot


def test_rows_for_an_older_or_a_future_plan_are_refused_and_counted():
    st = make(None, A, B)
    st.submit(submit((5, 1), (6, 1), 50.0, tid="t1"), 0.0, 0.0, "k")
    rnd = st.begin_round(0.0, 0.0)
    rows = agent_rows(rnd.request, A)
    for pid in (rnd.plan_id - 1, rnd.plan_id + 1):
        err = st.add_rows(dataclasses.replace(rows, plan_id=pid), 0.0)
        assert err == f"rows from A for stale plan {pid} (current {rnd.plan_id})"
    assert st.stale_rows == 2 and rnd.rows == {}
    assert st.add_rows(rows, 0.0) is None and set(rnd.rows) == {"A"}
    finish(st, rnd)
    assert st.add_rows(rows, 0.0) == f"rows from A for stale plan {rnd.plan_id} (current none)"
    assert st.stale_rows == 3


def test_rows_outside_the_shard_or_of_the_wrong_length_are_refused():
    st = make(None, A, B)
    for i in range(3):
        st.submit(submit((i, 1), (i + 1, 1), 50.0 + 10 * i, tid=f"t{i}"), 0.0, 0.0, i)
    rnd = st.begin_round(0.0, 0.0)
    rows = agent_rows(rnd.request, A)
    foreign = next(k for k in range(3) if k not in rnd.request.shards["A"])
    bad = dataclasses.replace(rows, rows={**rows.rows, foreign: [0.0] * 3})
    assert st.add_rows(bad, 0.0) == f"rows from A for plan {rnd.plan_id}: row {foreign} is not in its shard"
    k = rnd.request.shards["A"][0]
    short = agent_rows(rnd.request, A)
    short.rows = {**short.rows, k: short.rows[k][:2]}  # set after construction, past CostRows' own check
    assert st.add_rows(short, 0.0) == f"rows from A for plan {rnd.plan_id}: row {k} has 2 entries, need 3"
    assert rnd.rows == {}


# --- map changes ------------------------------------------------------------------------------------

def test_a_map_change_is_used_for_submissions_replanning_and_local_rows(caplog):
    omap = open_map()
    st = make(omap, A, B)
    two_tasks(st)
    rnd = st.begin_round(0.0, 0.0)
    answer_all(st, rnd, [A, B], omap=st.map)
    res = finish(st, rnd)
    assert res.assignment.first == {"A": "t1"} and res.assignment.next == {"t1": "t2"}  # one robot does both

    assert st.on_map(omap.version + 1, [WALL], 1.0) is None
    assert st.map_version == omap.version + 1 and st.map.version == omap.version + 1
    assert not st.map.is_free((10.0, 4.0)) and omap.is_free((10.0, 4.0))
    assert Trigger.MAP_CHANGE in st.triggers and st.wants_round()
    # A submission inside the closure is refused at once; the same point was free before.
    rep = st.submit(submit((10.0, 4.0), (12.0, 4.0), 60.0, tid="in_wall"), 1.0, 1.0, "k3")
    assert rep is not None and not rep.accepted and rep.code == RejectCode.UNREACHABLE.value
    assert "inside an obstacle" in rep.reason
    # The replan: every row the coordinator computes itself (no agent sends its shard) sees the wall.
    rnd = st.begin_round(1.0, 1.0)
    assert rnd.request.map_version == st.map_version
    errs = answer_all(st, rnd, [A, B], wall=1.0, omap=st.map,
                      edit=lambda rid, rows: dataclasses.replace(rows, rows={}))
    assert set(errs.values()) == {None}
    with caplog.at_level(logging.WARNING, logger="jitfleet.coordinator"):
        res = finish(st, rnd, now=1.0)
    assert not any("failed verification" in m for m in caplog.messages)  # the local rows were right at once
    assert res.local_rows == 2
    assert res.assignment.first == {"A": "t1", "B": "t2"} and res.assignment.next == {}


def test_an_older_or_repeated_map_version_is_ignored():
    omap = open_map()
    st = make(omap, A)
    assert st.on_map(omap.version + 2, [WALL], 0.0) is None
    st.triggers.clear()
    assert st.on_map(omap.version + 1, [], 0.0) is None  # older: ignored
    assert st.on_map(omap.version + 2, [], 0.0) is None  # the same: ignored
    assert st.map_version == omap.version + 2 and not st.map.is_free((10.0, 4.0)) and not st.triggers
    assert "map change" in st.on_map(omap.version + 3, [[1, 2, 0, 3]], 0.0)  # a malformed rectangle
    assert st.map_version == omap.version + 2


# --- missing shards ------------------------------------------------------------------------------------

def test_shard_rows_an_agent_left_out_are_computed_locally():
    st = make(None, A, register("A2", (4.0, 1.0)), B)
    for i in range(5):
        st.submit(submit((2 * i, 1), (2 * i + 1, 1), 30.0 + 10 * i, tid=f"t{i}"), 0.0, 0.0, i)
    rnd = st.begin_round(0.0, 0.0)
    shard = rnd.request.shards["A"]
    assert shard and rnd.request.shards["A2"]
    keep = shard[:1]
    regs = [A, register("A2", (4.0, 1.0)), B]
    answer_all(st, rnd, regs, edit=lambda rid, rows: dataclasses.replace(
        rows, rows={k: v for k, v in rows.rows.items() if k in keep}) if rid == "A" else rows)
    assert st.round_ready(0.0)  # every agent answered, even with rows left out
    res = finish(st, rnd)
    assert res.missing == [] and res.local_rows == len(shard) - 1
    assert all(rep.accepted for rep in replies(res).values())


def test_an_agent_that_does_not_answer_is_missing_and_the_round_waits_for_the_deadline():
    st = make(None, A, B)
    st.submit(submit((15, 1), (16, 1), 8.0, tid="t1"), 0.0, 0.0, "k")  # A (12 m away) cannot make it
    rnd = st.begin_round(0.0, 0.0)
    answer_all(st, rnd, [A, B], edit=lambda rid, rows: rows if rid == "A" else None)
    assert not st.round_ready(rnd.deadline_wall - 1e-3) and st.round_ready(rnd.deadline_wall)
    res = st.finish_round(0.0, rnd.deadline_wall)
    assert res.missing == ["B"] and res.local_rows == len(rnd.request.shards["B"])
    # B was the only close one: t1 waits for the next round instead of going to A or being rejected.
    assert res.deferred == ["t1"] and res.replies == [] and [p.task.id for p in st.pending] == ["t1"]


# --- the recompute fallback -------------------------------------------------------------------------

def test_rows_that_give_an_invalid_plan_are_recomputed_locally(caplog):
    st = make(None, A, B)
    st.submit(submit((15, 1), (16, 1), 8.0, tid="t1"), 0.0, 0.0, "k")  # only B (2 m away) makes it
    rnd = st.begin_round(0.0, 0.0)

    def lie(rid, rows):  # A claims t1 is 1 m away and on time; it is 12 m away and would be 4 s late
        return dataclasses.replace(rows, first=[1.0], first_distance=[1.0], first_late=[-7.0]) if rid == "A" else rows

    assert set(answer_all(st, rnd, [A, B], edit=lie).values()) == {None}
    with caplog.at_level(logging.WARNING, logger="jitfleet.coordinator"):
        res = finish(st, rnd)
    assert res.error == "" and not res.discarded
    assert any("failed verification" in m and "recomputing every row locally" in m for m in caplog.messages)
    rep = replies(res)["t1"]
    assert rep.accepted and rep.robot == "B"
    assert rep.planned["arrive_delivery"] == pytest.approx(2.0)
    assert st.tasks["t1"].state == TaskState.PLANNED and st.tasks["t1"].robot == "B"
    honest = build_problem(list(rnd.robots.values()), rnd.tasks, rnd.request.t_ref)
    assert verify(res.plan, honest).ok


def test_honest_rows_are_not_recomputed(caplog):
    st = make(None, A, B)
    st.submit(submit((15, 1), (16, 1), 8.0, tid="t1"), 0.0, 0.0, "k")
    rnd = st.begin_round(0.0, 0.0)
    answer_all(st, rnd, [A, B])
    with caplog.at_level(logging.WARNING, logger="jitfleet.coordinator"):
        res = finish(st, rnd)
    assert not any("failed verification" in m for m in caplog.messages)
    assert replies(res)["t1"].robot == "B"


# --- expiry of pending submissions -----------------------------------------------------------------------

def test_pending_submissions_expire_after_the_submit_timeout_and_not_before():
    st = make(None, A, submit_timeout=4.0)
    st.submit(submit((5, 1), (6, 1), 50.0, tid="old"), 0.0, 10.0, "k-old")
    st.submit(submit((5, 1), (6, 1), 60.0, tid="new"), 0.0, 12.0, "k-new")
    assert st.expire_pending(13.9) == [] and [p.task.id for p in st.pending] == ["old", "new"]
    assert st.expire_pending(14.0) == []  # exactly the timeout: still waiting
    out = st.expire_pending(14.5)
    assert [tok for tok, _ in out] == ["k-old"]
    rep = out[0][1]
    assert (rep.accepted, rep.task, rep.code) == (False, "old", "busy")
    assert rep.reason == "the coordinator could not plan it within 4 s; try again"
    assert [p.task.id for p in st.pending] == ["new"] and "old" not in st.tasks
    assert [tok for tok, _ in st.expire_pending(16.5)] == ["k-new"] and st.pending == []
    assert not st.wants_round() or st.triggers  # nothing pending any more


# --- the round's own bookkeeping ---------------------------------------------------------------------------

def test_plan_ids_grow_by_one_and_the_request_carries_the_rounds_settings():
    st = make(None, A, B, first_plan_id=7)
    st.submit(submit((5, 1), (6, 1), 50.0, tid="t1"), 0.0, 0.0, "k")
    rnd = st.begin_round(0.0, 0.0)
    assert rnd.plan_id == rnd.request.plan_id == 7
    assert rnd.request.deadline_s == 0.5 and rnd.request.speed_factor == 1.0 and rnd.deadline_wall == 0.5
    answer_all(st, rnd, [A, B])
    res = finish(st, rnd)
    assert res.plan_id == 7
    st.submit(submit((5, 1), (6, 1), 60.0, tid="t2"), 0.0, 0.0, "k2")
    assert st.begin_round(0.0, 0.0).plan_id == 8


def test_a_busy_robots_availability_is_its_planned_start_time():
    st = make(None, A, B)
    st.submit(submit((5, 1), (6, 1), 50.0, tid="t1"), 0.0, 0.0, "k")
    answer_all(st, rnd := st.begin_round(0.0, 0.0), [A, B])
    finish(st, rnd)
    assert st.on_report(AgentReport("A", "started", 1.0, (4.5, 1.0), "t1"), 1.0) is None
    st.submit(submit((5, 1), (6, 1), 90.0, tid="t2"), 1.0, 1.0, "k2")
    rnd = st.begin_round(1.0, 1.0)
    assert rnd.robots["A"].available_at == 50.0 and rnd.robots["A"].pose == (6.0, 1.0)  # after t1
    assert rnd.robots["B"].available_at == rnd.request.t_ref


def test_rows_with_a_wrong_length_of_distances_or_lateness_are_refused():
    st = make(None, A, B)
    for i in range(2):
        st.submit(submit((i, 1), (i + 1, 1), 50.0 + 10 * i, tid=f"t{i}"), 0.0, 0.0, i)
    rnd = st.begin_round(0.0, 0.0)
    for field in ("first_distance", "first_late"):
        rows = agent_rows(rnd.request, A)
        setattr(rows, field, getattr(rows, field)[:1])  # set after construction, past CostRows' own check
        # (the message counts the first row, which is whole: it is the other one that is short)
        assert st.add_rows(rows, 0.0) == f"rows from A for plan {rnd.plan_id}: first row has 2 entries, need 2"
    assert rnd.rows == {}


@pytest.mark.parametrize("method, robots_used", [("lexicographic", 1), ("dream", 2)])
def test_the_configured_method_plans_both_with_agents_rows_and_in_the_recompute(method, robots_used, caplog):
    # From test_solver: one robot can do both; dream keeps both active robots busy, lexicographic uses one.
    regs = [register("A", (0.0, 0.0)), register("B", (5.0, 0.0))]
    for lie in (False, True):
        st = make(None, *regs, method=method)
        st.submit(submit((1, 0), (2, 0), 10.0, tid="T1"), 0.0, 0.0, 1)
        st.submit(submit((6, 0), (7, 0), 30.0, tid="T2"), 0.0, 0.0, 2)
        rnd = st.begin_round(0.0, 0.0)
        # The lie: A says T2 costs nothing as its first task and is on time; it is 6 m away, due at 30 s (fine),
        # so the lie is in the cost only: A first to T2 then T1 is what the lying costs favour, and it is late.
        edit = (lambda rid, rows: dataclasses.replace(rows, first=[0.0, 0.0], first_distance=[0.0, 0.0],
                                                      first_late=[-1.0, -1.0]) if rid == "A" else rows) if lie else None
        answer_all(st, rnd, regs, edit=edit)
        with caplog.at_level(logging.WARNING, logger="jitfleet.coordinator"):
            res = finish(st, rnd)
        assert res.plan.robots_used == robots_used and res.plan.method == method, (lie, res.plan)
        assert all(rep.accepted for rep in replies(res).values())


@pytest.mark.parametrize("due", [200.0, 15.0])
def test_the_recompute_uses_the_map_and_the_speed_factor(caplog, due):
    omap = open_map().with_closures([Rect(*WALL)], 1)
    B2 = register("B2", (16.0, 8.0))
    st = make(omap, A, B2, speed_factor=0.5)
    # t1 is behind the wall for A: 8 + 2 m straight, unreachable on the map; B2 is 8.1 + 2 m away (straight)
    # on its side. So only on the map is B2 the one to send.
    st.submit(submit((12, 1), (14, 1), due, tid="t1"), 0.0, 0.0, "k")
    rnd = st.begin_round(0.0, 0.0)

    def lie(rid, rows):  # A claims 1 m; B2 claims it cannot do it: both are recomputed from the map
        return dataclasses.replace(rows, first=[1.0], first_distance=[1.0], first_late=[-100.0]) if rid == "A" else \
            dataclasses.replace(rows, first=[rows.kappa], first_late=[1.0])

    answer_all(st, rnd, [A, B2], omap=st.map, edit=lie)
    with caplog.at_level(logging.WARNING, logger="jitfleet.coordinator"):
        res = finish(st, rnd)
    warn = [m for m in caplog.messages if "failed verification" in m]
    assert len(warn) == 1 and warn[0].startswith(f"plan {rnd.plan_id} from agents' rows failed verification (")
    assert "A: t1 is unreachable" in warn[0] and warn[0].endswith("); recomputing every row locally")
    rep = replies(res)["t1"]
    if due == 15.0:  # B2 needs 21.3 s at the planning speed (10.7 s at full speed): too late
        assert not rep.accepted and rep.code == RejectCode.TOO_LATE.value, rep
        return
    assert rep.accepted and rep.robot == "B2"
    # B2 drives 8.66 m on the grid to the pick-up (8.06 straight) and 2 m on, at half its 1 m/s.
    assert rep.planned["arrive_pickup"] == pytest.approx(17.3, abs=0.1)
    assert rep.planned["arrive_delivery"] == pytest.approx(21.3, abs=0.1)


def test_round_timings_and_the_expected_planning_delay(monkeypatch):
    st = make(None, A, B, ewma_alpha=0.3)
    st.submit(submit((5, 1), (6, 1), 50.0, tid="t1"), 0.0, 10.0, "k")
    rnd = st.begin_round(0.0, 10.0)
    answer_all(st, rnd, [A, B], wall=10.0)
    res = st.finish_round(0.0, 10.0001234)
    assert res.rows_ms == pytest.approx(0.1234) and res.solve_ms == res.plan.solve_ms > 0
    expected = 0.3 * (0.0001234 + res.plan.solve_ms / 1e3)  # from an initial delay of 0
    assert st.delay_wall == pytest.approx(expected, rel=1e-9)
    lp = st.last_plan
    assert lp["rows_ms"] == round(res.rows_ms, 3) and lp["solve_ms"] == round(res.plan.solve_ms, 3)
    assert lp["expected_delay_s"] == round(expected, 4) and lp["id"] == rnd.plan_id


def test_a_planning_failure_answers_every_submission_and_frees_the_round(monkeypatch, caplog):
    import coordinator.rounds as rounds_mod

    st = make(None, A, B)
    st.submit(submit((5, 1), (6, 1), 50.0, tid="t1"), 0.0, 0.0, "k1")
    st.submit(submit((5, 2), (6, 2), 60.0, tid="t2"), 0.0, 0.0, "k2")
    rnd = st.begin_round(0.0, 0.0)
    answer_all(st, rnd, [A, B])

    def boom(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(rounds_mod, "solve", boom)
    st.drain_events()
    with caplog.at_level(logging.ERROR, logger="jitfleet.coordinator"):
        res = finish(st, rnd, now=3.0)
    assert res.error == "planning failed: boom" and res.plan is None and st.round is None
    assert f"plan {rnd.plan_id} failed" in caplog.messages
    got = [(tok, rep.accepted, rep.task, rep.reason, rep.code) for tok, rep in res.replies]
    assert got == [("k1", False, "t1", "internal error: boom", ReplyCode.INTERNAL),
                   ("k2", False, "t2", "internal error: boom", ReplyCode.INTERNAL)]
    (ev,) = [e for e in st.drain_events() if e.kind == EventKind.PLAN]
    assert (ev.t, ev.detail, ev.data) == (3.0, "planning failed: boom", {"plan_id": rnd.plan_id, "error": True})


def test_each_discarded_round_is_counted_and_logged(caplog):
    st = make(None, A, B)
    st.submit(submit((1, 0), (2, 0), 30.0, tid="t1"), 0.0, 0.0, 1)
    answer_all(st, rnd := st.begin_round(0.0, 0.0), [A, B])
    finish(st, rnd)
    for k in range(2):
        st.submit(submit((9, 1), (9, 2), 40.0 + k, tid=f"x{k}"), 0.0, 0.0, k)
        rnd = st.begin_round(0.0, 0.0)
        answer_all(st, rnd, [A, B])
        who = "B" if k == 0 else "A"  # t1 changes hands: the plan made before no longer fits
        st.on_report(AgentReport(who, "started" if k == 0 else "state", 0.1, (10, 0), "t1"), 0.1)
        with caplog.at_level(logging.INFO, logger="jitfleet.coordinator"):
            res = st.finish_round(0.1, 0.1)
        if not res.discarded:
            break
        assert st.discarded_rounds == k + 1
        assert res.error in caplog.messages and res.error.startswith(f"plan {rnd.plan_id} discarded: t1 became")
    assert st.discarded_rounds >= 1


def _no_recompute(caplog):
    return not any("failed verification" in m for m in caplog.messages)


def test_local_rows_of_two_classes_at_the_planning_speed_factor(caplog):
    # A (1 m/s) and C (2 m/s, another class); t1 then t2 2 m further and 3 s later: fine for C even at the
    # planning factor 0.5 (1 m/s: 2 m in 2 s); A at 0.5 m/s needs 4 s: only C can chain them.
    C = register("C", (0.0, 1.0), speed=2.0)
    st = make(None, A, C, speed_factor=0.5)
    st.submit(submit((5, 1), (6, 1), 20.0, tid="t1"), 0.0, 0.0, 1)
    st.submit(submit((7, 1), (8, 1), 23.0, tid="t2"), 0.0, 0.0, 2)
    st.submit(submit((0, 5), (0, 6), 60.0, tid="t3"), 0.0, 0.0, 3)
    rnd = st.begin_round(0.0, 0.0)
    answer_all(st, rnd, [A, C], edit=lambda rid, rows: dataclasses.replace(rows, rows={}))
    with caplog.at_level(logging.WARNING, logger="jitfleet.coordinator"):
        res = finish(st, rnd)
    assert _no_recompute(caplog)  # the locally computed rows were right, no second solve needed
    assert res.local_rows == 2 * 3  # every row of both classes
    assert res.assignment.next.get("t1") == "t2" and res.plan.robot_of()["t1"] == "C"


def test_rows_in_the_agents_own_kappa_are_infeasible(caplog):
    st = make(None, A, B)
    st.submit(submit((5, 1), (6, 1), 1.5, tid="x"), 0.0, 0.0, 1)  # A needs 2 s, B 11 s: nobody
    st.submit(submit((15, 1), (16, 1), 40.0, tid="ok"), 0.0, 0.0, 2)
    rnd = st.begin_round(0.0, 0.0)

    def own_kappa(rid, rows):  # an agent whose infeasible marker is 5e5, not the coordinator's KAPPA
        mark = lambda c: 5e5 if np.isfinite(c) and c >= rows.kappa else c
        return dataclasses.replace(rows, first=[mark(c) for c in rows.first], kappa=5e5,
                                   rows={k: [mark(c) for c in v] for k, v in rows.rows.items()})

    answer_all(st, rnd, [A, B], edit=own_kappa)
    with caplog.at_level(logging.WARNING, logger="jitfleet.coordinator"):
        res = finish(st, rnd)
    assert _no_recompute(caplog)  # 5e5 was read as infeasible, not as a 500 km detour
    got = replies(res)
    assert got["ok"].accepted and got["ok"].robot == "B"
    assert not got["x"].accepted and got["x"].code == RejectCode.TOO_LATE.value


def test_a_rejection_reads_the_agents_lateness():
    st = make(None, A, B)
    st.submit(submit((30, 1), (31, 1), 5.0, tid="late"), 0.0, 0.0, 1)  # B: 14 + 1 m for 5 s: 10 s late
    rnd = st.begin_round(0.0, 0.0)
    answer_all(st, rnd, [A, B])
    rep = replies(finish(st, rnd))["late"]
    assert rep.code == RejectCode.TOO_LATE.value and "would arrive 10.0 s after the delivery time 5 s" in rep.reason
    assert rep.reason.startswith("B, the best placed robot")


def test_a_map_change_event_and_a_jump_of_versions():
    omap = open_map()
    st = make(omap, A)
    st.drain_events()
    assert st.on_map(omap.version + 3, [WALL], 2.5) is None
    assert st.map.version == st.map_version == omap.version + 3
    (ev,) = [e for e in st.drain_events() if e.kind == EventKind.MAP_CHANGED]
    assert (ev.t, ev.detail, ev.data) == (2.5, f"version {omap.version + 3}, 1 closure(s)",
                                          {"version": omap.version + 3})


# --- incremental replans ------------------------------------------------------------------------------

def test_a_round_with_one_new_task_is_planned_from_the_last_plan_and_every_tenth_round_from_scratch():
    from coordinator.rounds import FULL_REFRESH_EVERY

    H = register("H", (10.0, 8.0), speed=0.8, skills=("heavy",))
    st = make(None, A, B, H)
    how = []
    for k in range(FULL_REFRESH_EVERY + 1):
        st.submit(submit((1 + k % 15, 2), (3 + k % 15, 5), 30.0 + 15 * k, skills=("heavy",) if k % 3 == 0 else (),
                         tid=f"t{k}"), 0.0, 0.0, f"k{k}")
        rnd = st.begin_round(0.0, 0.0)
        answer_all(st, rnd, [A, B, H])
        res = finish(st, rnd)
        assert res.plan is not None and replies(res)[f"t{k}"].accepted
        problem = build_problem([rnd.robots[r] for r in sorted(rnd.robots)], rnd.tasks, rnd.request.t_ref)
        assert verify(res.plan, problem).ok
        how.append("repaired" in " ".join(res.plan.notes))
    # the first round has no plan to start from; then one new task a round, and every tenth a full solve
    assert how == [False] + [True] * (FULL_REFRESH_EVERY - 1) + [False]
