"""Fuzz every handler over a real bus (issue 11), the short CI version: a fixed hypothesis seed, every key
a fleet process subscribes to, answers or watches (tests/integration/fuzz.py), a few hundred messages.

Zero crashes (every process alive at the end), every bad query answered with an error or a refusal and
none left unanswered, every bad put counted by each of its receivers under its key (the coordinator's
bad_message events, the agents' and the world's status), and afterwards the fleet still delivers, checked
against the world's pose record. `make bench` sends >= 10,000 per key: tests/bench/bench_fuzz.py."""

from __future__ import annotations

import math

import pytest

from shared.access import key_members
from shared.keys import Keys
from shared.msgs_fleet import SubmitTask
from tests.integration import fuzz
from tests.integration.stations import CHG, PACK, PICK
from tests.integration.test_faults import TERMINAL, poses_at

pytestmark = pytest.mark.integration

WARM = ("warm1", "warm2")  # carried while the barrage runs
ROBOTS = ("r1", "r2")  # the CI version: two agents (the bench runs three)


def test_every_key_has_a_fuzz_strategy_or_a_reason():
    assert fuzz.uncovered() == [], "keys of shared/keys.py without a strategy in tests/integration/fuzz.py"
    assert not [m for m in (*fuzz.TARGETS, *fuzz.ALIASES, *fuzz.EXEMPT) if m not in key_members()]
    for t in fuzz.TARGETS.values():
        assert set(t.categories) <= set(fuzz.CATEGORIES), t.member
        missing = [c for c in fuzz.CATEGORIES if c not in t.categories]
        assert not missing or t.na, f"{t.member}: categories {missing} not fuzzed and no reason given"


def test_a_new_key_without_a_strategy_is_caught(monkeypatch):
    monkeypatch.setattr(Keys, "new_topic", property(lambda self: f"{self.root}/new"), raising=False)
    assert fuzz.uncovered() == ["new_topic"]


def start_fleet(fleet, tmp_path, robots=ROBOTS):
    record = tmp_path / "poses.jsonl"
    fleet.start_router()
    fleet.start_world("10", "--lockstep", "--record", str(record))  # lockstep: it also watches holds, tokens
    fleet.start_coordinator()
    for rid, c in zip(robots, (CHG["C01"], CHG["C09"], CHG["C17"])):
        fleet.start_agent(rid, c, charger=f"{c[0]},{c[1]}")
    fleet.wait_for(lambda: (st := fleet.status()) is not None and all(
        (r := st.robots.get(rid)) is not None and r.live and r.speed for rid in robots), 60, "all agents registered")
    return record


def run_barrage(fleet, per_key: int, seed_value: int, big_cap: int, huge_cap: int, rate: float = 0.0,
                settle: float = 60.0, distinct: int = 0, robots=ROBOTS):
    """Warm up (capture the fleet's own traffic), then send every target's messages; returns the Barrage
    and the receivers' counts per key once each reaches what was expected (or `settle` s passed)."""
    ctx = fuzz.Ctx(fleet.keys, list(robots))
    caps = fuzz.capture(fleet.session, ctx)
    warm = [SubmitTask(PICK["P00"], PACK["K0"], 60.0, True, 2.0, 2.0, [], "warm1"),
            SubmitTask(PICK["P14"], PACK["K4"], 70.0, True, 2.0, 2.0, [], "warm2")]
    assert [t.id for t in warm] == list(WARM)
    for t in warm:
        assert fleet.submit(t).accepted
    fleet.wait_for(lambda: ctx.captured.get(fleet.keys.assignment) and ctx.captured.get(fleet.keys.agent_report("r1"))
                   and ctx.coordinator, 30, "the fleet's own traffic captured")
    fuzz.capture_queries(ctx, warm)
    for c in caps:
        c.undeclare()
    events = fuzz.BadEvents(fleet.session, fleet.keys)
    plan, tokens = fuzz.build_plan(ctx, per_key, seed_value, distinct=distinct)
    b = fuzz.Barrage(fleet.session, ctx, rate=rate)
    b.run(plan, big_cap, huge_cap)
    for name, n in tokens.items():
        b.tokens(fuzz.TARGETS[name], n)

    def all_counted():
        done = True
        for ks in b.stats.values():
            if ks.kind != "put":
                continue
            ks.counted = fuzz.counted(fleet.session, ctx, events, ks)
            done = done and all(v >= ks.expected_bad for v in ks.counted.values())
        return done

    try:
        fleet.wait_for(all_counted, settle, "every bad put counted by its receivers", poll=1.0)
    except pytest.fail.Exception:
        pass  # reported (and failed on) by the caller, per key
    events.sub.undeclare()
    return b, ctx, events


def deliver_after(fleet, record, tid: str) -> None:
    """The tasks carried during the barrage delivered, then a new one accepted and delivered, and the world's
    pose record puts its robot at the delivery point at its delivery time."""
    warm = fleet.wait_for(lambda: (s := fleet.status()) and all(s.tasks[w].state in TERMINAL for w in WARM) and s,
                          150, "the tasks carried during the barrage decided")
    assert all(warm.tasks[w].state == "delivered" for w in WARM), {w: warm.tasks[w] for w in WARM}
    tries: list = []

    def submit():
        r = fleet.submit(SubmitTask(PICK["P21"], PACK["K1"], 80.0, True, 2.0, 2.0, [], f"{tid}-{len(tries)}"))
        tries.append(r)
        return r.accepted and r

    rep = fleet.wait_for(submit, 60, "a task accepted after", poll=1.0)
    assert len(tries) == 1, f"refused at first: {tries[0]}"  # (a refusal names its reason: shown)
    tid = rep.task
    done = fleet.wait_for(lambda: (s := fleet.status()) and s.tasks[tid].state in TERMINAL and s, 150,
                          "the task after the barrage decided")
    rec = done.tasks[tid]
    assert rec.state == "delivered" and rec.robot == rep.robot, (rec, fleet.output(40))
    fleet.by_name["world"].stop()  # flushes the pose record
    x, y = poses_at(record, rec.actual)[rec.robot]
    assert math.hypot(x - rec.delivery[0], y - rec.delivery[1]) < 0.4, ((x, y), rec.delivery)


def problems(b: fuzz.Barrage) -> list[str]:
    bad = []
    for name, ks in sorted(b.stats.items()):
        if ks.kind == "query":
            if ks.unanswered:
                bad.append(f"{name}: {ks.unanswered} of {ks.total} queries unanswered")
            if ks.bad_not_refused:
                bad.append(f"{name}: bad queries answered as if fine: {ks.bad_not_refused}")
        elif ks.kind == "put":
            for rcv, n in ks.counted.items():
                if n < ks.expected_bad:
                    bad.append(f"{name}: {rcv} counted {n} bad messages of {ks.expected_bad} sent")
    return bad


def test_fuzz_every_handler_over_a_real_bus(fleet, tmp_path):
    record = start_fleet(fleet, tmp_path)
    b, ctx, events = run_barrage(fleet, per_key=20, seed_value=1515, big_cap=1, huge_cap=2)
    alive = {c.name: c.alive() for c in fleet.children}
    assert all(alive.values()), f"crashed: {[n for n, a in alive.items() if not a]}\n{fleet.output(60)}"
    assert b.unfinished == 0
    assert {name for name, t in fuzz.TARGETS.items()} == set(b.stats), "a target sent nothing"
    every = {c for ks in b.stats.values() for c in ks.sent}
    assert every == set(fuzz.CATEGORIES), every
    assert 300 <= b.sent_total <= 600 and b.big_sent >= 3, (b.sent_total, b.big_sent)
    assert events.without_key == 0, "bad_message events that do not name their key"
    bad = problems(b)
    assert not bad, "\n".join(bad) + "\n" + fleet.output(30)
    deliver_after(fleet, record, "after-fuzz")
