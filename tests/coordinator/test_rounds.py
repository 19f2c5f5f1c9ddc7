"""Coordinator rounds driven directly (no Zenoh): stale rows refused, map changes used, missing shards,
the local recompute when the agents' rows give a plan that fails verification, expiry of submissions."""

from __future__ import annotations

import dataclasses
import logging

import pytest

from coordinator.records import TaskState, Trigger
from coordinator.state import CoordinatorState
from shared.costs import build_problem
from shared.maps import OccupancyMap
from shared.plan import RejectCode
from shared.verify import verify
from tests.coordinator.helpers import agent_rows, register, submit

A = register("A", (4.0, 1.0))
B = register("B", (16.0, 1.0))


def open_map():
    """20 m x 10 m, no walls inside."""
    return OccupancyMap.from_ascii("\n".join(["." * 40] * 20), resolution=0.5, name="rounds-open")


WALL = [9.5, 0.0, 10.5, 9.0]  # a closure from the floor to 1 m below the top: the way round is long


def make(omap=None, *regs, **kw):
    kw.setdefault("initial_delay", 0.0)
    st = CoordinatorState(omap, speed_factor=1.0, row_deadline=0.5, **kw)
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
    # t1 near A; t2 10 s after t1 behind x = 10: 4 + 2 m straight from t1's delivery, ~19 m round the wall.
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
