"""The distributed fleet with real processes over a real router on loopback (issue 4).

Each test gets a free port and its own namespace; every process is torn down by the `fleet` fixture
(tests/integration/conftest.py) even when the test fails.
"""

from __future__ import annotations

import signal
import time

import pytest

from shared.maps import OccupancyMap, default_map_path
from shared.msgs_fleet import Assignment, SubmitTask, TaskMsg
from shared.wire import encode

pytestmark = pytest.mark.integration

MAP = OccupancyMap.load(default_map_path())
PICK = MAP.station_points("pickup")
PACK = MAP.station_points("packing")
CHG = MAP.station_points("charging")


def actual_of(report) -> float:
    return float(report.detail.rsplit("actual=", 1)[1])


def test_agent_drives_its_body_in_the_world_and_delivers_at_the_exact_time(fleet):
    """No coordinator: a scripted assignment; the agent's body goes pick-up -> delivery in sim2d."""
    fleet.start_router()
    fleet.start_world("10")
    fleet.start_agent("r1", CHG["C01"])
    t0 = fleet.wait_for(lambda: fleet.reports_of("state", "r1"), 10, "a state report")[-1].t
    task = TaskMsg("a", PICK["P00"], PACK["K0"], t0 + 40.0, 2.0, 2.0)
    fleet.session.put(fleet.keys.assignment, encode(Assignment(1, t0, {"r1": "a"}, {}, [task], [], [])))
    d = fleet.wait_for(lambda: fleet.reports_of("delivered", "r1", "a"), 15, "the delivery")[0]
    assert abs(actual_of(d) - task.delivery_time) <= 0.5, d.detail
    kinds = [r.kind for r in fleet.reports_of(robot="r1") if r.kind != "state"]
    assert kinds[:3] == ["started", "picked", "delivered"]
    picked = fleet.reports_of("picked", "r1", "a")[0]
    assert abs(picked.pose[0] - PICK["P00"][0]) < 0.3 and abs(picked.pose[1] - PICK["P00"][1]) < 0.3
    assert abs(d.pose[0] - PACK["K0"][0]) < 0.3 and abs(d.pose[1] - PACK["K0"][1]) < 0.3
    # after unloading it goes to rest at its charger
    fleet.wait_for(lambda: fleet.reports_of("resting", "r1"), 15, "resting at the charger")


def start_fleet(fleet, n=3, speed="10"):
    fleet.start_router()
    fleet.start_world(speed)
    fleet.start_coordinator()
    chargers = [CHG["C01"], CHG["C09"], CHG["C17"], CHG["C02"], CHG["C10"]][:n]
    for i, c in enumerate(chargers):
        fleet.start_agent(f"r{i + 1}", c, charger=f"{c[0]},{c[1]}")
    # every agent registered and live at the coordinator
    fleet.wait_for(lambda: (st := fleet.status()) is not None and all(
        st.robots.get(f"r{i + 1}", {}).get("live") for i in range(n)), 20, "all agents registered")


def submit(fleet, pickup, delivery, in_s, tid, lt=2.0, ut=2.0, skills=()):
    rep = fleet.submit(SubmitTask(PICK[pickup], PACK[delivery], in_s, True, lt, ut, list(skills), tid))
    return rep


def task_states(fleet):
    st = fleet.status()
    return {} if st is None else {tid: t["state"] for tid, t in st.tasks.items()}


def test_three_agents_deliver_every_task_on_time(fleet):
    start_fleet(fleet)
    specs = [("P00", "K0", 45.0, "a"), ("P14", "K4", 55.0, "b"), ("P22", "K2", 50.0, "c"), ("P31", "K1", 110.0, "d")]
    for p, d, dt, tid in specs:
        rep = submit(fleet, p, d, dt, tid)
        assert rep.accepted, rep
        assert rep.robot in ("r1", "r2", "r3") and rep.planned
    fleet.wait_for(lambda: all(s in ("delivered", "late", "failed") for s in task_states(fleet).values())
                   and len(task_states(fleet)) == 4, 40, "every task finished")
    st = fleet.status()
    for tid in "abcd":
        t = st.tasks[tid]
        assert t["state"] == "delivered", (tid, t)
        assert abs(t["actual"] - t["delivery_time"]) <= 0.5, (tid, t)
    # the agents' own reports agree: delivered at the exact time, each by the robot that started it
    for tid in "abcd":
        started = fleet.reports_of("started", task=tid)
        delivered = fleet.reports_of("delivered", task=tid)
        assert len(delivered) == 1 and started[-1].robot == delivered[0].robot


def test_kill_9_mid_chain_others_take_over_and_the_restarted_agent_rejoins_as_rest(fleet):
    start_fleet(fleet)
    # spaced in time: the fewest-robots plan gives all three to one robot, in one chain
    for p, d, dt, tid in [("P00", "K0", 40.0, "a"), ("P01", "K1", 110.0, "b"), ("P02", "K2", 170.0, "c")]:
        rep = submit(fleet, p, d, dt, tid)
        assert rep.accepted, rep
    st = fleet.status()
    holder = st.tasks["a"]["robot"]
    assert st.tasks["b"]["robot"] == holder and st.tasks["c"]["robot"] == holder, st.tasks
    fleet.wait_for(lambda: fleet.reports_of("picked", holder, "a"), 20, f"{holder} loading task a")
    victim = fleet.by_name[f"agent-{holder}"]
    t_kill = time.monotonic()
    victim.signal(signal.SIGKILL)
    victim.proc.wait(5)
    # the coordinator sees the token vanish: robot failed, the loaded task failed with that reason
    st = fleet.wait_for(lambda: (s := fleet.status()) and s.robots[holder]["mode"] == "failed" and s, 5,
                        f"{holder} marked failed")
    detection = time.monotonic() - t_kill
    assert detection < 2.0, detection
    fleet.wait_for(lambda: task_states(fleet).get("a") == "failed", 5, "task a failed")
    st = fleet.status()
    assert "board" in st.tasks["a"]["reason"] or "loaded" in st.tasks["a"]["reason"] or \
        holder in st.tasks["a"]["reason"], st.tasks["a"]
    # its unloaded tasks go to the others and are delivered on time
    fleet.wait_for(lambda: all(task_states(fleet).get(t) in ("delivered", "late", "failed") for t in "bc"), 40,
                   "b and c finished")
    st = fleet.status()
    for tid in "bc":
        t = st.tasks[tid]
        assert t["state"] == "delivered" and t["robot"] != holder, (tid, t)
        assert abs(t["actual"] - t["delivery_time"]) <= 0.5, (tid, t)
    # the world keeps the failed body as an obstacle until the agent restarts
    fleet.wait_for(lambda: any(b.id == holder and b.failed for b in fleet.world_status().robots), 5,
                   "the body failed in the world")
    # a restarted agent with the same id rejoins as a rest robot
    fleet.start_agent(holder, None, "--mode", "rest", name=f"agent-{holder}-2",
                      charger=",".join(map(str, CHG["C01"])))
    fleet.wait_for(lambda: (s := fleet.status()) and s.robots[holder]["live"] and
                   s.robots[holder]["mode"] == "rest", 15, f"{holder} back as rest")


def test_rejections_name_the_specific_reason(fleet):
    start_fleet(fleet, n=2)
    rep = submit(fleet, "P00", "K0", 60.0, "cold1", skills=["cold"])
    assert not rep.accepted and "cold" in rep.reason, rep
    rep = submit(fleet, "P55", "K0", 3.0, "soon")  # 30 m away, 3 s
    assert not rep.accepted and rep.code and rep.reason, rep
    assert any(w in rep.reason for w in ("late", "short", "s ")), rep
    rep = submit(fleet, "P00", "K0", 60.0, "ok1")
    assert rep.accepted, rep
    rep = submit(fleet, "P00", "K0", 80.0, "ok1")
    assert not rep.accepted and "ok1" in rep.reason, rep  # duplicate id
    st = fleet.status()
    assert st.tasks["cold1"]["state"] == "rejected" if "cold1" in st.tasks else True
