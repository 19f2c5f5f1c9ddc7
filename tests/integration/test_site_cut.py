"""Issue 11: a two-site fleet whose inter-site link is cut for longer than the lease, then restored.

Topology (tests/integration/sites.py: one network namespace per host, on a private subnet):

- host A: router A, the coordinator, and two spare robots k1, k2 (rest mode) whose agents run with
  `--no-world`: each integrates its own kinematic body on host A.
- host B: router B (linked to router A with `--connect`), the world (sim2d) and the robots b1, b2, whose
  agents drive bodies in that world.
- the test itself watches from the root namespace through router A (Sites(observer=True)).

Why this split: a robot's body must stay reachable to its agent during the cut (a real robot's body is where
the robot is), so the cut-off agents share host B with the world, and the robots the coordinator can still
reach during the cut must have bodies on host A. The one world process stands for site B's floor; robots
of site A are the kinematic ones (their motion is not in the world's pose record, so their deliveries are
checked by their reports and the coordinator's record). Every clock is the wall's, as on a real site: the
world runs at speed 1 from the Unix epoch (`--t0 now`), kinematic agents use the wall clock.

While b1/b2 carry a loaded item and have further tasks not yet picked in their chains, host B's veth is set
down (`Sites.isolate`, the cut of the issue's report) for longer than the lease. Required: the loaded tasks
are delivered by their holders (the world's pose record puts each at its delivery point at its delivery
time) and recorded delivered once the link is back; the tasks they had not loaded are done exactly once,
by someone else (one robot reports each delivered, the coordinator records that robot, and neither b1 nor b2
is at that delivery point at that time in the world's record).
"""

from __future__ import annotations

import json
import math
import time
import uuid
from pathlib import Path

import pytest

from deploy.process import python_module
from shared.msgs_fleet import EventKind, SubmitTask
from tests.integration.conftest import FleetHarness
from tests.integration.sites import sites_for_test
from tests.integration.stations import CHG, PACK, PICK
from tests.integration.test_faults import TERMINAL, actual_of, poses_at

pytestmark = [pytest.mark.integration, pytest.mark.netns]
ROOT = Path(__file__).resolve().parents[2]
LEASE_MS = "1000"
CUT_AT_LEAST = 8.0  # wall seconds the link stays down: several leases
AFTER_DELIVERY = 5.0  # and this long after the holders delivered


@pytest.fixture
def sites():
    with sites_for_test("ab", observer=True) as s:
        yield s


@pytest.fixture
def two_sites(sites, tmp_path):
    """The fleet of the module docstring, started; torn down (every process, then the namespaces)."""
    h = FleetHarness()
    h.endpoint = sites.endpoint("a", 7447)
    h.ns = f"cut{uuid.uuid4().hex[:6]}"
    h.record = tmp_path / "poses.jsonl"
    h.journals = tmp_path

    def start(name, host, module, *args, timeout=60.0):
        return h.start(name, [*sites.prefix(host), *python_module(module, *args)], ready_timeout=timeout)

    try:
        start("router-a", "a", "deploy.router", "--listen", sites.endpoint("a", 7447), "--ns", h.ns,
              "--lease-ms", LEASE_MS)
        start("router-b", "b", "deploy.router", "--listen", sites.endpoint("b", 7447), "--ns", h.ns,
              "--connect", sites.endpoint("a", 7447), "--lease-ms", LEASE_MS)
        h._open_session()
        ep_b = sites.endpoint("b", 7447)
        start("world", "b", "sim2d.server", "--connect", ep_b, "--ns", h.ns, "--speed", "1", "--t0", "now",
              "--record", str(h.record))
        start("coordinator", "a", "coordinator.service", "--connect", h.endpoint, "--ns", h.ns,
              "--ledger", str(tmp_path / "ledger.sqlite"), "--grace", "3", "--overdue-grace", "20")
        for rid, c in (("b1", CHG["C01"]), ("b2", CHG["C09"])):
            start(f"agent-{rid}", "b", "robot_agent.agent", "--id", rid, "--connect", ep_b, "--ns", h.ns,
                  "--pose", f"{c[0]},{c[1]}", "--speed", "2", "--accel", "2",
                  "--journal", str(tmp_path / f"{rid}.jsonl"), timeout=120.0)
        for rid, c in (("k1", CHG["C03"]), ("k2", CHG["C11"])):
            start(f"agent-{rid}", "a", "robot_agent.agent", "--id", rid, "--connect", h.endpoint, "--ns", h.ns,
                  "--pose", f"{c[0]},{c[1]}", "--speed", "2", "--accel", "2", "--mode", "rest", "--no-world",
                  "--journal", str(tmp_path / f"{rid}.jsonl"), timeout=120.0)
        h.wait_for(lambda: (st := h.status()) is not None and all(
            (r := st.robots.get(rid)) is not None and r.live and r.speed for rid in ("b1", "b2", "k1", "k2")),
            60, "all four agents registered")
        yield h
    finally:
        h.teardown()
        still = [c.name for c in h.children if c.alive()]
        assert not still, f"still running after teardown: {still}"


def journal(h: FleetHarness, rid: str, kind: str | None = None, task: str | None = None) -> list[dict]:
    """The entries of robot `rid`'s journal file (written on host B, read from the shared disk)."""
    p = h.journals / f"{rid}.jsonl"
    out = []
    for line in (p.read_text().splitlines() if p.exists() else []):
        try:
            e = json.loads(line)
        except ValueError:  # a line being written
            continue
        if (kind is None or e["kind"] == kind) and (task is None or e["task"] == task):
            out.append(e)
    return out


def events_of(h: FleetHarness, kind: EventKind, since: float) -> list:
    with h._lock:
        return [e for t, e in h.events if e.kind == kind and t >= since]


def test_a_cut_between_two_sites_longer_than_the_lease_loaded_tasks_delivered_the_rest_done_once_elsewhere(
        sites, two_sites):
    h = two_sites
    cut_off = ("b1", "b2")
    specs = [("P00", "K0", 24.0), ("P10", "K1", 28.0), ("P01", "K2", 44.0), ("P11", "K3", 48.0),
             ("P02", "K0", 64.0), ("P12", "K4", 68.0)]
    accepted = []
    for i, (p, d, dt) in enumerate(specs):
        rep = h.submit(SubmitTask(PICK[p], PACK[d], dt, True, 1.0, 1.0, [], f"t{i}"))
        assert rep.accepted, rep
        accepted.append(f"t{i}")

    # The moment to cut: a site-B robot carries an item and has tasks not yet picked in its chain.
    def carrying_with_more():
        st = h.status()
        return st if any((r := st.robots[rid]).loaded and r.chain for rid in cut_off) else None

    before = h.wait_for(carrying_with_more, 60, "a site-B robot loaded with more tasks in its chain")
    holders = {rid: r.loaded for rid, r in before.robots.items() if rid in cut_off and r.loaded}
    t_cut = time.monotonic()
    sites.isolate("b")
    try:
        # The coordinator sees site B's robots unreachable (not failed), their loaded tasks in doubt, and
        # hands what they had not loaded to robots it can reach.
        st = h.wait_for(lambda: (s := h.status()) and all(s.robots[r].unreachable_since is not None
                                                           for r in cut_off) and s, 30, "site B unreachable")
        assert all(st.robots[r].mode != "failed" for r in cut_off), st.robots
        reopened = {e.task for e in events_of(h, EventKind.TASK_REOPENED, t_cut)}
        assert reopened, "nothing of site B's chains was reopened"
        for rid, tid in holders.items():
            assert tid not in reopened and st.tasks[tid].state == "picked" and st.tasks[tid].robot == rid, \
                (rid, st.tasks[tid])

        def reassigned():
            s = h.status()
            return s if all(s.tasks[t].robot in ("k1", "k2") or s.tasks[t].state in TERMINAL
                            for t in reopened) else None

        h.wait_for(reassigned, 30, f"the reopened tasks {sorted(reopened)} given to k1/k2")
        # Keep it cut until each holder has delivered its item (its journal, on this machine's disk, says so)
        # and a while longer: an agent that kept its whole chain would set off to its next task by then.
        for rid, tid in holders.items():
            h.wait_for(lambda r=rid, t=tid: journal(h, r, "delivered", t), 60, f"{rid} delivering {tid} while cut off")
        t_last = time.monotonic()
        h.wait_for(lambda: time.monotonic() - max(t_cut + CUT_AT_LEAST, t_last + AFTER_DELIVERY) >= 0,
                   CUT_AT_LEAST + AFTER_DELIVERY + 5, "the cut to last")
        # What the cut-off robots did meanwhile, in their own words: nothing of the reopened tasks.
        for rid in cut_off:
            took = [e for e in journal(h, rid) if e["task"] in reopened and e["kind"] in ("started", "picked",
                                                                                        "delivered")]
            assert not took, f"{rid} kept working on reopened tasks while cut off: {took}\n{h.output(30)}"
    finally:
        sites.rejoin("b")
    cut_s = time.monotonic() - t_cut

    done = h.wait_for(lambda: (s := h.status()) and all(s.tasks[t].state in TERMINAL for t in accepted) and s,
                      150, "every accepted task ended")
    h.wait_for(lambda: all((r := h.status().robots[rid]).live and r.unreachable_since is None for rid in cut_off),
               30, "site B reachable again")
    h.by_name["world"].stop()  # flushes the pose record
    delivered: dict[str, set[str]] = {}
    actual: dict[str, float] = {}
    for r in h.reports_of("delivered"):
        delivered.setdefault(r.task, set()).add(r.robot)
        actual.setdefault(r.task, actual_of(r))
    failures = {t: (done.tasks[t].state, done.tasks[t].robot, done.tasks[t].reason) for t in accepted
                if done.tasks[t].state != "delivered"}
    assert not failures, f"{failures}\n{h.output(40)}"
    for t in accepted:
        assert len(delivered.get(t, ())) == 1, f"{t} delivered by {delivered.get(t)}: not exactly once"
        (rid,) = delivered[t]
        assert done.tasks[t].robot == rid, (t, done.tasks[t], rid)
        assert abs(done.tasks[t].actual - actual[t]) < 0.05, (t, done.tasks[t].actual, actual[t])
    # The loaded tasks: delivered by their holders, seen by the world at the point at that time.
    for rid, tid in holders.items():
        rec = done.tasks[tid]
        assert rec.robot == rid, (tid, rec)
        x, y = poses_at(h.record, rec.actual)[rid]
        assert math.hypot(x - rec.delivery[0], y - rec.delivery[1]) < 0.4, (tid, rid, (x, y), rec.delivery)
    # The reopened ones: by someone else, and no site-B body at the delivery point then.
    for tid in reopened:
        rec = done.tasks[tid]
        assert rec.robot not in cut_off, (tid, rec)
        at = poses_at(h.record, rec.actual)
        near = [r for r in cut_off if r in at and math.hypot(at[r][0] - rec.delivery[0],
                                                              at[r][1] - rec.delivery[1]) < 0.4]
        assert not near, f"{tid}: {near} at its delivery point at {rec.actual} as well"
    print(f"cut {cut_s:.1f} s; holders {holders}; reopened {sorted(reopened)} -> "
          f"{ {t: done.tasks[t].robot for t in sorted(reopened)} }")
