"""Scenario files, the report, RUF and replay without processes."""

from __future__ import annotations

import json
import math

import pytest
from PIL import GifImagePlugin, Image

from deploy.demo import SCENARIOS
from deploy.errors import ConfigError
from deploy.replay import render
from deploy.report import build_report, ruf_from_intervals, write_report
from deploy.ruf import run_study
from deploy.scenario import load_scenario
from shared.maps import OccupancyMap, default_map_path


def test_paper_scenario_is_shifted_onto_free_space():
    s = load_scenario(SCENARIOS / "paper.toml")
    omap = OccupancyMap.load(s.fleet.map)
    assert len(s.tasks) == 7 and len(s.fleet.robots) == 4
    assert [t.delivery_time for t in s.tasks] == [35, 50, 60, 75, 100, 120, 140]
    assert [(t.load_time, t.unload_time) for t in s.tasks] == [(1, 1), (1, 2), (1, 1), (2, 1), (2, 2), (1, 1), (1, 1)]
    r0 = next(r for r in s.fleet.robots if r.id == "R0")
    assert r0.pose == (7.0, 18.15)  # (2, -0.35) + (5, 18.5)
    for t in s.tasks:
        for p in (t.pickup, t.delivery):
            assert omap.is_free(p, 0.105 + 0.5), (t.id, p)
    assert any("p_map = 1 * p_file + (5, 18.5)" in n for n in s.notes)


def test_stream_scenario_generates_a_heterogeneous_poisson_stream():
    s = load_scenario(SCENARIOS / "stream.toml")
    assert len(s.tasks) >= 8
    assert {e.kind for e in s.events} == {"kill", "close_road", "open_road"}
    assert any(t.skills == ["cold"] for t in s.tasks) and any(not t.skills for t in s.tasks)
    assert all(t.delivery_time - t.submit_at >= 100 for t in s.tasks)
    assert len({(r.speed, r.radius, tuple(r.skills)) for r in s.fleet.robots}) == 2
    again = load_scenario(SCENARIOS / "stream.toml")
    assert [(t.id, t.submit_at, t.pickup) for t in again.tasks] == [(t.id, t.submit_at, t.pickup) for t in s.tasks]


def test_bad_scenarios_are_refused_with_reasons(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('name = "bad"\n[[robots]]\nid = "a"\npose = [1.2, 3.0]\n'
                 '[[tasks]]\npickup = [9.0, 5.5]\ndelivery = "NOPE"\ndelivery_time = 10\n'
                 '[[events]]\nkind = "kill"\nrobot = "zz"\nat = 1\n[generator]\nrate = 1\nbogus = 2\n')
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    text = " | ".join(e.value.errors)
    assert "no station named 'NOPE'" in text
    assert "robot must be one of ['a']" in text
    assert "unknown field(s) ['bogus']" in text


def test_ruf_from_intervals_sums_to_100():
    r = ruf_from_intervals({"a": [(0, 5)], "b": [(2, 8)], "c": []}, 0, 10, 3)
    assert r == {"0": 20.0, "1": 50.0, "2": 30.0, "3": 0.0}
    assert math.isclose(sum(r.values()), 100.0)


def test_ruf_offline_tiny_run(tmp_path):
    data = run_study([0.05, 0.2], 120.0, 3, tmp_path, robots=4)
    assert (tmp_path / "ruf.json").exists() and (tmp_path / "ruf.png").stat().st_size > 5000
    for r in data["results"]:
        assert r["tasks"] > 0 and r["served"] + r["rejected"] == r["tasks"]
        assert abs(sum(r["ruf_percent"].values()) - 100.0) < 0.01
        assert max(int(n) for n, v in r["ruf_percent"].items() if v > 0) <= 4
    lo, hi = data["results"]
    assert hi["mean_active"] >= lo["mean_active"]  # more arrivals, more robots active on average


def _fake_run(d):
    """A tiny recorded run: two robots, two tasks (one delivered, one rejected), a closure."""
    poses = [{"t": 10 + 0.5 * k, "v": 0, "poses": {"a": [2 + 0.2 * k, 3.0, 0.4, 0], "b": [5.2, 3.0, 0, 0]},
              "failed": []} for k in range(40)]
    (d / "poses.jsonl").write_text("\n".join(json.dumps(p) for p in poses) + "\n")
    run = {"scenario": {"name": "tiny", "file": "x.toml", "map": str(default_map_path()), "world_speed": "5",
                        "speed_factor": 0.8, "generator": None, "notes": []},
           "robots": [{"id": "a", "class": "std", "pose": [2, 3], "speed": 1, "radius": 0.3, "skills": [],
                       "mode": "active"},
                      {"id": "b", "class": "std", "pose": [5.2, 3], "speed": 1, "radius": 0.3, "skills": [],
                       "mode": "rest"}],
           "tasks": [{"id": "T0", "submit_at": 0, "pickup": [4, 3], "delivery": [8, 3], "delivery_time": 18,
                      "load_time": 1, "unload_time": 1, "skills": []},
                     {"id": "T1", "submit_at": 2, "pickup": [4, 3], "delivery": [9, 3], "delivery_time": 3,
                      "load_time": 1, "unload_time": 1, "skills": []}],
           "t0": 10.0, "submitted": {"T0": 0.0, "T1": 2.0},
           "replies": {"T0": {"accepted": True, "robot": "a", "t": 0.5},
                       "T1": {"accepted": False, "code": "too_late", "reason": "a would arrive 9 s late", "t": 2.5}},
           "events": [{"t": 0.5, "kind": "plan", "robot": None, "task": None, "detail": "",
                       "data": {"robots_used": 1, "solve_ms": 0.4, "rows_ms": 30}},
                      {"t": 5.1, "kind": "map_changed", "robot": None, "task": None, "detail": "version 1", "data": {}},
                      {"t": 5.3, "kind": "plan", "robot": None, "task": None, "detail": "",
                       "data": {"robots_used": 1, "solve_ms": 0.5, "rows_ms": 40}}],
           "samples": [{"t": 0.0, "modes": {"a": "rest", "b": "rest"}, "live": {"a": True, "b": True}},
                       {"t": 1.0, "modes": {"a": "active", "b": "rest"}, "live": {"a": True, "b": True}},
                       {"t": 19.0, "modes": {"a": "rest", "b": "rest"}, "live": {"a": True, "b": True}}],
           "performed": [{"kind": "close_road", "t": 5.0, "rect": [12, 2, 13, 4], "id": "c", "ok": True}],
           "result": {"ok": True, "t_end": 20.0, "wall_s": 1.0, "ended": "every task ended",
                      "status": {"tasks": {"T0": {"state": "delivered", "robot": "a", "actual": 28.02, "planned": {},
                                                  "reason": ""}},
                                 "events": {"plan": 2}, "utilisation": {}}}}
    (d / "run.json").write_text(json.dumps(run))


def test_report_and_replay_of_a_tiny_run(tmp_path):
    _fake_run(tmp_path)
    rep = build_report(tmp_path)
    assert rep["counts"] == {"delivered": 1, "late": 0, "failed": 0, "rejected": 1, "unfinished": 0, "total": 2,
                             "sum_ok": True}
    t0, t1 = rep["tasks"]
    assert t0["lateness"] == pytest.approx(0.02) and t1["reason"] == "a would arrive 9 s late"
    a = next(r for r in rep["robots"] if r["id"] == "a")
    assert a["driven_m"] == pytest.approx(0.2 * 39, rel=1e-3)  # from the pose record
    assert a["planned_chain_m"] == pytest.approx(6.0, abs=0.3)  # (2,3) -> (4,3) -> (8,3) on the map
    assert rep["ruf"]["n_percent"] == {"0": 10.0, "1": 90.0, "2": 0.0}
    assert rep["events"][0]["map_changed_at"] == 5.1 and rep["events"][0]["replanned_at"] == 5.3
    assert write_report(tmp_path) is not None
    for name in ("map.png", "active.png", "ruf.png"):
        with Image.open(tmp_path / name) as im:
            assert im.format == "PNG"
    gif = render(tmp_path, tmp_path / "tiny.gif", fps=4, speedup=10, dpi=40)
    with Image.open(gif) as im:
        assert isinstance(im, GifImagePlugin.GifImageFile) and im.format == "GIF"
        assert im.n_frames == 9  # 20 world s at 2.5 world s per frame, both ends
