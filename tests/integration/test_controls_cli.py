"""The operator's controls as CLI commands against a real fleet (router, world, coordinator, agents on
loopback): `jitfleet cancel|decommission|recommission|clear|road`, their exit codes (0 done, 1 no coordinator,
2 usage, 3 refused) and one-line outputs; a decommissioned robot stays decommissioned across a coordinator
restart (the ledger); the dashboard's token rules; `jitfleet up` starts the dashboard and says where."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from coordinator.ledger import Ledger
from deploy.process import Child, free_port, python_module
from shared.msgs_fleet import SubmitTask
from tests.integration.test_fleet import CHG, PACK, PICK, _config, start_fleet

integration = pytest.mark.integration


def jf(fleet, *args: str, timeout: float = 5.0) -> tuple[int, str, str]:
    """Run `jitfleet ARGS --connect ... --ns ...`: (exit code, stdout, stderr)."""
    p = subprocess.run([sys.executable, "-m", "deploy.cli", *args, "--connect", fleet.endpoint, "--ns", fleet.ns,
                        "--timeout", str(timeout)], capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout.strip(), p.stderr.strip()


def one_line(out: str) -> str:
    lines = out.splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@integration
def test_cli_controls_exit_codes_and_one_line_outputs(fleet):
    start_fleet(fleet, n=2, speed="1")  # real time: the task below stays far from its pick-up for a while
    # cancel: unknown, then a task accepted far in the future (before its pick-up), then again (ended)
    rc, out, _ = jf(fleet, "cancel", "NOPE")
    assert rc == 3 and one_line(out) == "refused (not_found): no task 'NOPE'"
    rep = fleet.submit(SubmitTask(PICK["P55"], PACK["K7"], 400.0, True, 1.0, 1.0, [], "C1"))  # ~35 m away
    assert rep.accepted, rep
    rc, out, _ = jf(fleet, "cancel", "C1")
    assert rc == 0 and one_line(out).startswith("task C1 cancelled (") and "replanned" in out, out
    assert fleet.status().tasks["C1"].state == "cancelled"
    rc, out, _ = jf(fleet, "cancel", "C1")
    assert rc == 3 and one_line(out) == "refused (ended): task C1 has ended already (cancelled)"
    rc, out, _ = jf(fleet, "cancel", "C1", "--json")
    assert rc == 3 and json.loads(out)["code"] == "ended"
    # decommission / recommission
    rc, out, _ = jf(fleet, "decommission", "r1")
    assert rc == 0 and one_line(out) == "robot r1 takes no more work; 0 task(s) replanned", out
    assert fleet.status().robots["r1"].decommissioned
    rc, out, _ = jf(fleet, "decommission", "r1")
    assert rc == 3 and one_line(out) == "refused (already): robot r1 is decommissioned already"
    rc, out, _ = jf(fleet, "recommission", "r1")
    assert rc == 0 and one_line(out) == "robot r1 takes work again"
    assert not fleet.status().robots["r1"].decommissioned
    rc, out, _ = jf(fleet, "recommission", "r1")
    assert rc == 3 and one_line(out) == "refused (already): robot r1 is in service already"
    rc, out, _ = jf(fleet, "decommission", "r9")
    assert rc == 3 and one_line(out) == "refused (not_found): no robot 'r9'"
    # clear: refused for a live robot, done once it failed
    rc, out, _ = jf(fleet, "clear", "r2")
    assert rc == 3 and one_line(out).startswith("refused (not_failed): robot r2 is ")
    fleet.by_name["agent-r2"].signal(signal.SIGKILL)
    fleet.wait_for(lambda: fleet.status().robots["r2"].mode == "failed", 10, "r2 failed")
    rc, out, _ = jf(fleet, "clear", "r2")
    assert rc == 0 and one_line(out) == "robot r2's body is cleared from the world and the fleet"
    fleet.wait_for(lambda: "r2" not in fleet.status().robots, 5, "r2 forgotten")
    # roads: close (named), open, open again (unknown), a malformed rectangle is a usage error
    rc, out, _ = jf(fleet, "road", "close", "20,10,21,11", "--id", "R1")
    assert rc == 0 and "R1" in one_line(out), out
    fleet.wait_for(lambda: "R1" in fleet.world_status().closure_ids, 5, "R1 closed in the world")
    rc, out, _ = jf(fleet, "road", "open", "R1")
    assert rc == 0 and "R1" in one_line(out), out
    fleet.wait_for(lambda: "R1" not in fleet.world_status().closure_ids, 5, "R1 open in the world")
    rc, out, _ = jf(fleet, "road", "open", "R1")
    assert rc == 3 and one_line(out).startswith("refused (not_found): "), out
    rc, out, err = jf(fleet, "road", "close", "5,5,4,6")
    assert rc == 2 and "X0 < X1" in err and "Traceback" not in err
    # every control is an event on the bus
    fleet.wait_for(lambda: {"task_cancelled", "robot_decommissioned", "robot_recommissioned", "robot_cleared",
                            "road_closed", "road_opened", "control_refused"} <= {e.kind for _, e in fleet.events},
                   5, "the control events")
    # no coordinator: exit 1, one line on stderr, no traceback
    fleet.by_name["coordinator"].stop()
    rc, out, err = jf(fleet, "cancel", "C1", timeout=1.0)
    assert rc == 1 and out == "" and one_line(err).startswith("jitfleet cancel: no coordinator answered on "), err


@integration
def test_a_decommissioned_robot_stays_decommissioned_across_a_coordinator_restart(fleet, tmp_path):
    ledger = tmp_path / "ledger.sqlite"
    fleet.start_router()
    fleet.start_world("10")
    fleet.start_coordinator("--ledger", str(ledger))
    for rid, c in (("r1", CHG["C01"]), ("r2", CHG["C09"])):
        fleet.start_agent(rid, c, charger=f"{c[0]},{c[1]}")
    fleet.wait_for(lambda: (st := fleet.status()) is not None and all(
        st.robots.get(r) is not None and st.robots[r].live for r in ("r1", "r2")), 20, "both agents registered")
    rc, out, _ = jf(fleet, "decommission", "r1")
    assert rc == 0, out
    fleet.by_name["coordinator"].stop()
    fleet.start_coordinator("--ledger", str(ledger))  # the same ledger: a restart
    st = fleet.wait_for(lambda: (s := fleet.status()) is not None and s.robots.get("r1") is not None
                        and s.robots["r1"].live and s, 20, "r1 known to the new coordinator")
    assert st.robots["r1"].decommissioned and not st.robots["r2"].decommissioned
    # it takes no work: a task beside r1's charger goes to r2
    rep = fleet.submit(SubmitTask(PICK["P00"], PACK["K1"], 300.0, True, 1.0, 1.0, [], "D1"))
    assert rep.accepted and rep.robot == "r2", rep
    rc, out, _ = jf(fleet, "recommission", "r1")
    assert rc == 0, out
    led = Ledger(ledger)
    try:
        assert [c[:3] for c in led.controls()] == [("decommission", "r1", True), ("recommission", "r1", True)]
        assert json.loads(led.get_meta("decommissioned") or "null") == []
    finally:
        led.close()


def test_the_dashboard_refuses_to_listen_off_loopback_without_a_token():
    p = subprocess.run(python_module("deploy.dashboard.server", "--listen", f"0.0.0.0:{free_port()}"),
                       capture_output=True, text=True, timeout=60, env={**os.environ, "JITFLEET_DASHBOARD_TOKEN": ""})
    assert p.returncode == 2 and "needs --token" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert "READY" not in p.stdout


@integration
def test_the_dashboard_checks_its_bearer_token(fleet):
    fleet.start_router()
    fleet.start_coordinator("--no-world")
    port = free_port()
    fleet.start("dashboard", python_module("deploy.dashboard.server", "--connect", fleet.endpoint, "--ns", fleet.ns,
                                           "--listen", f"0.0.0.0:{port}", "--token", "s3cret"))
    base = f"http://127.0.0.1:{port}"
    with httpx.Client(base_url=base, timeout=20.0) as api:
        r = api.get("/api/status")
        assert r.status_code == 401 and "token" in r.json()["error"]
        assert api.get("/api/status", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert api.post("/api/tasks/X/cancel").status_code == 401
        assert api.get("/api/events").status_code == 401
        ok = fleet.wait_for(lambda: (x := api.get("/api/status", headers={"Authorization": "Bearer s3cret"}))
                            .status_code == 200 and x, 10, "status with the token")
        assert "robots" in ok.json()
        assert api.get("/api/tasks", params={"token": "s3cret"}).status_code == 200  # the page's EventSource way
        assert api.get("/").status_code == 200  # the page itself, which asks for the token


def _up_config(tmp_path):
    src = open("deploy/configs/fleet.toml").read()
    src = src.replace('router = "tcp/127.0.0.1:7447"', f'router = "tcp/127.0.0.1:{free_port()}"')
    src = src.replace('ns = "demo"', f'ns = "up{free_port()}"').replace('map = "warehouse.yaml"', "")
    return _config(tmp_path, src)


@integration
@pytest.mark.parametrize("dashboard", [True, False], ids=["dashboard", "no-dashboard"])
def test_jitfleet_up_starts_the_dashboard_and_prints_its_url(tmp_path, dashboard):
    port = free_port()
    extra = ["--dashboard-listen", f"127.0.0.1:{port}"] if dashboard else ["--no-dashboard"]
    up = Child("up", [sys.executable, "-m", "deploy.cli", "up", _up_config(tmp_path), "--duration", "300",
                      "--view-every", "1", *extra])
    try:
        up.wait_for(lambda ln: ln.startswith("fleet up:"), 120)
        if dashboard:
            assert f"dashboard http://127.0.0.1:{port}/" in up.lines, up.lines[-20:]
            assert any(ln.startswith("started dashboard ") for ln in up.lines)
            deadline, r = time.monotonic() + 30.0, None
            while time.monotonic() < deadline:  # the fleet is up: the dashboard reaches its coordinator
                r = httpx.get(f"http://127.0.0.1:{port}/api/status", timeout=20.0)
                if r.status_code == 200:
                    break
                time.sleep(0.2)
            assert r is not None and r.status_code == 200 and {"r1", "c1"} <= set(r.json()["robots"]), r
        else:
            assert not any(ln.startswith(("dashboard ", "started dashboard")) for ln in up.lines), up.lines
    finally:
        up.stop()
    assert up.proc.returncode is not None
