"""The distributed fleet with real processes over a real router on loopback (issue 4).

Each test gets a free port and its own namespace; every process is torn down by the `fleet` fixture
(tests/integration/conftest.py) even when the test fails.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time

import pytest

from deploy.launcher import commands, load_config, main
from deploy.process import Child, free_port
from shared.msgs_fleet import Assignment, SubmitTask, TaskMsg, TaskTable
from shared.wire import encode
from tests.integration.stations import CHG, PACK, PICK

integration = pytest.mark.integration


def actual_of(report) -> float:
    return float(report.detail.rsplit("actual=", 1)[1])


@integration
def test_agent_drives_its_body_in_the_world_and_delivers_at_the_exact_time(fleet):
    """No coordinator: a scripted assignment; the agent's body goes pick-up -> delivery in sim2d."""
    fleet.start_router()
    fleet.start_world("10")
    fleet.start_agent("r1", CHG["C01"])
    t0 = fleet.wait_for(lambda: fleet.reports_of("state", "r1"), 10, "a state report")[-1].t
    task = TaskMsg("a", PICK["P00"], PACK["K0"], t0 + 40.0, 2.0, 2.0)
    fleet.session.put(fleet.keys.assignment, encode(Assignment(1, t0, {"r1": "a"}, {}, TaskTable.of([task]), [], [])))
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
        (r := st.robots.get(f"r{i + 1}")) is not None and r.live for i in range(n)), 20, "all agents registered")


def submit(fleet, pickup, delivery, in_s, tid, lt=2.0, ut=2.0, skills=()):
    rep = fleet.submit(SubmitTask(PICK[pickup], PACK[delivery], in_s, True, lt, ut, list(skills), tid))
    return rep


def task_states(fleet):
    st = fleet.status()
    return {} if st is None else {tid: t.state for tid, t in st.tasks.items()}


@integration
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
        assert t.state == "delivered", (tid, t)
        assert abs(t.actual - t.delivery_time) <= 0.5, (tid, t)
    # the agents' own reports agree: delivered at the exact time, each by the robot that started it
    for tid in "abcd":
        started = fleet.reports_of("started", task=tid)
        delivered = fleet.reports_of("delivered", task=tid)
        assert len(delivered) == 1 and started[-1].robot == delivered[0].robot


@integration
def test_kill_9_mid_chain_others_take_over_and_the_restarted_agent_rejoins_as_rest(fleet):
    start_fleet(fleet)
    # spaced in time: the fewest-robots plan gives all three to one robot, in one chain
    for p, d, dt, tid in [("P00", "K0", 40.0, "a"), ("P01", "K1", 110.0, "b"), ("P02", "K2", 170.0, "c")]:
        rep = submit(fleet, p, d, dt, tid)
        assert rep.accepted, rep
    st = fleet.status()
    holder = st.tasks["a"].robot
    assert st.tasks["b"].robot == holder and st.tasks["c"].robot == holder, st.tasks
    fleet.wait_for(lambda: fleet.reports_of("picked", holder, "a"), 20, f"{holder} loading task a")
    victim = fleet.by_name[f"agent-{holder}"]
    t_kill = time.monotonic()
    victim.signal(signal.SIGKILL)
    victim.proc.wait(5)
    # the coordinator sees the token vanish: unreachable at once, the loaded task in doubt until its delivery
    # time + tolerance + grace, then the robot failed and the task failed with that reason
    st = fleet.wait_for(lambda: (s := fleet.status()) and s.robots[holder].unreachable_since is not None and s, 5,
                        f"{holder} marked unreachable")
    detection = time.monotonic() - t_kill
    assert detection < 2.0, detection
    assert st.tasks["a"].state == "picked" and st.robots[holder].in_doubt_until >= st.tasks["a"].delivery_time
    fleet.wait_for(lambda: task_states(fleet).get("a") == "failed", 20, "task a failed")
    assert fleet.status().robots[holder].mode == "failed"
    st = fleet.status()
    assert "board" in st.tasks["a"].reason or "loaded" in st.tasks["a"].reason or \
        holder in st.tasks["a"].reason, st.tasks["a"]
    # its unloaded tasks go to the others and are delivered on time
    fleet.wait_for(lambda: all(task_states(fleet).get(t) in ("delivered", "late", "failed") for t in "bc"), 40,
                   "b and c finished")
    st = fleet.status()
    for tid in "bc":
        t = st.tasks[tid]
        assert t.state == "delivered" and t.robot != holder, (tid, t)
        assert abs(t.actual - t.delivery_time) <= 0.5, (tid, t)
    # the world keeps the failed body as an obstacle until the agent restarts
    fleet.wait_for(lambda: any(b.id == holder and b.failed for b in fleet.world_status().robots), 5,
                   "the body failed in the world")
    # a restarted agent with the same id rejoins as a rest robot
    fleet.start_agent(holder, None, "--mode", "rest", name=f"agent-{holder}-2",
                      charger=",".join(map(str, CHG["C01"])))
    fleet.wait_for(lambda: (s := fleet.status()) and s.robots[holder].live and
                   s.robots[holder].mode == "rest", 15, f"{holder} back as rest")


@integration
def test_rejections_name_the_specific_reason(fleet):
    start_fleet(fleet, n=2)
    rep = submit(fleet, "P00", "K0", 60.0, "cold1", skills=["cold"])
    assert not rep.accepted and rep.code == "missing_skill" and "needs skills ['cold']" in rep.reason, rep
    rep = submit(fleet, "P55", "K0", 3.0, "soon")  # 30 m away, 3 s
    assert not rep.accepted and rep.code == "too_late", rep
    assert "the best placed robot with the skills" in rep.reason and "after the delivery time" in rep.reason, rep
    rep = submit(fleet, "P00", "K0", 60.0, "ok1")
    assert rep.accepted, rep
    rep = submit(fleet, "P00", "K0", 80.0, "ok1")
    assert not rep.accepted and "ok1" in rep.reason, rep  # duplicate id
    st = fleet.status()
    assert st.tasks["cold1"].state == "rejected" and st.tasks["cold1"].code == "missing_skill", st.tasks.get("cold1")
    assert st.tasks["soon"].state == "rejected" and st.tasks["ok1"].state in ("planned", "started", "picked",
                                                                             "delivered")


# --- the launcher -------------------------------------------------------------------------------
def _config(tmp_path, body: str) -> str:
    p = tmp_path / "fleet.toml"
    p.write_text(body)
    return str(p)


def test_launcher_rejects_a_bad_config_with_clear_lines(tmp_path, capsys):
    path = _config(tmp_path, """
map = "missing.yaml"
colour = "red"
[classes.std]
speed = 1.0
wheels = 4
[[robots]]
id = "r1"
class = "std"
pose = [1.2, 3.0]
[[robots]]
id = "r1"
pose = [1.2, 6.0]
[[robots]]
id = "r3"
class = "nope"
pose = [1.2, 9.0]
""")
    assert main([path]) == 2
    err = capsys.readouterr().err
    assert "unknown field(s) ['colour']" in err
    assert "missing.yaml does not exist" in err
    assert "classes.std: unknown field(s) ['wheels']" in err
    assert "robot 'r1': duplicate robot id" in err
    assert "robot 'r3': unknown class 'nope'" in err
    path = _config(tmp_path, """
[[robots]]
id = "r1"
pose = [0.05, 0.05]
[[tasks]]
submit_at = 1.0
pickup = "P99"
delivery = "K0"
delivery_time = "+x"
""")
    assert main([path]) == 2
    err = capsys.readouterr().err
    assert "pose" in err and ("obstacle" in err or "radius" in err)
    assert "no station named 'P99'" in err and "'+x' is not '+seconds'" in err


def test_launcher_assigns_distinct_chargers():
    cfg = load_config("deploy/configs/fleet.toml")
    chargers = [r.charger for r in cfg.robots]
    assert len(set(chargers)) == len(chargers) == 4
    names = [n for n, _ in commands(cfg)]
    assert names == ["router", "world", "coordinator", "agent-r1", "agent-r2", "agent-c1", "agent-c2"]


@integration
def test_jitfleet_up_runs_the_scripted_fleet_and_writes_the_final_status(tmp_path):
    src = open("deploy/configs/fleet.toml").read()
    src = src.replace('router = "tcp/127.0.0.1:7447"', f'router = "tcp/127.0.0.1:{free_port()}"')
    src = src.replace('ns = "demo"', f'ns = "up{free_port()}"').replace('map = "warehouse.yaml"', "")
    path = _config(tmp_path, src)
    out = tmp_path / "status.json"
    up = Child("up", [sys.executable, "-m", "deploy.cli", "up", path, "--duration", "300", "--until-done",
                      "--json-status", str(out), "--view-every", "1", "--no-dashboard"])  # not on the
    # fixed default port 8765 (another run may hold it); tests/integration/test_controls_cli.py tests the dashboard
    try:
        for name in ("router", "world", "coordinator", "agent-r1", "agent-c2"):
            line = up.wait_for(lambda ln, n=name: ln.startswith(f"started {n} "), 60)
            assert "pid" in line
        up.wait_for(lambda ln: ln.startswith("fleet up:"), 30)
        up.wait_for(lambda ln: "every scripted task has ended" in ln, 120)
        assert up.proc.wait(60) == 0, up.lines[-20:]
    finally:
        up.stop()
    st = json.loads(out.read_text())
    assert {r["task"] for r in st["submitted"]} == {"t1", "t2", "t3", "t4"}
    assert all(r["accepted"] for r in st["submitted"]), st["submitted"]
    for tid in ("t1", "t2", "t3", "t4"):
        assert st["tasks"][tid]["state"] == "delivered", st["tasks"][tid]
    assert st["tasks"]["t3"]["robot"] in ("c1", "c2")  # the cold task went to the cold class
    assert any(ln.startswith("r1 ") for ln in up.lines)  # the one-line-per-robot view
    assert sum(ln.startswith("stopped ") for ln in up.lines) == 7


@integration
def test_jitfleet_up_restarts_a_crashed_coordinator_on_its_ledger_and_says_so(tmp_path):
    """Issue 11, supervision: `kill -9` of the coordinator under `jitfleet up`: restarted with back-off, with
    its own command line and ledger file; the live view says so, and the accepted tasks are all delivered."""
    src = open("deploy/configs/fleet.toml").read()
    src = src.replace('router = "tcp/127.0.0.1:7447"', f'router = "tcp/127.0.0.1:{free_port()}"')
    src = src.replace('ns = "demo"', f'ns = "sup{free_port()}"').replace('map = "warehouse.yaml"', "")
    ledger = tmp_path / "ledger.sqlite"
    src = src.replace('args = ["--ledger", ":memory:"]', f'args = ["--ledger", "{ledger}"]')
    path = _config(tmp_path, src)
    out = tmp_path / "status.json"
    up = Child("up", [sys.executable, "-m", "deploy.cli", "up", path, "--duration", "300", "--until-done",
                      "--json-status", str(out), "--view-every", "1"])
    try:
        line = up.wait_for(lambda ln: ln.startswith("started coordinator "), 60)
        pid = int(line.split("pid")[1].split()[0])
        up.wait_for(lambda ln: " submitted " in ln and "accepted" in ln, 90)
        os.kill(pid, signal.SIGKILL)
        up.wait_for(lambda ln: ln.startswith("supervisor: restarting coordinator in 1 s"), 20)
        back = up.wait_for(lambda ln: ln.startswith("supervisor: restarted coordinator pid"), 60)
        assert int(back.split("pid")[1].split()[0]) != pid
        up.wait_for(lambda ln: "supervisor: coordinator restarted 1x" in ln, 30)  # in the live view
        up.wait_for(lambda ln: "every scripted task has ended" in ln, 180)
        assert up.proc.wait(60) == 0, up.lines[-20:]
    finally:
        up.stop()
    st = json.loads(out.read_text())
    for rep in st["submitted"]:
        if rep["accepted"]:
            assert st["tasks"][rep["task"]]["state"] == "delivered", (rep, st["tasks"][rep["task"]])
