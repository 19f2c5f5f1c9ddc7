"""The dashboard's HTTP API against a real fleet on loopback (issue 13): every endpoint and error path,
cancel before and after pick-up, decommission while the robot drives, 503 with the coordinator stopped."""

from __future__ import annotations

import json
import signal

import httpx
import pytest

from shared.maps import OccupancyMap, default_map_path
from tests.integration.dashboard_harness import client, start_dashboard, start_fleet

integration = pytest.mark.integration
MAP = OccupancyMap.load(default_map_path())


FLEET = []


def task(api, tid):
    r = api.get(f"/api/tasks/{tid}")
    assert r.status_code == 200, r.text + "\n" + (FLEET[-1].output(30) if FLEET else "")
    return r.json()


@integration
def test_every_endpoint_and_error_path(fleet):
    start_fleet(fleet, n=2)
    base = start_dashboard(fleet)
    with client(base) as api:
        st = fleet.wait_for(lambda: (r := api.get("/api/status")).status_code == 200 and r.json(), 10, "status")
        assert set(st["robots"]) == {"r1", "r2"}
        robots = api.get("/api/robots").json()
        assert [r["id"] for r in robots] == ["r1", "r2"] and all("mode" in r and "distance" in r for r in robots)
        assert api.get("/api/tasks").json() == []
        # the page and the OpenAPI page are served
        assert "<canvas" in api.get("/").text and "EventSource" in api.get("/static/app.js").text
        spec = api.get("/openapi.json").json()
        for path in ("/api/status", "/api/robots", "/api/tasks", "/api/tasks/{task_id}", "/api/tasks/{task_id}/cancel",
                     "/api/robots/{robot_id}/{action}", "/api/roads", "/api/roads/{road_id}", "/api/events"):
            assert path in spec["paths"], path
        assert api.get("/docs").status_code == 200
        m = api.get("/api/map").json()
        assert "P00" in m["stations"]["pickup"] and api.get("/api/map.png").content[:4] == b"\x89PNG"
        # submit with station names (the same answer as `jitfleet submit --json`)
        r = api.post("/api/tasks", json={"id": "A1", "pickup": "P00", "delivery": "K1", "delivery_time": "+80",
                                         "load_time": 1, "unload_time": 1})
        assert r.status_code == 201, r.text
        body = r.json()
        assert set(body) == {"accepted", "task", "robot", "planned", "code", "reason"}
        assert body["accepted"] and body["task"] == "A1" and body["robot"] in ("r1", "r2")
        assert body["planned"]["arrive_delivery"] <= st["t"] + 80 + 1
        assert api.get("/api/tasks/A1").json()["pickup"] == list(MAP.station_points("pickup")["P00"])
        assert [t["id"] for t in api.get("/api/tasks").json()] == ["A1"]
        # a rejected task is an answer (200), not an error
        r = api.post("/api/tasks", json={"id": "A2", "pickup": [1.0, 1.0], "delivery": "K1", "delivery_time": "+60",
                                         "skills": ["teleport"]})
        assert r.status_code == 200 and not r.json()["accepted"] and r.json()["code"] == "missing_skill", r.text
        # bad requests: 4xx JSON naming the field
        for bad, field in (({"pickup": "NOPE", "delivery": "K1", "delivery_time": 50}, "pickup"),
                           ({"pickup": "P00", "delivery": [1], "delivery_time": 50}, "delivery"),
                           ({"pickup": "P00", "delivery": "K1", "delivery_time": "soon"}, "delivery_time"),
                           ({"pickup": "P00", "delivery": "K1", "delivery_time": 50, "load_time": -1}, "load_time"),
                           ({"pickup": "P00", "delivery": "K1"}, "delivery_time")):
            r = api.post("/api/tasks", json=bad)
            assert r.status_code == 422 and r.json()["field"] == field, (bad, r.text)
        r = api.post("/api/tasks", content=b"{not json", headers={"content-type": "application/json"})
        assert r.status_code == 422 and "error" in r.json()
        r = api.post("/api/tasks", json={"id": "A1", "pickup": "P01", "delivery": "K2", "delivery_time": "+90"})
        assert r.status_code == 409 and r.json()["field"] == "id" and r.json()["code"] == "duplicate_id"
        assert api.get("/api/tasks/NOPE").status_code == 404 and api.get("/api/tasks/NOPE").json()["field"] == "id"
        r = api.post("/api/tasks/NOPE/cancel")
        assert r.status_code == 404 and r.json()["code"] == "not_found"
        assert api.post("/api/robots/r9/decommission").status_code == 404
        assert api.post("/api/robots/r1/explode").json()["field"] == "action"
        assert api.post("/api/robots/r1/clear").json()["code"] == "not_failed"
        assert api.post("/api/robots/r1/recommission").json()["code"] == "already"
        r = api.post("/api/roads", json={"rect": [5, 5, 4, 6]})
        assert r.status_code == 422 and r.json()["field"] == "rect"
        assert api.delete("/api/roads/nope").status_code == 404
        # roads by id
        r = api.post("/api/roads", json={"rect": [30.0, 0.5, 31.0, 1.5], "id": "dock"})
        assert r.status_code == 201 and r.json()["target"] == "dock", r.text
        fleet.wait_for(lambda: "dock" in fleet.world_status().closure_ids, 5, "the world closes road dock")
        r = api.post("/api/roads", json={"rect": [30.0, 0.5, 31.0, 1.5], "id": "dock"})
        assert r.status_code == 503 or r.status_code == 409  # the world refuses a second road of that id
        assert api.delete("/api/roads/dock").status_code == 200
        fleet.wait_for(lambda: "dock" not in fleet.world_status().closure_ids, 5, "the world opens road dock")
        # the event stream
        with api.stream("GET", "/api/events") as s:
            api.post("/api/robots/r2/decommission")
            for line in s.iter_lines():
                if line.startswith("data:"):
                    ev = json.loads(line[5:])
                    if ev["kind"] == "robot_decommissioned":
                        assert ev["robot"] == "r2"
                        break
        assert api.post("/api/robots/r2/recommission").json()["ok"]
    want = {"road_closed", "road_opened", "robot_decommissioned", "robot_recommissioned", "control_refused"}
    fleet.wait_for(lambda: want <= {e.kind.value for _, e in fleet.events}, 5, f"the events {sorted(want)}")


@integration
def test_cancel_before_and_after_pick_up(fleet):
    FLEET.append(fleet)
    start_fleet(fleet, n=1)
    base = start_dashboard(fleet)
    with client(base) as api:
        fleet.wait_for(lambda: api.get("/api/status").status_code == 200, 10, "status")
        # before pick-up: planned far ahead, cancelled at once; the robot is replanned (its chain empties)
        r = api.post("/api/tasks", json={"id": "C1", "pickup": "P10", "delivery": "K3", "delivery_time": "+200"})
        assert r.json()["accepted"], r.text
        r = api.post("/api/tasks/C1/cancel")
        assert r.status_code == 200 and r.json()["ok"], r.text
        assert task(api, "C1")["state"] == "cancelled"
        fleet.wait_for(lambda: "C1" not in api.get("/api/robots").json()[0]["chain"] and
                       api.get("/api/robots").json()[0]["current"] != "C1", 10, "r1 replanned without C1")
        assert api.post("/api/tasks/C1/cancel").json()["code"] == "ended"
        # after pick-up: refused with a reason, the task is delivered
        r = api.post("/api/tasks", json={"id": "C2", "pickup": "P00", "delivery": "K0", "delivery_time": "+45",
                                         "load_time": 3, "unload_time": 1})
        assert r.json()["accepted"], r.text
        fleet.wait_for(lambda: task(api, "C2")["state"] == "picked", 60, "C2 picked")
        r = api.post("/api/tasks/C2/cancel")
        assert r.status_code == 409 and r.json()["code"] == "picked" and "on board" in r.json()["error"]
        fleet.wait_for(lambda: task(api, "C2")["state"] in ("delivered", "late"), 60, "C2 delivered")
    st = fleet.status()
    assert st.tasks["C1"].state == "cancelled" and st.tasks["C2"].state in ("delivered", "late")
    assert any(e.kind == "task_cancelled" and e.task == "C1" for _, e in fleet.events)


@integration
def test_cancel_while_driving_to_the_pick_up_releases_the_robot(fleet):
    FLEET.append(fleet)
    start_fleet(fleet, n=1)
    base = start_dashboard(fleet)
    with client(base) as api:
        fleet.wait_for(lambda: api.get("/api/status").status_code == 200, 10, "status")
        r = api.post("/api/tasks", json={"id": "S1", "pickup": "P12", "delivery": "K3", "delivery_time": "+70"})
        assert r.json()["accepted"], r.text
        fleet.wait_for(lambda: task(api, "S1")["state"] == "started", 30, "S1 started")
        r = api.post("/api/tasks/S1/cancel")
        assert r.status_code == 200 and r.json()["detail"]["released"] == "r1", r.text
        fleet.wait_for(lambda: fleet.reports_of("released", "r1", "S1"), 15, "r1 gives S1 up")
        assert not fleet.reports_of("picked", "r1", "S1")


@integration
def test_decommission_while_the_robot_drives(fleet):
    start_fleet(fleet, n=2)
    base = start_dashboard(fleet)
    with client(base) as api:
        fleet.wait_for(lambda: api.get("/api/status").status_code == 200, 10, "status")
        r = api.post("/api/tasks", json={"id": "D1", "pickup": "P12", "delivery": "K3", "delivery_time": "+90"})
        assert r.json()["accepted"], r.text
        first = r.json()["robot"]
        other = "r2" if first == "r1" else "r1"
        fleet.wait_for(lambda: task(api, "D1")["state"] == "started", 30, "D1 started")
        r = api.post(f"/api/robots/{first}/decommission")
        assert r.status_code == 200 and r.json()["detail"]["replanned"] == ["D1"], r.text
        fleet.wait_for(lambda: task(api, "D1")["robot"] == other, 30, f"D1 replanned for {other}")
        robots = {x["id"]: x for x in api.get("/api/robots").json()}
        assert robots[first]["decommissioned"] and not robots[first]["chain"]
        # it takes no work while decommissioned
        r = api.post("/api/tasks", json={"id": "D2", "pickup": "P00", "delivery": "K0", "delivery_time": "+120"})
        assert r.json()["robot"] == other, r.text
        assert api.post(f"/api/robots/{first}/recommission").json()["ok"]
        fleet.wait_for(lambda: task(api, "D1")["state"] in ("delivered", "late"), 90, "D1 delivered by the other")


@integration
def test_503_when_the_coordinator_is_stopped_and_clear_a_failed_robot(fleet):
    start_fleet(fleet, n=2)
    base = start_dashboard(fleet, timeout=1.5)
    with client(base) as api:
        fleet.wait_for(lambda: api.get("/api/status").status_code == 200, 10, "status")
        fleet.by_name["agent-r2"].signal(signal.SIGKILL)
        fleet.wait_for(lambda: {x["id"]: x for x in api.get("/api/robots").json()}["r2"]["mode"] == "failed", 10,
                       "r2 failed")
        r = api.post("/api/robots/r2/clear")
        assert r.status_code == 200 and r.json()["ok"], r.text
        fleet.wait_for(lambda: "r2" not in [x.id for x in fleet.world_status().robots], 5, "r2's body removed")
        assert "r2" not in [x["id"] for x in api.get("/api/robots").json()]
        fleet.by_name["coordinator"].stop()
        for method, path, body in (("GET", "/api/status", None), ("GET", "/api/tasks", None),
                                   ("POST", "/api/tasks", {"pickup": "P00", "delivery": "K0", "delivery_time": "+50"}),
                                   ("POST", "/api/tasks/X/cancel", None), ("POST", "/api/robots/r1/decommission", None),
                                   ("POST", "/api/roads", {"rect": [1, 1, 2, 2]})):
            try:
                r = api.request(method, path, json=body, timeout=15.0)
            except httpx.TimeoutException:
                pytest.fail(f"{method} {path} hung with the coordinator stopped")
            assert r.status_code == 503 and "coordinator" in r.json()["error"], (path, r.text)
