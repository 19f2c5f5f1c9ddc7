"""Access-control probes and task delivery on a running secured fleet, with raw Zenoh sessions.

Used in-process by tests/integration/test_security.py and, inside a network namespace, as
`python -m tests.integration.fleet_probe --connect EP --ns NS --secrets DIR` (prints one JSON line), by
tests/integration/test_multihost.py.

Each attack is made with real credentials of the wrong user, and a watcher with the right credentials for
the key (the user the message is meant for) listens: it must see the fleet's own traffic on that key (so it
works) and never the attack's payload. Then the operator submits tasks and they must all be delivered on time.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import zenoh

from shared.bus.session import client_config
from shared.keys import Keys
from shared.maps import OccupancyMap, default_map_path
from shared.msgs_fleet import StatusQuery, StatusReply, SubmitReply, SubmitTask
from shared.msgs_world import CloseRoad, StatusRequest, WorldStatus
from shared.wire import decode, encode

TASKS = (("t1", "P00", "K0", 60.0), ("t2", "P21", "K1", 80.0))


class Watch:
    """A subscriber that counts the samples on a key and keeps the attack's marker payloads it saw."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.count = 0
        self.evil: list[bytes] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        data = s.payload.to_bytes()
        with self._lock:
            self.count += 1
            if data.startswith(b"EVIL"):
                self.evil.append(data)


def _station(omap: OccupancyMap, name: str) -> tuple[float, float]:
    for named in omap.stations.values():
        if name in named:
            x, y = named[name]
            return (float(x), float(y))
    raise KeyError(name)


def _ask(s: zenoh.Session, key: str, payload: bytes, timeout: float = 3.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in s.get(key, payload=payload, timeout=timeout) if r.ok is not None]


def probe(endpoint: str, ns: str, secrets: Path, deadline_s: float = 240.0) -> dict:
    k = Keys(ns)
    out: dict = {}
    t0 = time.monotonic()
    try:
        zenoh.open(client_config(endpoint, connect_timeout_ms=2000)).close()
        out["no_credentials_refused"] = False
    except Exception as e:  # ZError: the router refused the link
        out["no_credentials_refused"] = True
        out["no_credentials_error"] = str(e).split(" at /")[0]
    out["no_credentials_s"] = round(time.monotonic() - t0, 2)

    def open_as(user: str) -> zenoh.Session:
        return zenoh.open(client_config(endpoint, connect_timeout_ms=10000, auth=str(secrets / f"{user}.json5")))

    sessions = {u: open_as(u) for u in ("operator", "viewer", "r1", "coordinator", "world", "r2")}
    op, viewer, r1 = sessions["operator"], sessions["viewer"], sessions["r1"]
    watch = {"assignment": Watch(sessions["r2"], k.assignment),           # r2's agent would obey it
             "rows_r2": Watch(sessions["coordinator"], k.plan_rows("r2")),  # the coordinator would use them
             "cmd_r2": Watch(sessions["world"], k.world_cmd("r2")),          # the world would drive r2
             "map": Watch(op, k.world_map)}
    omap = OccupancyMap.load(default_map_path())

    def world_status() -> WorldStatus | None:
        got = _ask(op, k.world_status, encode(StatusRequest()))
        return decode(got[0], WorldStatus) if got else None

    def status() -> StatusReply | None:
        got = _ask(op, k.status, encode(StatusQuery()))
        return decode(got[0], StatusReply) if got else None

    def attack() -> dict:
        r1.put(k.assignment, b"EVIL assignment from r1")
        r1.put(k.plan_rows("r2"), b"EVIL rows of r2 from r1")
        r1.put(k.world_cmd("r2"), b"EVIL command for r2 from r1")
        road = _ask(r1, k.world_control, encode(CloseRoad(0.0, 0.0, 40.0, 20.0, "evil")))
        sub_r1 = _ask(r1, k.tasks, encode(SubmitTask((1.0, 1.0), (2.0, 2.0), 60.0, True, id="evil-r1")))
        sub_viewer = _ask(viewer, k.tasks, encode(SubmitTask((1.0, 1.0), (2.0, 2.0), 60.0, True, id="evil-viewer")))
        return {"road_replies": len(road), "submit_r1_replies": len(sub_r1), "submit_viewer_replies": len(sub_viewer)}

    try:
        ws0 = world_status()
        out["map_version_before"] = ws0.map_version if ws0 else None
        out["attacks_before"] = attack()
        replies = {}
        for tid, pu, de, lead in TASKS:
            got = _ask(op, k.tasks, encode(SubmitTask(_station(omap, pu), _station(omap, de), lead, True, id=tid)),
                       timeout=15.0)
            rep = decode(got[0], SubmitReply) if got else None
            replies[tid] = {"accepted": bool(rep and rep.accepted), "reason": rep.reason if rep else "no reply"}
        out["submitted"] = replies
        out["attacks_during"] = attack()
        states: dict[str, str] = {}
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            st = status()
            if st is not None:
                states = {tid: st.tasks[tid].state for tid, *_ in TASKS if tid in st.tasks}
                out["evil_tasks_in_status"] = sorted(t for t in st.tasks if t.startswith("evil"))
                if len(states) == len(TASKS) and all(s in ("delivered", "late", "failed", "rejected")
                                                      for s in states.values()):
                    break
            time.sleep(0.5)  # polling a remote fleet's status (a deadline bounds the loop)
        out["states"] = states
        out["attacks_after"] = attack()
        ws1 = world_status()
        out["map_version_after"] = ws1.map_version if ws1 else None
        out["closures_after"] = ws1.closures if ws1 else None
        # Before the watchers are read, r2's own commands sent after the last attack must have arrived: the
        # router has then forwarded everything sent before them (a condition with a deadline, not a pause).
        seen, settle = watch["cmd_r2"].count, time.monotonic() + 5.0
        while watch["cmd_r2"].count < seen + 10 and time.monotonic() < settle:
            time.sleep(0.05)  # polling the condition above (bounded by `settle`)
        out["watch"] = {n: {"count": w.count, "evil": [e.decode() for e in w.evil]} for n, w in watch.items()}
    finally:
        for w in watch.values():
            w.sub.undeclare()
        for s in sessions.values():
            s.close()
    return out


def check(res: dict) -> list[str]:
    """What is wrong with a probe's result (empty: every attack was stopped and the fleet worked)."""
    bad = []
    if not res.get("no_credentials_refused"):
        bad.append("a client without credentials connected")
    for when in ("attacks_before", "attacks_during", "attacks_after"):
        for what, n in res.get(when, {}).items():
            if n:
                bad.append(f"{when}: {what} = {n} (the query reached its target)")
    for name, w in res.get("watch", {}).items():
        if w["evil"]:
            bad.append(f"watcher {name} received the attack: {w['evil']}")
        if name != "map" and w["count"] == 0:
            bad.append(f"watcher {name} saw none of the fleet's own traffic (it proves nothing)")
    if res.get("evil_tasks_in_status"):
        bad.append(f"tasks submitted without the right: {res['evil_tasks_in_status']}")
    if res.get("map_version_before") != res.get("map_version_after") or res.get("closures_after"):
        bad.append(f"the map changed: {res.get('map_version_before')} -> {res.get('map_version_after')}, "
                   f"closures {res.get('closures_after')}")
    for tid, rep in res.get("submitted", {}).items():
        if not rep["accepted"]:
            bad.append(f"{tid} not accepted: {rep['reason']}")
    if res.get("states") != {tid: "delivered" for tid, *_ in TASKS}:
        bad.append(f"not every task delivered on time: {res.get('states')}")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="fleet_probe")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--ns", required=True)
    ap.add_argument("--secrets", required=True, type=Path)
    a = ap.parse_args(argv)
    res = probe(a.connect, a.ns, a.secrets)
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
