"""The demo's two scenarios on a real local fleet (router, world, coordinator, one agent process per robot),
at maximum world speed in lockstep (the world advances only when every agent has answered the last poses,
and holds while a plan is in flight or a submission is due: sim2d/README.md), asserting on the written
report."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from coordinator.solver import solve
from deploy.demo import SCENARIOS
from deploy.scenario import load_scenario, run_scenario
from shared.bus.node import StopFlag
from shared.costs import build_problem
from shared.maps import OccupancyMap
from shared.model import Mode, Robot, Task

pytestmark = pytest.mark.integration


def _run(name: str, tmp_path_factory) -> tuple[dict, Path, str]:
    out = io.StringIO()
    run_dir = tmp_path_factory.mktemp(name)
    rc, run_dir = run_scenario(SCENARIOS / f"{name}.toml", run_dir, speed="max", out=out,
                               stop=StopFlag(install=False))
    text = out.getvalue()
    assert rc == 0, f"scenario {name} failed:\n{text[-3000:]}"
    run = json.loads((run_dir / "run.json").read_text())
    world_log = (run_dir / "logs" / "world.log").read_text()
    assert "speed=max" in world_log and "lockstep=1" in world_log, world_log[-2000:]
    assert all(p["rc"] is not None for p in run["processes"].values()), f"processes left running: {run['processes']}"
    return json.loads((run_dir / "report.json").read_text()), run_dir, text


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    return _run("paper", tmp_path_factory)


@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    return _run("stream", tmp_path_factory)


def _plots_ok(rep: dict, run_dir: Path) -> None:
    for name in ("map.png", "active.png", "ruf.png"):
        p = run_dir / name
        assert p.exists() and p.stat().st_size > 5000, f"{name} missing or tiny"
        with Image.open(p) as im:
            im.verify()
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 400 and im.size[1] > 200
            assert len(np.unique(np.asarray(im.convert("L")))) > 8, f"{name} is blank"
    assert set(rep["files"]) >= {"report", "map", "active", "ruf"}


def _offline_feasible(scen) -> set[str]:
    """Tasks the planning core finds feasible from the initial poses at t = 0 (the paper's worked plan)."""
    omap = OccupancyMap.load(scen.fleet.map)
    robots = [Robot(r.id, r.pose, r.speed, r.radius, frozenset(r.skills), Mode.ACTIVE) for r in scen.fleet.robots]
    tasks = [Task(t.id, t.pickup, t.delivery, t.delivery_time, t.load_time, t.unload_time, frozenset(t.skills))
             for t in scen.tasks]
    plan = solve(build_problem(robots, tasks, 0.0, omap, scen.fleet.speed_factor))
    return set(plan.robot_of())


def test_paper_every_feasible_task_on_time_with_at_most_4_robots(paper):
    rep, run_dir, text = paper
    scen = load_scenario(SCENARIOS / "paper.toml")
    feasible = _offline_feasible(scen)
    assert len(feasible) == 7, f"offline the paper's 7 tasks should all be feasible, got {sorted(feasible)}"
    by_id = {t["id"]: t for t in rep["tasks"]}
    assert set(by_id) == {f"T{i}" for i in range(7)}
    for tid in sorted(feasible):
        t = by_id[tid]
        assert t["outcome"] == "delivered", f"{tid}: {t['outcome']} ({t.get('reason')})\n{text[-2000:]}"
        assert abs(t["lateness"]) <= rep["lateness"]["tolerance_s"], (t, text[-2000:])
    assert rep["counts"]["delivered"] == 7 and rep["on_time_share"] == 1.0, (rep["counts"], text[-2000:])
    assert 1 <= rep["robots_active_max"] <= 4 and rep["robots_used_max"] <= 4, (
        rep["robots_active_max"], rep["robots_used_max"], text[-2000:])
    # the transform was applied, said and checked
    assert rep["transform"] == {"scale": 1.0, "offset": [5.0, 18.5], "source": rep["transform"]["source"]}
    assert "p_map = 1 * p_file + (5, 18.5)" in text
    assert by_id["T0"]["pickup"] == [9.0, 19.5] and by_id["T0"]["source"]["pickup"] == [4.0, 1.0]
    # metrics come from the run: distances driven from the pose record, RUF shares sum to 100
    assert rep["distance"]["driven_m"] > 0.5 * rep["distance"]["planned_m"] > 0, rep["distance"]
    assert abs(sum(rep["ruf"]["n_percent"].values()) - 100.0) < 0.1
    assert rep["planning"]["plans"] >= 1 and rep["planning"]["solve_ms"]["n"] >= 1
    _plots_ok(rep, run_dir)


def test_stream_every_task_on_time_or_rejected_or_failed_with_a_reason(stream):
    rep, run_dir, text = stream
    scen = load_scenario(SCENARIOS / "stream.toml")
    c = rep["counts"]
    assert c["total"] == len(scen.tasks) >= 8
    assert c["delivered"] + c["late"] + c["failed"] + c["rejected"] + c["unfinished"] == c["total"] and c["sum_ok"]
    bad = [(t["id"], t["outcome"], t.get("reason")) for t in rep["tasks"]
           if not (t["outcome"] == "delivered" or (t["outcome"] in ("rejected", "failed") and t.get("reason")))]
    assert not bad, f"tasks neither on time nor rejected/failed with a reason: {bad}\n{text[-2500:]}"
    assert c["delivered"] >= c["total"] // 2, f"fewer than half on time: {c}"
    # a heterogeneous fleet: two classes with different speeds, radii and skills
    classes = {(r["speed"], r["radius"], tuple(r["skills"])) for r in rep["robots"]}
    assert len(classes) >= 2
    # the kill: detected, and the dead robot did nothing afterwards
    kill = next(e for e in rep["events"] if e["kind"] == "kill")
    assert kill["ok"] and kill["detection_world_s"] is not None and kill["detection_world_s"] < 10.0, kill
    dead = next(r for r in rep["robots"] if r["id"] == kill["robot"])
    assert dead["failed_at"] is not None
    for t in rep["tasks"]:
        if t.get("robot") == kill["robot"] and t["outcome"] == "delivered":
            assert t["actual"] <= kill["t"] + 1.0
    for t in kill["tasks_reopened"]:
        assert t["outcome"] in ("delivered", "failed"), t  # replanned: done by another robot, or failed with a reason
    # the road closure: the coordinator saw both map changes and replanned
    close = next(e for e in rep["events"] if e["kind"] == "close_road")
    reopen = next(e for e in rep["events"] if e["kind"] == "open_road")
    assert close["ok"] and close["map_changed_at"] is not None and close["replanned_at"] is not None, close
    assert reopen["ok"] and reopen["map_changed_at"] is not None, reopen
    _plots_ok(rep, run_dir)
