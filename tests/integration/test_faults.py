"""Faults with real processes (issue 11): the coordinator killed with `kill -9` while robots carry and
deliver, restarted on its ledger; the record must agree with the robots' reports and the world's poses."""

from __future__ import annotations

import json
import math
import signal
import time

import pytest

from shared.msgs_fleet import SubmitTask
from tests.integration.stations import CHG, PACK, PICK, TERMINAL

pytestmark = pytest.mark.integration


def actual_of(report) -> float:
    return float(report.detail.rsplit("actual=", 1)[1])


def poses_at(record_path, t: float) -> dict:
    """The recorded sample nearest to world time `t`: robot id -> (x, y)."""
    best, best_dt = None, math.inf
    with open(record_path) as fp:
        for line in fp:
            d = json.loads(line)
            dt = abs(d["t"] - t)
            if dt < best_dt:
                best, best_dt = d, dt
            elif d["t"] > t + 1.0:
                break
    assert best is not None and best_dt <= 0.2, f"no pose sample near t={t}"
    return {rid: (p[0], p[1]) for rid, p in best["poses"].items()}


def start(fleet, tmp_path, n=3):
    ledger = tmp_path / "ledger.sqlite"
    record = tmp_path / "poses.jsonl"
    fleet.start_router()
    fleet.start_world("10", "--record", str(record))
    coord = ["--ledger", str(ledger), "--grace", "6"]
    fleet.start_coordinator(*coord)
    chargers = [CHG["C01"], CHG["C09"], CHG["C17"]][:n]
    for i, c in enumerate(chargers):
        fleet.start_agent(f"r{i + 1}", c, charger=f"{c[0]},{c[1]}", journal=str(tmp_path / f"r{i + 1}.jsonl"))
    fleet.wait_for(lambda: (st := fleet.status()) is not None and all(
        (r := st.robots.get(f"r{i + 1}")) is not None and r.live and r.speed for i in range(n)), 30,
        "all agents registered")
    return coord, record


def test_coordinator_kill_9_and_restart_the_record_agrees_with_the_robots_and_the_world(fleet, tmp_path):
    coord, record = start(fleet, tmp_path)
    specs = [("P00", "K0", 30.0, "a"), ("P14", "K4", 40.0, "b"), ("P22", "K2", 45.0, "c"),
             ("P31", "K1", 60.0, "d"), ("P02", "K3", 80.0, "e"), ("P10", "K0", 140.0, "f")]
    accepted = {}
    for p, d, dt, tid in specs:
        rep = fleet.submit(SubmitTask(PICK[p], PACK[d], dt, True, 2.0, 2.0, [], tid))
        if rep.accepted:
            accepted[tid] = rep
    assert len(accepted) >= 5, accepted
    # Kill the coordinator once a robot carries an item, and keep it down while robots deliver.
    fleet.wait_for(lambda: fleet.reports_of("picked"), 30, "a robot loading an item")
    coordinator = fleet.by_name["coordinator"]
    coordinator.signal(signal.SIGKILL)
    coordinator.proc.wait(5)
    t_kill = time.monotonic()
    fleet.wait_for(lambda: [r for _, r in list(fleet.reports) if r.kind == "delivered" and _ > t_kill], 30,
                   "a delivery while the coordinator is down")
    gap_deliveries = {r.task for t, r in list(fleet.reports) if r.kind == "delivered" and t > t_kill}
    fleet.children.remove(coordinator)
    fleet.start_coordinator(*coord)
    done = fleet.wait_for(lambda: (st := fleet.status()) is not None and all(
        st.tasks.get(t) is not None and st.tasks[t].state in TERMINAL for t in accepted) and st, 90,
        "every accepted task ended")
    reports = [r for _, r in list(fleet.reports)]
    delivered = {}
    for r in reports:
        if r.kind == "delivered" and not r.replay:
            delivered.setdefault(r.task, []).append(r)
    fleet.by_name["world"].stop()  # flushes the pose record
    for tid in accepted:
        rec = done.tasks[tid]
        robots = {r.robot for r in delivered.get(tid, [])}
        assert len(robots) <= 1, f"{tid} delivered by {robots}: done twice"
        if not robots:
            assert rec.state == "failed", (tid, rec)  # no robot says it delivered: the record must not either
            continue
        (rid,) = robots
        rep = delivered[tid][0]
        # What the robots say, the record says; and the world saw the robot at the point at that time.
        if not (rec.state in ("delivered", "late") and rec.robot == rid):
            pytest.fail(f"{tid}: record {rec} but {rid} reported {rep}\n{fleet.output(120)}")
        assert abs(rec.actual - actual_of(rep)) < 0.05, (tid, rec.actual, rep.detail)
        x, y = poses_at(record, rec.actual)[rid]
        dx, dy = x - rec.delivery[0], y - rec.delivery[1]
        assert math.hypot(dx, dy) < 0.4, (tid, rid, (x, y), rec.delivery)
    assert gap_deliveries and all(done.tasks[t].state in ("delivered", "late") for t in gap_deliveries), \
        (gap_deliveries, {t: done.tasks[t] for t in gap_deliveries})
    # None double-booked: per robot, the (start, delivery) intervals of what it did never overlap.
    starts = {(r.robot, r.task): r.t for r in reports if r.kind == "started" and not r.replay}
    spans: dict[str, list[tuple[float, float]]] = {}
    for tid, reps in delivered.items():
        r = reps[0]
        spans.setdefault(r.robot, []).append((starts.get((r.robot, tid), r.t), actual_of(r)))
    for rid, iv in spans.items():
        iv.sort()
        for (_a0, a1), (b0, _b1) in zip(iv, iv[1:]):
            assert b0 >= a1 - 1e-6, f"{rid} held two tasks at once: {iv}"
    on_time = [t for t in accepted if done.tasks[t].state == "delivered"]
    assert len(on_time) == len(accepted), {t: (done.tasks[t].state, done.tasks[t].reason) for t in accepted}


def test_sigstop_longer_than_the_lease_unreachable_not_dead_and_no_zombie(fleet, tmp_path):
    """Issue 11: r-holder frozen (SIGSTOP) with an item on board for longer than its lease but less than the
    doubt: unreachable, its other work reassigned, and when it comes back it delivers and the record says
    delivered. An idle robot frozen until it is declared failed (its body frozen in the world) comes back
    for real: it respawns its body, and only then is it planned again; never available and immobile."""
    _, record = start(fleet, tmp_path)
    rep = fleet.submit(SubmitTask(PICK["P00"], PACK["K0"], 60.0, True, 2.0, 2.0, [], "far"))
    assert rep.accepted, rep
    holder = rep.robot
    idle = next(r for r in ("r1", "r2", "r3") if r != holder)
    fleet.wait_for(lambda: fleet.reports_of("picked", holder, "far"), 40, f"{holder} loading the item")
    h, i = fleet.by_name[f"agent-{holder}"], fleet.by_name[f"agent-{idle}"]
    h.signal(signal.SIGSTOP)
    i.signal(signal.SIGSTOP)
    try:
        st = fleet.wait_for(lambda: (s := fleet.status()) and s.robots[holder].unreachable_since is not None
                            and s.robots[idle].mode == "failed" and s, 30, "holder unreachable, idle robot failed")
        assert st.tasks["far"].state == "picked" and st.tasks["far"].robot == holder, st.tasks["far"]
        assert st.robots[holder].mode != "failed" and st.robots[holder].in_doubt_until > st.t
        # Declared dead: an obstacle now. The coordinator tells the world asynchronously, so wait for it.
        fleet.wait_for(lambda: {b.id: b for b in fleet.world_status().robots}[idle].failed, 10,
                       f"{idle}'s body failed in the world")
    finally:
        h.signal(signal.SIGCONT)
        i.signal(signal.SIGCONT)
    # The holder comes back in time and delivers; the record agrees with it and with the world.
    done = fleet.wait_for(lambda: (s := fleet.status()) and s.tasks["far"].state in TERMINAL and s, 60,
                          "the in-doubt task decided")
    rec = done.tasks["far"]
    assert rec.state == "delivered" and rec.robot == holder, rec
    # The idle robot is back for real: its body answers (not frozen) and then it is plannable again.
    def back():
        s = fleet.status()
        b = {b.id: b for b in fleet.world_status().robots}.get(idle)
        r = s.robots[idle]
        return b is not None and not b.failed and r.live and r.mode != "failed" and s
    fleet.wait_for(back, 30, f"{idle} respawned and back")
    # Never available and immobile: whenever the coordinator may plan it, its body is not frozen.
    s = fleet.status()
    assert not (s.robots[idle].live and s.robots[idle].mode != "failed"
                and {b.id: b for b in fleet.world_status().robots}[idle].failed)
    # And the fleet still delivers, with everyone available.
    rep = fleet.submit(SubmitTask(PICK["P14"], PACK["K4"], 150.0, True, 2.0, 2.0, [], "after"))
    assert rep.accepted, rep
    fleet.wait_for(lambda: (s := fleet.status()) and s.tasks["after"].state in TERMINAL and s, 90, "task after")
    assert fleet.status().tasks["after"].state == "delivered"
    fleet.by_name["world"].stop()
    x, y = poses_at(record, rec.actual)[holder]
    assert math.hypot(x - rec.delivery[0], y - rec.delivery[1]) < 0.4


def test_a_robot_killed_on_a_station_blocks_it_and_new_tasks_there_are_rejected_naming_it(fleet, tmp_path):
    start(fleet, tmp_path, n=2)
    victim = fleet.by_name["agent-r1"]  # resting on charging station C01
    victim.signal(signal.SIGKILL)
    victim.proc.wait(5)
    fleet.wait_for(lambda: (s := fleet.status()) and s.robots["r1"].mode == "failed", 30, "r1 declared failed")
    fleet.wait_for(lambda: any(b.id == "r1" and b.failed for b in fleet.world_status().robots), 10, "body frozen")
    fleet.wait_for(lambda: any(c for c in fleet.world_status().closures), 10, "the body in the planning map")
    rep = fleet.submit(SubmitTask(PICK["P00"], CHG["C01"], 120.0, True, 2.0, 2.0, [], "to-c01"))
    assert not rep.accepted and rep.code == "unreachable", rep
    assert "charging station C01" in rep.reason and "failed robot r1" in rep.reason, rep.reason
    ok = fleet.submit(SubmitTask(PICK["P00"], PACK["K0"], 120.0, True, 2.0, 2.0, [], "elsewhere"))
    assert ok.accepted and ok.robot == "r2", ok
    # An operator removes the body and clears it: the station takes tasks again, the map has no closure.
    import subprocess

    from deploy.process import python_module
    p = subprocess.run(python_module("deploy.cli", "clear", "r1", "--connect", fleet.endpoint, "--ns", fleet.ns),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    fleet.wait_for(lambda: not fleet.world_status().closures, 20, "the body's footprint out of the map")
    again = fleet.wait_for(lambda: (r := fleet.submit(SubmitTask(PICK["P00"], CHG["C01"], 150.0, True, 2.0, 2.0, [],
                                                                 f"c01-{time.monotonic():.3f}"))).accepted and r,
                           30, "a task to C01 accepted again")
    assert again.robot == "r2", again
