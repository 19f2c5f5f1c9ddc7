"""The chaos run's checker (tests/integration/chaos.py) on records made by hand, each one wrong in one way, and
a short chaos run with real processes: a fixed seed, about 80 world seconds, an agent killed and restarted,
the coordinator killed and restarted on its ledger, a short and a long freeze (issue 11)."""

from __future__ import annotations

import json
import random
import signal
import time
from types import SimpleNamespace as NS

import pytest

from shared.maps import OccupancyMap, default_map_path
from tests.integration.chaos import Chaos, Fault, Job, PoseRecord, RunConfig, check, schedule

MAP = OccupancyMap.load(default_map_path())
K0 = MAP.stations["packing"]["K0"]
K1 = MAP.stations["packing"]["K1"]


def poses(samples):
    """A pose record from (t, {robot: (x, y)}) samples, 0.1 s apart as the world writes them."""
    return PoseRecord(json.dumps({"t": t, "v": 0, "poses": {r: [x, y, 0, 0] for r, (x, y) in p.items()},
                                  "failed": []}) for t, p in samples)


def world(at_k0_from: float, robot: str = "r1", moving: bool = True):
    """r1 driving (or standing) away from K0 until `at_k0_from`, then on it until 100 s; r2 always at K1."""
    def away(t):
        return (20.0 + (0.05 * t if moving else 0.0), 10.0)
    return poses([(i / 10, {robot: K0 if i / 10 >= at_k0_from else away(i / 10), "r2": K1}) for i in range(1000)])


JOBS = {"a": Job("a", 0.0, "P00", "K0", 50.0)}
ACCEPTED = {"a": NS(accepted=True, robot="r1", reason="")}


def rec(state, robot="r1", actual=50.0, reason=""):
    return {"a": NS(state=state, robot=robot, actual=actual, reason=reason)}


def journal(t_delivered=50.0, robot="r1"):
    return {robot: [{"kind": "started", "task": "a", "t": 10.0}, {"kind": "picked", "task": "a", "t": 20.0},
                    {"kind": "delivered", "task": "a", "t": t_delivered}]}


def test_checker_accepts_a_true_record():
    v = check(JOBS, ACCEPTED, rec("delivered"), journal(), world(45.0), MAP, [], 100.0)
    assert v.ok and v.accepted == 1 and v.on_time == 1 and not v.healthy_missed, v


def test_checker_finds_a_lost_task():
    v = check(JOBS, ACCEPTED, {}, {}, world(45.0), MAP, [], 100.0)
    assert not v.ok and v.lost and "absent" in v.lost[0]
    v = check(JOBS, ACCEPTED, rec("picked"), journal(), world(45.0), MAP, [], 100.0)
    assert not v.ok and "left picked" in v.lost[0]


def test_checker_finds_a_delivery_the_world_did_not_see():
    v = check(JOBS, ACCEPTED, rec("delivered"), journal(), world(60.0), MAP, [], 100.0)
    assert not v.ok and any("m from K0" in m for m in v.mismatches), v.mismatches


def test_checker_finds_a_failure_recorded_for_an_on_time_delivery():
    v = check(JOBS, ACCEPTED, rec("failed", actual=None, reason="no delivery report"), journal(), world(45.0),
              MAP, [], 100.0)
    assert not v.ok and any("recorded failed" in m and "r1 delivering" in m for m in v.mismatches), v.mismatches
    v = check(JOBS, ACCEPTED, rec("late", actual=50.0), journal(), world(45.0), MAP, [], 100.0)
    assert not v.ok and any("recorded late" in m for m in v.mismatches), v.mismatches


def test_checker_finds_a_task_delivered_twice_and_a_double_booking():
    two = {"r1": journal()["r1"], "r2": [{"kind": "started", "task": "a", "t": 12.0},
                                        {"kind": "delivered", "task": "a", "t": 50.0}]}
    both = poses([(i / 10, {"r1": K0, "r2": K0}) for i in range(1000)])
    v = check(JOBS, ACCEPTED, rec("delivered"), two, both, MAP, [], 100.0)
    assert not v.ok and any("twice" in m for m in v.mismatches), v.mismatches
    jobs = {**JOBS, "b": Job("b", 0.0, "P01", "K1", 70.0)}
    j = {"r1": journal()["r1"] + [{"kind": "started", "task": "b", "t": 30.0}]}
    v = check(jobs, {**ACCEPTED, "b": NS(accepted=True, robot="r1", reason="")},
              {**rec("delivered"), "b": NS(state="failed", robot="r1", actual=None, reason="x")}, j, world(45.0),
              MAP, [], 100.0)
    assert v.double_booked and "started b" in v.double_booked[0], v.double_booked


def test_checker_finds_a_robot_that_set_off_but_never_moved():
    v = check(JOBS, ACCEPTED, rec("failed", actual=None, reason="path blocked"), {"r1": journal()["r1"][:1]},
              world(99.0, moving=False), MAP, [], 100.0)
    assert not v.ok and v.zombies and "did not move" in v.zombies[0], v.zombies
    f = Fault(12.0, "freeze", "r1", dur=5.0, fired=12.0, ended=30.0)  # frozen meanwhile: not a zombie
    v = check(JOBS, ACCEPTED, rec("failed", actual=None, reason="x"), {"r1": journal()["r1"][:1]},
              world(99.0, moving=False), MAP, [f], 100.0)
    assert not v.zombies, v.zombies


def test_checker_counts_tasks_on_faulted_robots_apart():
    f = Fault(30.0, "kill", "r1", fired=30.0)  # killed while holding a, never restarted
    v = check(JOBS, ACCEPTED, rec("failed", actual=None, reason="robot r1 failed with the item on board"),
              {"r1": journal()["r1"][:2]}, world(99.0), MAP, [f], 100.0)
    assert v.ok and v.on_faulted == 1 and v.on_dead == 1 and not v.healthy_missed, v
    v = check(JOBS, ACCEPTED, rec("failed", actual=None, reason="x"), {"r1": journal()["r1"][:2]}, world(99.0),
              MAP, [], 100.0)
    assert v.ok and v.healthy_missed, v  # the same failure without a fault: a capacity miss, reported


def test_schedule_is_seeded_and_mixes_every_fault():
    a = schedule(random.Random(5), ["r1", "r2", "r3"], 600.0, 3, 2, 6)
    b = schedule(random.Random(5), ["r1", "r2", "r3"], 600.0, 3, 2, 6)
    assert [(f.at, f.kind, f.target, f.dur, f.restart) for f in a] == \
        [(f.at, f.kind, f.target, f.dur, f.restart) for f in b]
    kinds = [f.kind for f in a]
    assert kinds.count("kill") == 3 and kinds.count("coord") == 2 and kinds.count("freeze") == 6
    assert sum(f.restart is None for f in a if f.kind == "kill") == 1
    freezes = [f.dur for f in a if f.kind == "freeze"]
    assert any(d < 1.0 for d in freezes) and any(d > 1.0 for d in freezes)
    assert all(y.at - x.at >= 12.0 for x, y in zip(a, a[1:]))


@pytest.mark.integration
def test_short_chaos_run_loses_nothing_and_the_record_agrees_with_the_world(fleet, tmp_path):
    cfg = RunConfig(seed=3, agents=4, duration=80.0, rate=0.12, lead=(50.0, 90.0), kills=1, coords=1, freezes=2)
    res = Chaos(fleet, tmp_path, cfg).run()
    v = res.verdict
    fired = [f for f in res.faults if f.fired is not None]
    assert {f.kind for f in fired} >= {"coord", "freeze"} and len(fired) >= 3, res.faults
    assert v.accepted >= 4, (v, res.replies)
    assert v.ok, f"{v}\n{fleet.output(60)}"
    assert v.on_time >= 1, v


@pytest.mark.integration
def test_a_coordinator_restarted_after_a_map_change_plans_on_the_current_map(fleet, tmp_path):
    """Found by the chaos run: the world published a map change once, so a coordinator restarted after it (a
    failed body, a closed road) asked for rows on map version 0 while every agent was on the new version: all
    rows were left out ("rows from r1 for map version 1, plan ... is for 0") and nothing could be planned until
    the map changed again. The world now repeats the current map once it has changed."""
    from shared.msgs_fleet import SubmitTask
    from shared.msgs_world import CloseRoad
    from shared.wire import encode

    ledger = tmp_path / "ledger.sqlite"
    fleet.start_router()
    fleet.start_world("10")
    fleet.start_coordinator("--ledger", str(ledger))
    chg = MAP.stations["charging"]
    for rid, c in (("r1", chg["C01"]), ("r2", chg["C09"])):
        fleet.start_agent(rid, c, charger=f"{c[0]},{c[1]}", journal=str(tmp_path / f"{rid}.jsonl"))
    fleet.wait_for(lambda: (st := fleet.status()) and all(st.robots.get(r) and st.robots[r].live for r in ("r1", "r2")),
                   30, "agents registered")
    assert fleet.query(fleet.keys.world_control, encode(CloseRoad(33.0, 22.0, 34.0, 23.0, "corner"))) is not None
    fleet.wait_for(lambda: fleet.world_status().map_version >= 1, 10, "the road closed")
    fleet.wait_for(lambda: any(e.kind == "map_changed" for _, e in list(fleet.events)), 10, "the coordinator saw it")
    old = fleet.by_name["coordinator"]
    old.signal(signal.SIGKILL)
    old.proc.wait(5)
    fleet.children.remove(old)
    t_restart = time.monotonic()
    fleet.start_coordinator("--ledger", str(ledger))
    pick, pack = MAP.stations["pickup"]["P00"], MAP.stations["packing"]["K0"]
    rep = fleet.wait_for(lambda: (r := fleet.submit(SubmitTask(pick, pack, 80.0, True, 2.0, 2.0, [], "after")))
                         .code != "busy" and r, 40, "an answer to a submission after the restart")
    assert rep.accepted, rep
    left_out = [e for t, e in list(fleet.events)
                if t > t_restart and e.kind == "bad_message" and "map version" in e.detail]
    assert not left_out, left_out


@pytest.mark.integration
@pytest.mark.netns
def test_short_chaos_run_with_link_cuts_between_two_sites(tmp_path):
    """The same checker with the coordinator on one site and the world and agents on another (network
    namespaces, tests/bench/chaos_sites.py): the link between them cut (twice if the run's world time allows),
    longer than the lease, and the coordinator killed once. Skips with the reason where namespaces cannot be made."""
    from tests.bench.chaos_sites import make_cutter

    cutter, why = make_cutter(3)
    if cutter is None:
        pytest.skip(why)
    fleet = cutter.harness(tmp_path)
    try:
        cfg = RunConfig(seed=5, agents=3, duration=80.0, rate=0.1, lead=(50.0, 90.0), kills=0, coords=1,
                        freezes=0, cuts=2)
        res = Chaos(fleet, tmp_path, cfg, cutter).run()
    finally:
        fleet.teardown()
        still = [c.name for c in fleet.children if c.alive()]
        cutter.close()
    assert not still, still
    v = res.verdict
    # Faults fire in world time and a cut lasts wall seconds: on a loaded machine the world runs slower and a
    # later fault may fall past the end of the run; the first cut always fires.
    assert any(f.kind == "cut" and f.fired is not None and f.ended is not None for f in res.faults), res.faults
    assert v.accepted >= 3, (v, res.replies)
    assert v.ok, f"{v}\n{fleet.output(60)}"
    assert v.on_time >= 1, v


def test_checker_counts_a_task_planned_for_a_robot_lost_before_it_set_off_as_on_a_faulted_robot():
    f = Fault(30.0, "kill", "r1", fired=30.0, fired_wall=1030.0)
    history = {"a": [("planned", "r1", 1000.0), ("accepted", None, 1031.0), ("failed", None, 1031.1)]}
    failed = rec("failed", robot=None, actual=None, reason="no longer feasible: r2 ... would arrive 7.5 s after")
    v = check(JOBS, ACCEPTED, failed, {}, world(99.0), MAP, [f], 100.0, history=history)
    assert v.ok and v.on_faulted == 1 and v.on_dead == 1 and not v.healthy_missed, v
    early = {"a": [("planned", "r1", 1000.0), ("accepted", None, 1010.0), ("failed", None, 1010.1)]}
    v = check(JOBS, ACCEPTED, failed, {}, world(99.0), MAP, [f], 100.0, history=early)
    assert v.healthy_missed and v.on_faulted == 0, v  # taken from r1 before its fault: a miss of its own
