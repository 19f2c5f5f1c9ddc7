"""Issue 11, supervision of the world: `jitfleet up --supervise-world` restarts a world killed with `kill -9`.

The restarted world comes back empty with its clock at the fleet's time (never back to 0) and appends to its
pose record; each agent finds its body missing and respawns it where it stands, keeping its chain (the
coordinator never lost it); the live view says so and every accepted scripted task is still delivered.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys

import pytest

from deploy.process import Child, free_port

pytestmark = pytest.mark.integration
ROBOTS = ("r1", "r2", "c1", "c2")


def test_jitfleet_up_supervise_world_restarts_a_killed_world_and_the_fleet_delivers(tmp_path):
    src = open("deploy/configs/fleet.toml").read()
    src = src.replace('router = "tcp/127.0.0.1:7447"', f'router = "tcp/127.0.0.1:{free_port()}"')
    src = src.replace('ns = "demo"', f'ns = "wsup{free_port()}"').replace('map = "warehouse.yaml"', "")
    record = tmp_path / "poses.jsonl"
    src = src.replace("[coordinator]", f'[world]\nargs = ["--record", "{record}"]\n\n[coordinator]', 1)
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(src)
    out = tmp_path / "status.json"
    up = Child("up", [sys.executable, "-m", "deploy.cli", "up", str(cfg), "--duration", "400", "--until-done",
                      "--json-status", str(out), "--view-every", "1", "--no-dashboard", "--insecure",
                      "--supervise-world", "--world-speed", "3"])
    try:
        line = up.wait_for(lambda ln: ln.startswith("started world "), 60)
        pid = int(re.search(r"pid (\d+)", line).group(1))
        up.wait_for(lambda ln: " submitted " in ln and "accepted" in ln, 120)
        os.kill(pid, signal.SIGKILL)
        up.wait_for(lambda ln: ln.startswith("supervisor: restarting world in 1 s"), 20)
        back = up.wait_for(lambda ln: ln.startswith("supervisor: restarted world pid"), 60)
        assert int(re.search(r"pid (\d+)", back).group(1)) != pid
        up.wait_for(lambda ln: "every scripted task has ended" in ln, 240)
        assert up.proc.wait(60) == 0, up.lines[-20:]
    finally:
        up.stop()
    assert any("supervisor: world restarted 1x" in ln for ln in up.lines), "not in the live view"
    st = json.loads(out.read_text())
    accepted = [r for r in st["submitted"] if r["accepted"]]
    assert accepted
    for rep in accepted:
        rec = st["tasks"][rep["task"]]
        assert rec["state"] == "delivered", (rep["task"], rec["state"], rec["robot"], rec["reason"])
    # The record goes on: one file, world time never running backwards across the restart; the new world
    # starts empty (its first sample) and every agent's body is back in it after.
    lines = [json.loads(ln) for ln in record.read_text().splitlines() if ln.strip()]
    ts = [d["t"] for d in lines]
    assert len(ts) > 10 and all(b >= a - 1e-6 for a, b in zip(ts, ts[1:])), "world time ran backwards"
    restart = next(i for i in range(1, len(lines)) if lines[i - 1]["poses"] and not lines[i]["poses"])
    assert ts[restart] > 1.0, "the restarted world's clock began at 0"
    after = set().union(*(d["poses"] for d in lines[restart:]))
    assert after == set(ROBOTS), after
