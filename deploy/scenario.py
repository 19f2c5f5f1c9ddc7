"""`jitfleet scenario FILE`: run one scenario TOML on a real local fleet and write its report.

A scenario file is a fleet config of `jitfleet up` (map, world_speed, speed_factor, [classes.*],
[[robots]], [coordinator]/[agents]/[world] args) plus:

    name = "stream"
    time_limit = 400                 # world seconds after the fleet is up (default: last due time + 30 s)
    [transform]                      # optional: every coordinate given in the file is mapped
    scale = 1.0                      #   p' = scale * p + offset (points named after stations are not)
    offset = [5.0, 18.5]
    source = "seed paper Table ..."  #   said in the output and the report
    [[tasks]]                        # scripted tasks; times are world seconds after the fleet is up
    id = "T0"
    submit_at = 0.0
    pickup = [4.0, 1.0]              # [x, y] or a station name of the map
    delivery = "K0"
    delivery_time = 35.0             # seconds after the fleet is up (absolute within the scenario)
    load_time = 1.0
    unload_time = 1.0
    skills = []
    [generator]                      # and/or a Poisson stream
    rate = 0.1                       # Q, tasks per world second
    duration = 200                   # arrivals on [0, duration)
    seed = 7
    lead = [40.0, 90.0]              # delivery time = arrival + uniform(lead)
    load = [1.0, 2.0]
    unload = [1.0, 2.0]
    pickups = "pickup"               # a station kind, or a list of station names
    deliveries = "packing"
    skills = { cold = 0.3 }          # share of tasks needing each skill
    spread_deliveries = true         # avoid two tasks heading for one delivery station at once (default)
    [[events]]
    kind = "kill"                    # SIGKILL the agent process of `robot` at world time `at`
    robot = "s3"
    at = 90.0
    while_driving = true             # optional: at the first moment after `at` (30 s at most) when the
                                     #   robot is moving and 1.5 m or more from every station
    [[events]]
    kind = "close_road"              # close rect [x0, y0, x1, y1] at `at`, reopen at `until`
    rect = [19.5, 6.0, 21.5, 8.0]
    at = 60.0
    until = 140.0

The runner starts router, world (recording poses), coordinator and agents with the launcher's pieces
(deploy.launcher.Launcher, each a deploy.process.Child on a free port and a fresh namespace), submits
the tasks at their times (without waiting for one reply before sending the next), performs the events
(kill: os.kill of the agent's pid; roads: the world's control queryable), listens to the fleet's events,
polls the coordinator's status, shows progress, and stops when every task has ended (delivered, late,
failed, rejected) or at the time limit. Then it writes RUN/run.json (raw data), RUN/poses.jsonl (the
world's record), RUN/logs/, and the report (deploy.report: report.json and PNG plots).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
import tomllib
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deploy.errors import ConfigError
from deploy.launcher import (
    FleetConfig,
    Launcher,
    _num,
    _unknown,
    add_security_arguments,
    apply_security,
    load_config,
    lockstep,
)
from deploy.process import free_port
from deploy.report import write_report
from shared.bus.node import StopFlag
from shared.generate import poisson_times
from shared.maps import OccupancyMap, default_map_path
from shared.model import Mode
from shared.msgs_fleet import FleetEvent, StatusReply, SubmitReply, SubmitTask
from shared.msgs_world import CloseRoad, ControlReply, OpenRoad, StatusRequest, WorldStatus
from shared.wire import WireError, decode, encode

SCENARIO_FIELDS = {"name", "description", "time_limit", "transform", "tasks", "generator", "events"}
TASK_FIELDS = {"id", "submit_at", "pickup", "delivery", "delivery_time", "load_time", "unload_time", "skills"}
GEN_FIELDS = {"rate", "duration", "seed", "lead", "load", "unload", "pickups", "deliveries", "skills",
              "spread_deliveries"}
TRANSFORM_FIELDS = {"scale", "offset", "source"}
EVENT_FIELDS = {"kill": {"kind", "robot", "at", "while_driving"}, "close_road": {"kind", "rect", "at", "until", "id"}}
TERMINAL = ("delivered", "late", "failed", "rejected")
EPS = 1e-6  # world s: a lockstep world held at t0 + submit_at stops at a tick t >= it; t - t0 may round below


# --- the scenario file ---------------------------------------------------------------------------
@dataclass
class STask:
    id: str
    submit_at: float
    pickup: tuple[float, float]
    delivery: tuple[float, float]
    delivery_time: float  # seconds after t0
    load_time: float = 0.0
    unload_time: float = 0.0
    skills: list[str] = field(default_factory=list)
    source: dict = field(default_factory=dict)  # the file's own numbers, before the transform


@dataclass
class SEvent:
    kind: str  # kill | close_road | open_road
    at: float
    robot: str | None = None
    rect: list[float] | None = None
    id: str = ""
    until: float | None = None
    while_driving: bool = False  # kill: wait (up to 30 s) until the robot drives away from every station


@dataclass
class Scenario:
    name: str
    path: Path
    fleet: FleetConfig
    tasks: list[STask]
    events: list[SEvent]
    time_limit: float
    description: str = ""
    transform: dict | None = None
    generator: dict | None = None
    notes: list[str] = field(default_factory=list)  # what was done to the file's data (printed, reported)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def _dump_toml(d: dict) -> str:
    """Enough TOML for a fleet config: scalars, lists, tables of scalars, tables of tables, arrays of tables."""
    out, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict) or (isinstance(v, list) and v and all(isinstance(x, dict) for x in v)):
            tables.append((k, v))
        else:
            out.append(f"{k} = {_toml_value(v)}")
    for k, v in tables:
        if isinstance(v, list):
            for item in v:
                out.append(f"\n[[{k}]]")
                out += [f"{ik} = {_toml_value(iv)}" for ik, iv in item.items()]
        elif all(isinstance(x, dict) for x in v.values()) and v:
            for sub, body in v.items():
                out.append(f"\n[{k}.{sub}]")
                out += [f"{ik} = {_toml_value(iv)}" for ik, iv in body.items()]
        else:
            out.append(f"\n[{k}]")
            out += [f"{ik} = {_toml_value(iv)}" for ik, iv in v.items()]
    return "\n".join(out) + "\n"


def _range(v, what, errors, default) -> tuple[float, float]:
    if v is None:
        return default
    if (not isinstance(v, list) or len(v) != 2 or any(isinstance(x, bool) or not isinstance(x, (int, float))
                                                        for x in v) or not 0 <= v[0] <= v[1]):
        errors.append(f"{what} must be [low, high] with 0 <= low <= high, got {v!r}")
        return default
    return (float(v[0]), float(v[1]))


class Transform:
    def __init__(self, scale: float = 1.0, offset=(0.0, 0.0), source: str = "") -> None:
        self.scale, self.offset, self.source = scale, (float(offset[0]), float(offset[1])), source

    def __call__(self, p):
        return [round(self.scale * p[0] + self.offset[0], 4), round(self.scale * p[1] + self.offset[1], 4)]

    def describe(self) -> str:
        return (f"p_map = {self.scale:g} * p_file + ({self.offset[0]:g}, {self.offset[1]:g})"
                + (f" [{self.source}]" if self.source else ""))


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError([f"{path}: no such scenario file"]) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([f"{path}: not valid TOML: {e}"]) from None
    errors: list[str] = []
    scen = {k: raw.pop(k) for k in list(raw) if k in SCENARIO_FIELDS}
    name = scen.get("name", path.stem)
    notes: list[str] = []

    tf = None
    if "transform" in scen and _unknown(scen["transform"], TRANSFORM_FIELDS, "[transform]", errors):
        t = scen["transform"]
        s = _num(t.get("scale", 1.0), "transform.scale", errors)
        off = t.get("offset", [0.0, 0.0])
        if not (isinstance(off, list) and len(off) == 2 and all(isinstance(x, (int, float)) for x in off)):
            errors.append(f"transform.offset must be [dx, dy], got {off!r}")
            off = [0.0, 0.0]
        if s is not None and s > 0:
            tf = Transform(s, off, str(t.get("source", "")))
        else:
            errors.append("transform.scale must be > 0")

    # The fleet part goes through the launcher's own validation (on a temporary file: load_config takes a
    # path), after the transform and with the map path made absolute.
    fleet_raw = dict(raw)
    if "map" in fleet_raw and isinstance(fleet_raw["map"], str) and not Path(fleet_raw["map"]).is_absolute():

        p = Path(fleet_raw["map"])
        cand = [path.parent / p, Path.cwd() / p, default_map_path().parent / p]
        fleet_raw["map"] = str(next((c for c in cand if c.exists()), cand[0]).resolve())
    if tf is not None:
        for r in fleet_raw.get("robots", []) or []:
            for k in ("pose", "charger"):
                if isinstance(r.get(k), list):
                    r[k] = tf(r[k])
    fleet = None
    with tempfile.NamedTemporaryFile("w", suffix=".toml", prefix=f"jitfleet-{name}-", delete=False) as fh:
        fh.write(_dump_toml(fleet_raw))
        tmp = fh.name
    try:
        fleet = load_config(tmp)
    except ConfigError as e:
        errors += e.errors
    except TypeError as e:
        errors.append(f"fleet part: {e}")
    finally:
        os.unlink(tmp)
    if errors or fleet is None:
        raise ConfigError(errors or ["no fleet"])
    fleet.path = path
    omap = OccupancyMap.load(fleet.map)
    rmax = max(r.radius for r in fleet.robots)

    def point(v, what):
        if isinstance(v, str):
            for named in omap.stations.values():
                if v in named:
                    return list(named[v]), v
            errors.append(f"{what}: no station named {v!r} on the map")
            return None, v
        if isinstance(v, list) and len(v) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                       for a in v):
            return (tf(v) if tf else [float(v[0]), float(v[1])]), list(v)
        errors.append(f"{what} must be a station name or [x, y], got {v!r}")
        return None, v

    tasks: list[STask] = []
    raw_tasks = scen.get("tasks", [])
    if not isinstance(raw_tasks, list):
        errors.append("tasks must be an array of tables ([[tasks]])")
        raw_tasks = []
    for i, t in enumerate(raw_tasks):
        what = f"tasks[{i}]"
        if not _unknown(t, TASK_FIELDS, what, errors):
            continue
        missing = [k for k in ("pickup", "delivery", "delivery_time") if k not in t]
        if missing:
            errors.append(f"{what}: missing field(s) {missing}")
            continue
        pu, pu_src = point(t["pickup"], f"{what}: pickup")
        de, de_src = point(t["delivery"], f"{what}: delivery")
        sub = _num(t.get("submit_at", 0.0), f"{what}: submit_at", errors, 0.0)
        dt = _num(t["delivery_time"], f"{what}: delivery_time", errors, 0.0)
        lt = _num(t.get("load_time", 0.0), f"{what}: load_time", errors, 0.0)
        ut = _num(t.get("unload_time", 0.0), f"{what}: unload_time", errors, 0.0)
        if None in (pu, de, sub, dt, lt, ut):
            continue
        tasks.append(STask(str(t.get("id", f"T{i}")), sub, tuple(pu), tuple(de), dt, lt, ut,
                           sorted(t.get("skills", []) or []), {"pickup": pu_src, "delivery": de_src}))

    gen = scen.get("generator")
    if gen is not None and _unknown(gen, GEN_FIELDS, "[generator]", errors):
        tasks += _generate(gen, omap, errors, start_index=len(tasks))

    ids = [t.id for t in tasks]
    if len(set(ids)) != len(ids):
        errors.append(f"duplicate task ids: {sorted({i for i in ids if ids.count(i) > 1})}")
    for t in tasks:
        if t.delivery_time < t.submit_at:
            errors.append(f"task {t.id}: delivery_time {t.delivery_time:g} is before submit_at {t.submit_at:g}")
        for k, p in (("pickup", t.pickup), ("delivery", t.delivery)):
            try:  # every point free for the largest robot of the fleet
                omap.check_point(p, f"task {t.id} {k}", rmax)
            except Exception as e:
                errors.append(str(e))
    if tf is not None:
        notes.append(f"coordinates mapped onto {omap.name}: {tf.describe()}; every robot pose and task point "
                     f"checked free for radius {rmax:g} m")

    events: list[SEvent] = []
    robots = {r.id for r in fleet.robots}
    for i, e in enumerate(scen.get("events", []) or []):
        what = f"events[{i}]"
        kind = e.get("kind") if isinstance(e, dict) else None
        if kind not in EVENT_FIELDS:
            errors.append(f"{what}: kind must be one of {sorted(EVENT_FIELDS)}, got {kind!r}")
            continue
        _unknown(e, EVENT_FIELDS[kind], what, errors)
        at = _num(e.get("at"), f"{what}: at", errors, 0.0)
        if at is None:
            continue
        if kind == "kill":
            if e.get("robot") not in robots:
                errors.append(f"{what}: robot must be one of {sorted(robots)}, got {e.get('robot')!r}")
                continue
            wd = e.get("while_driving", False)
            if not isinstance(wd, bool):
                errors.append(f"{what}: while_driving must be true or false")
                wd = False
            events.append(SEvent("kill", at, robot=e["robot"], while_driving=wd))
        else:
            rect = e.get("rect")
            if not (isinstance(rect, list) and len(rect) == 4 and rect[2] > rect[0] and rect[3] > rect[1]):
                errors.append(f"{what}: rect must be [x0, y0, x1, y1] with x1 > x0, y1 > y0, got {rect!r}")
                continue
            until = e.get("until")
            if until is not None and (_num(until, f"{what}: until", errors) or 0) <= at:
                errors.append(f"{what}: until must be after at")
                continue
            cid = str(e.get("id", f"closure{i}"))
            events.append(SEvent("close_road", at, rect=[float(x) for x in rect], id=cid, until=until))
            if until is not None:
                events.append(SEvent("open_road", float(until), rect=[float(x) for x in rect], id=cid))
    events.sort(key=lambda e: e.at)

    limit = scen.get("time_limit")
    if limit is not None:
        limit = _num(limit, "time_limit", errors, 1.0)
    if errors:
        raise ConfigError(errors)
    if limit is None:
        limit = max([t.delivery_time + t.unload_time for t in tasks] + [e.at for e in events] + [0.0]) + 30.0
    tasks.sort(key=lambda t: (t.submit_at, t.id))
    return Scenario(name, path, fleet, tasks, events, limit, str(scen.get("description", "")),
                    None if tf is None else {"scale": tf.scale, "offset": list(tf.offset), "source": tf.source},
                    gen, notes)


def _generate(gen: dict, omap: OccupancyMap, errors: list[str], start_index: int = 0) -> list[STask]:


    rate = _num(gen.get("rate"), "generator.rate", errors, 0.0)
    dur = _num(gen.get("duration"), "generator.duration", errors, 0.0)
    seed = gen.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        errors.append(f"generator.seed must be an integer, got {seed!r}")
        seed = 0
    lead = _range(gen.get("lead"), "generator.lead", errors, (40.0, 90.0))
    load = _range(gen.get("load"), "generator.load", errors, (1.0, 2.0))
    unload = _range(gen.get("unload"), "generator.unload", errors, (1.0, 2.0))

    def points(v, default_kind, what):
        v = default_kind if v is None else v
        if isinstance(v, str):
            pts = sorted(omap.station_points(v).items())
            if not pts:
                errors.append(f"{what}: the map has no {v!r} stations")
            return pts
        if isinstance(v, list):
            allst = {n: p for named in omap.stations.values() for n, p in named.items()}
            bad = [n for n in v if n not in allst]
            if bad:
                errors.append(f"{what}: unknown station(s) {bad}")
            return [(n, allst[n]) for n in v if n in allst]
        errors.append(f"{what} must be a station kind or a list of station names")
        return []

    spread = gen.get("spread_deliveries", True)
    if not isinstance(spread, bool):
        errors.append(f"generator.spread_deliveries must be true or false, got {spread!r}")
        spread = True
    pick = points(gen.get("pickups"), "pickup", "generator.pickups")
    deli = points(gen.get("deliveries"), "packing", "generator.deliveries")
    skills = gen.get("skills", {}) or {}
    if not isinstance(skills, dict) or not all(isinstance(v, (int, float)) and 0 <= v <= 1 for v in skills.values()) \
            or sum(skills.values()) > 1:
        errors.append(f"generator.skills must map skill -> share in [0, 1] (sum <= 1), got {skills!r}")
        skills = {}
    if rate is None or dur is None or not pick or not deli:
        return []
    rng = np.random.default_rng(seed)
    times = poisson_times(rate, dur, rng)
    out = []
    names = sorted(skills)
    shares = [skills[n] for n in names]
    busy: dict[str, list[tuple[float, float]]] = {}  # delivery station -> windows given out
    for k, ta in enumerate(times):
        pn, pp = pick[rng.integers(len(pick))]
        due = float(ta + rng.uniform(*lead))
        if spread:
            # a station takes one delivery at a time: prefer a station no other task is heading for during
            # [arrival, due] (a robot waits on the station until its delivery time); else the least recently used
            free = [i for i, (n_, _) in enumerate(deli) if all(b < ta or a > due for a, b in busy.get(n_, []))]
            i = free[rng.integers(len(free))] if free else min(
                range(len(deli)), key=lambda i: max([b for _, b in busy.get(deli[i][0], [])] + [-1.0]))
        else:
            i = rng.integers(len(deli))
        dn, dp = deli[i]
        busy.setdefault(dn, []).append((float(ta), due + unload[1]))
        u = rng.random()
        sk, acc = [], 0.0
        for n, s in zip(names, shares):
            acc += s
            if u < acc:
                sk = [n]
                break
        out.append(STask(f"Q{start_index + k:03d}", round(float(ta), 3), tuple(pp), tuple(dp), round(due, 3), round(float(rng.uniform(*load)), 2),
                         round(float(rng.uniform(*unload)), 2), sk, {"pickup": pn, "delivery": dn}))
    return out


# --- running it ----------------------------------------------------------------------------------
class Progress:
    """One updating line on a terminal; plain lines every `every` wall seconds otherwise."""

    def __init__(self, out=sys.stdout, every: float = 5.0) -> None:
        self.out = out
        self.tty = hasattr(out, "isatty") and out.isatty()
        self.every = 0.25 if self.tty else every
        self._last = -1e9
        self._open = False

    def show(self, line: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.every:
            return
        self._last = now
        if self.tty:
            self.out.write("\r\x1b[2K" + line)
            self._open = True
        else:
            self.out.write(line + "\n")
        self.out.flush()

    def say(self, line: str) -> None:
        if self._open:
            self.out.write("\r\x1b[2K")
            self._open = False
        self.out.write(line + "\n")
        self.out.flush()

    def close(self) -> None:
        if self._open:
            self.out.write("\n")
            self.out.flush()
            self._open = False


class Runner:
    def __init__(self, scen: Scenario, run_dir: Path, speed: str | None = None, out=sys.stdout,
                 echo: bool = False, security=None) -> None:

        self.scen = scen
        self.dir = run_dir
        self.out = out
        cfg = scen.fleet
        cfg.router = f"tcp/127.0.0.1:{free_port()}"  # never clash with a fleet someone else runs
        cfg.ns = f"{scen.name}-{uuid.uuid4().hex[:6]}"
        if speed is not None:
            cfg.world_speed = speed
        cfg.run_dir = run_dir
        if security is not None:  # parsed add_security_arguments (default: secured)
            err = apply_security(cfg, security)
            if err:
                raise ConfigError([err])
        self.poses = run_dir / "poses.jsonl"
        cfg.world_args = [a for a in cfg.world_args] + ["--record", str(self.poses)]
        self.progress = Progress(out)
        self.launcher = Launcher(cfg, out=_SayTo(self.progress), echo=echo)
        self.lock = threading.Lock()
        self.events: list[dict] = []  # FleetEvents as dicts, with the wall time they arrived
        self.replies: dict[str, dict] = {}
        self.submitted: dict[str, float] = {}  # task id -> world time sent
        self.samples: list[dict] = []  # status polls: t, modes
        self.performed: list[dict] = []  # scripted events as performed
        self.t0 = 0.0

    def say(self, line: str) -> None:
        self.progress.say(line)

    # the run's own listeners
    def _listen(self) -> None:

        def on_event(s):
            try:
                ev = decode(s.payload.to_bytes(), FleetEvent)
            except WireError:
                return
            with self.lock:
                self.events.append({"t": ev.t, "kind": ev.kind, "robot": ev.robot, "task": ev.task,
                                    "detail": ev.detail, "data": ev.data})

        self._sub = self.launcher.session.declare_subscriber(self.launcher.keys.events, on_event)

    def submit_async(self, t: STask) -> None:
        """Send the submission and return: the reply (after the plan that decides it) lands in self.replies."""

        msg = SubmitTask(tuple(t.pickup), tuple(t.delivery), self.t0 + t.delivery_time, False, t.load_time,
                         t.unload_time, list(t.skills), t.id)
        self.submitted[t.id] = self.launcher.clock.now()
        got = []

        def on_reply(r):
            if got:
                return
            if r.ok is not None:
                try:
                    rep = decode(r.ok.payload.to_bytes(), SubmitReply)
                    d = asdict(rep)
                except WireError as e:
                    d = {"accepted": False, "task": t.id, "reason": f"unreadable reply: {e}", "code": "bad_reply"}
            else:
                d = {"accepted": False, "task": t.id, "code": "error_reply",
                     "reason": r.err.payload.to_bytes().decode("utf-8", "replace")}
            got.append(d)
            d["t"] = self.launcher.clock.now()
            with self.lock:
                self.replies[t.id] = d

        self.launcher.session.get(self.launcher.keys.tasks, handler=on_reply, payload=encode(msg), timeout=15.0)

    def world_control(self, msg) -> dict:

        for r in self.launcher.session.get(self.launcher.keys.world_control, payload=encode(msg), timeout=5.0):
            if r.ok is not None:
                try:
                    return asdict(decode(r.ok.payload.to_bytes(), ControlReply))
                except WireError as e:
                    return {"ok": False, "reason": f"unreadable reply: {e}"}
        return {"ok": False, "reason": "no reply from the world"}

    def driving_clear(self, rid: str) -> bool:
        """The robot moves and is at least 1.5 m from every station of the map (the world's own status)."""

        if not hasattr(self, "_stations"):
            omap = OccupancyMap.load(self.scen.fleet.map)
            self._stations = [p for named in omap.stations.values() for p in named.values()]
        for r in self.launcher.session.get(self.launcher.keys.world_status, payload=encode(StatusRequest()),
                                           timeout=2.0):
            if r.ok is None:
                continue
            try:
                ws = decode(r.ok.payload.to_bytes(), WorldStatus)
            except WireError:
                return False
            me = next((x for x in ws.robots if x.id == rid), None)
            if me is None:
                return True  # nothing to wait for
            near = min((math.hypot(me.x - p[0], me.y - p[1]) for p in self._stations), default=math.inf)
            return math.hypot(me.vx, me.vy) > 0.2 and near >= 1.5
        return False

    def perform(self, ev: SEvent, closures: dict) -> None:

        now = self.launcher.clock.now()
        rec = {"kind": ev.kind, "scheduled": ev.at, "t": now - self.t0, "t_world": now}
        if ev.kind == "kill":
            child = next((c for c in self.launcher.children if c.name == f"agent-{ev.robot}"), None)
            rec["robot"] = ev.robot
            if child is None or not child.alive():
                rec.update(ok=False, detail="the agent process was not running")
            else:
                os.kill(child.pid, signal.SIGKILL)
                rec.update(ok=True, pid=child.pid, detail=f"kill -9 {child.pid} (agent {ev.robot})")
        elif ev.kind == "close_road":
            x0, y0, x1, y1 = ev.rect
            rep = self.world_control(CloseRoad(x0, y0, x1, y1, ev.id))
            closures[ev.id] = rep.get("closure") or ev.id
            rec.update(ok=rep.get("ok", False), rect=ev.rect, id=ev.id, detail=rep.get("reason", ""),
                       map_version=rep.get("map_version"))
        else:
            rep = self.world_control(OpenRoad(closures.get(ev.id, ev.id)))
            rec.update(ok=rep.get("ok", False), rect=ev.rect, id=ev.id, detail=rep.get("reason", ""),
                       map_version=rep.get("map_version"))
        self.performed.append(rec)
        self.say(f"t={rec['t']:7.1f} event {ev.kind} {ev.robot or ev.rect}: "
                 f"{'done' if rec['ok'] else 'FAILED'} {rec.get('detail') or ''}".rstrip())

    def task_states(self, st) -> dict[str, str]:
        states = {}
        for tid in self.submitted:
            rep = self.replies.get(tid)
            rec = st.tasks.get(tid) if st is not None else None
            if rec is not None:
                states[tid] = rec.state
            elif rep is not None and not rep.get("accepted"):
                states[tid] = "rejected"
            else:
                states[tid] = "submitted"
        return states

    def line(self, st, states) -> str:
        n = {k: sum(1 for s in states.values() if s == k) for k in TERMINAL}
        robots = st.robots if st is not None else {}
        act = sum(1 for r in robots.values() if r.mode == Mode.ACTIVE)
        rest = sum(1 for r in robots.values() if r.mode == Mode.REST)
        fail = sum(1 for r in robots.values() if r.mode == Mode.FAILED)
        t = (st.t if st is not None else self.launcher.clock.now()) - self.t0
        return (f"[{self.scen.name}] t={t:7.1f}s  tasks {len(self.submitted)}/{len(self.scen.tasks)} sent: "
                f"delivered {n['delivered']} late {n['late']} failed {n['failed']} rejected {n['rejected']}"
                f"  robots active {act} resting {rest}" + (f" failed {fail}" if fail else ""))

    def run(self, stop) -> dict:
        cfg = self.scen.fleet
        self.dir.mkdir(parents=True, exist_ok=True)
        wall0 = time.monotonic()
        result = {"ok": False}
        try:
            self.say(f"scenario {self.scen.name}: {len(cfg.robots)} robot(s), {len(self.scen.tasks)} task(s), "
                     f"{len(self.scen.events)} scripted event(s), world speed {cfg.world_speed}, "
                     f"time limit {self.scen.time_limit:g} s")
            for n in self.scen.notes:
                self.say(f"  {n}")
            if not self.launcher.start_all(stop):
                result["error"] = "a process did not become ready (see logs/)"
                return result
            self.launcher.open_session()
            self._listen()
            if not self.launcher.clock.wait_until_synced(10.0):
                result["error"] = "no world clock"
                return result
            # robots must be registered and idle before the clock of the scenario starts
            deadline = time.monotonic() + 30.0
            want = {r.id for r in cfg.robots}
            while not stop.is_set() and time.monotonic() < deadline:
                st = self.launcher.status(timeout=2.0)
                if st is not None and want <= {rid for rid, r in st.robots.items() if r.live}:
                    break
                stop.wait(0.1)
            else:
                if not stop.is_set():
                    result["error"] = "not every agent registered with the coordinator within 30 s"
                    return result
            self.t0 = self.launcher.clock.now()
            lock = lockstep(cfg)
            if lock:  # hold at the first submission or event, then let the world run
                first = min([t.submit_at for t in self.scen.tasks] + [e.at for e in self.scen.events], default=0.0)
                self.launcher.hold("scenario", self.t0 + first)
                self.launcher.release_start()
            t_up = time.monotonic() - wall0
            self.say(f"fleet up in {t_up:.1f} s wall (router {cfg.router}, ns {cfg.ns}); scenario clock starts "
                     f"at world t={self.t0:.2f}")
            pending = list(self.scen.tasks)
            todo = list(self.scen.events)
            closures: dict = {}
            last_poll = 0.0
            st = None
            ended_why = "time limit"
            while not stop.is_set():
                now = self.launcher.clock.now() - self.t0 + EPS
                while pending and now >= pending[0].submit_at:
                    self.submit_async(pending.pop(0))
                while todo and now >= todo[0].at:
                    if todo[0].while_driving and now < todo[0].at + 30.0 and not self.driving_clear(todo[0].robot):
                        break  # check again on the next turn of the loop
                    self.perform(todo.pop(0), closures)
                if time.monotonic() - last_poll >= 0.2:
                    last_poll = time.monotonic()
                    st = self.launcher.status(timeout=2.0)
                    if st is not None:
                        self.samples.append({"t": st.t - self.t0, "wall": round(time.monotonic() - wall0, 3),
                                             "modes": {rid: r.mode.value for rid, r in st.robots.items()},
                                             "working": {rid: r.working for rid, r in st.robots.items()},
                                             "live": {rid: r.live for rid, r in st.robots.items()}})
                    states = self.task_states(st)
                    self.progress.show(self.line(st, states))
                    if not pending and all(s in TERMINAL for s in states.values()) and not todo:
                        ended_why = "every task ended"
                        break
                    if not pending and all(s in TERMINAL for s in states.values()) and todo and \
                            all(e.kind == "open_road" for e in todo):
                        for e in todo:  # nothing left to do: reopen now rather than wait
                            self.perform(e, closures)
                        todo = []
                        ended_why = "every task ended"
                        break
                if now >= self.scen.time_limit:
                    break
                wait = 0.1
                spd = self.launcher.clock.speed if self.launcher.clock.speed > 0 else 1.0
                nxt = pending[0].submit_at if pending else math.inf
                if todo:
                    # a kill waiting for its robot to drive: let the world run on in small steps meanwhile
                    nxt = min(nxt, todo[0].at if now < todo[0].at else now + 0.5)
                if lock:
                    # the world stops at the next submission or event until we have done it (a lockstep
                    # world does not wait for this loop otherwise); re-sent each turn, so the lease renews
                    self.launcher.hold("scenario", self.t0 + nxt)
                    wait = 0.02
                elif math.isfinite(nxt):
                    wait = min(wait, max(0.0, (nxt - now) / spd))
                stop.wait(wait)
            st = self.launcher.status(timeout=3.0)
            states = self.task_states(st)
            self.progress.show(self.line(st, states), force=True)
            self.progress.close()
            self.say(f"scenario {self.scen.name} stopped: {ended_why} (world t={self.launcher.clock.now() - self.t0:.1f}"
                     f" s, wall {time.monotonic() - wall0:.1f} s)")
            result = {"ok": st is not None, "ended": ended_why, "status": _status_dict(st),
                      "wall_s": round(time.monotonic() - wall0, 2), "startup_wall_s": round(t_up, 2),
                      "t_end": (self.launcher.clock.now() - self.t0)}
            return result
        finally:
            try:
                if getattr(self, "_sub", None) is not None:
                    self._sub.undeclare()
            except Exception:
                pass
            self._sub = None
            self.launcher.stop_all()
            self._write_logs()
            self._write_run(result)

    def _write_logs(self) -> None:
        logs = self.dir / "logs"
        logs.mkdir(exist_ok=True)
        for c in self.launcher.children:
            (logs / f"{c.name}.log").write_text("\n".join(c.lines) + "\n")

    def _write_run(self, result: dict) -> None:
        cfg = self.scen.fleet
        with self.lock:
            data = {
                "scenario": {"name": self.scen.name, "file": str(self.scen.path), "description": self.scen.description,
                             "time_limit": self.scen.time_limit, "transform": self.scen.transform,
                             "generator": self.scen.generator, "notes": self.scen.notes,
                             "world_speed": cfg.world_speed, "speed_factor": cfg.speed_factor,
                             "map": str(cfg.map)},
                "robots": [{"id": r.id, "class": r.cls, "pose": list(r.pose), "speed": r.speed, "radius": r.radius,
                            "skills": list(r.skills), "mode": r.mode.value, "charger": list(r.charger) if r.charger else None}
                           for r in cfg.robots],
                "tasks": [asdict(t) for t in self.scen.tasks],
                "scripted": [asdict(e) for e in self.scen.events],
                "performed": self.performed,
                "t0": self.t0,
                "submitted": {k: v - self.t0 for k, v in self.submitted.items()},
                "replies": {k: dict(v, t=v["t"] - self.t0) for k, v in self.replies.items()},
                "events": [dict(e, t=e["t"] - self.t0) for e in self.events],
                "samples": self.samples,
                "processes": {c.name: {"pid": c.pid, "rc": c.proc.returncode} for c in self.launcher.children},
                "result": result,
            }
        (self.dir / "run.json").write_text(json.dumps(data, indent=1, default=str))


class _SayTo:
    """A file-like object for the launcher's messages that keeps the progress line intact."""

    def __init__(self, progress: Progress) -> None:
        self.p = progress

    def write(self, s: str) -> int:
        for ln in s.rstrip("\n").split("\n"):
            if ln:
                self.p.say(ln)
        return len(s)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def _status_dict(st: StatusReply | None) -> dict[str, Any] | None:
    return None if st is None else st.to_dict()


def run_scenario(path, out_dir=None, speed=None, out=sys.stdout, stop=None, echo=False, plots=True,
                 dashboard: str | None = None, security=None) -> tuple[int, Path]:
    """Run one scenario file; write RUN/run.json and the report. Returns (exit status, run dir).
    `dashboard`: HOST:PORT to serve the web dashboard on while it runs (None: no dashboard).
    `security`: parsed add_security_arguments (--insecure, --tls, --secrets); None: secured, the defaults."""

    scen = load_scenario(path)
    scen.fleet.dashboard = dashboard
    run_dir = Path(out_dir) if out_dir else Path("runs") / scen.name
    stop = stop or StopFlag()
    runner = Runner(scen, run_dir, speed, out=out, echo=echo, security=security)
    result = runner.run(stop)
    if not result.get("ok"):
        print(f"jitfleet scenario: {scen.name}: {result.get('error', 'no final status')}; logs in {run_dir / 'logs'}",
              file=out, flush=True)
        return 1, run_dir
    rep = write_report(run_dir, plots=plots, out=out)
    return (0 if rep is not None else 1), run_dir


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="jitfleet scenario",
                                 description="Run one scenario TOML (fleet, tasks or a Poisson generator, scripted "
                                             "kills and road closures) on a real local fleet (router, world, "
                                             "coordinator, one agent process per robot) and write a report "
                                             "(report.json and PNG plots) into the run directory.")
    ap.add_argument("file", help="scenario TOML (see deploy/scenarios/)")
    ap.add_argument("--speed", default=None, help="world speed: a factor (simulated s per wall s) or 'max' "
                                                  "(default: the file's world_speed)")
    ap.add_argument("--out", default=None, help="run directory (default runs/NAME)")
    ap.add_argument("--check", action="store_true", help="only load and validate the scenario, print its tasks")
    ap.add_argument("--no-plots", action="store_true", help="write report.json only")
    ap.add_argument("--echo", action="store_true", help="echo every process's output on stderr")
    add_security_arguments(ap)
    a = ap.parse_args(argv)
    if a.speed is not None and a.speed != "max":
        try:
            if not float(a.speed) > 0:
                raise ValueError
        except ValueError:
            ap.error(f"--speed takes a factor > 0 or 'max', got {a.speed!r}")
    return a


def main(argv=None) -> int:
    a = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if a.check:
            scen = load_scenario(a.file)
            for n in scen.notes:
                print(n)
            for t in scen.tasks:
                print(f"{t.id}: submit {t.submit_at:g} s, {t.pickup} -> {t.delivery} at {t.delivery_time:g} s, "
                      f"load {t.load_time:g} s, unload {t.unload_time:g} s, skills {t.skills or '-'}")
            for e in scen.events:
                print(f"event {e.kind} at {e.at:g} s: {e.robot or e.rect}")
            return 0
        rc, _ = run_scenario(a.file, a.out, a.speed, plots=not a.no_plots, echo=a.echo, security=a)
        return rc
    except ConfigError as e:
        for err in e.errors:
            print(f"jitfleet scenario: {a.file}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
