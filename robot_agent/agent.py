"""`jitfleet agent`: one robot as one process (issue 4).

- A Zenoh client with a short lease (`--lease-ms`, 1000 by default) so that a frozen agent is noticed in
  about a second; a liveliness token on keys.alive(id) for as long as the process lives.
- Publishes its spec (`Register`) when it starts and whenever the coordinator says `Hello`.
- Spawns its body in the world (sim2d's control queryable) unless `--no-world`; then it integrates
  its own kinematic body and reads time from the wall (for benchmarks of the planning round).
- Each `PlanRequest`: its own first-task row on its own inflated map (with the availability the request
  gives it) plus its shard of its class's subsequent rows -> `CostRows` on keys.plan_rows(id).
- Each `Assignment`: its chain from the links (paper Algorithm 2), handed to the executor.
- It follows one coordinator: the one whose `Hello` it heard last (before any Hello, the first that sends it a
  plan request or an assignment); plan requests and assignments carrying another coordinator's id are
  ignored and counted (AgentStatus.ignored). Not an authentication: README, "Run across hosts (secured)".
- Drives the body with the path follower every control period (world time), from the world's poses
  (its neighbours' too, for local avoidance) and the world clock; reports on keys.agent_report(id);
  answers status queries on keys.agent_status(id).

Zenoh callbacks only decode and enqueue; one loop does all the work but the costing: plan requests go
to a costing thread, so that rows are not held up by a control step (starting a move plans a path: tens of
ms). SIGTERM/SIGINT stop it cleanly and the session is always closed.
"""

from __future__ import annotations

import argparse
import gc
import logging
import math
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_agent.avoidance import Neighbour
from robot_agent.executor import Executor, Phase, default_follower_factory
from robot_agent.journal import JOURNALED, Journal, default_journal_path
from shared.bus.node import Bad, Node, decoder, is_put, run_node
from shared.bus.options import add_bus_arguments, point, positive
from shared.bus.qos import Role, declare_publisher
from shared.bus.session import BusConfig
from shared.clock import WallClock, WorldClock
from shared.costs import KAPPA, first_row, subsequent_rows, task_legs
from shared.errors import ValidationError, WireError
from shared.keys import Keys
from shared.maps import OccupancyMap, Rect, default_map_path
from shared.model import Mode, Point, Robot, RobotClass, Task
from shared.msgs_fleet import (
    AgentReport,
    AgentStatus,
    Assignment,
    Availability,
    CostRows,
    Hello,
    PlanRequest,
    Register,
    ReportKind,
    StatusQuery,
    chain_from_links,
)
from shared.msgs_world import (
    ControlReply,
    MapChange,
    RemoveRobot,
    SpawnRobot,
    StatusRequest,
    VelocityCmd,
    WorldPoses,
    WorldStatus,
)
from shared.msgs_world import WorldClock as ClockMsg
from shared.paths import oracle_for, warm_fields
from shared.spec import FleetSpec, RobotSpec
from shared.wire import ErrorReply, decode, encode

log = logging.getLogger("jitfleet.agent")

SENSE = 4.0  # m: neighbours closer than this are passed to local avoidance
DEFAULT_LEASE_MS = 1000  # an agent's Zenoh lease: a frozen agent is noticed in about a second


@dataclass
class AgentConfig:
    """What one agent process runs with.

    Attributes:
        spec: the robot (shared/spec.py): id, spawn pose, speed, accel, radius, skills, mode, charger.
        bus: the router endpoint, namespace and lease.
        map: the occupancy map YAML every fleet process shares.
        world: drive a body in the sim2d world (False: integrate a kinematic body, wall clock).
        control_dt: world seconds between two velocity commands.
        margin: world seconds: aim to be at the delivery point this early.
        spawn_timeout: wall seconds to wait for the world to spawn the body / send a clock.
    """

    spec: RobotSpec
    bus: BusConfig = BusConfig(lease_ms=DEFAULT_LEASE_MS)
    map: str = str(default_map_path())
    world: bool = True
    control_dt: float = 0.1
    margin: float = 2.0
    spawn_timeout: float = 20.0
    journal: str | None = None  # the durable journal file (None: runs/agents/<ns>/<id>.journal.jsonl)


OVERRIDES = ("pose", "speed", "accel", "radius", "skills", "mode", "charger")


def parse_args(argv: list[str]) -> AgentConfig:
    """The agent's options: the robot from `--fleet FILE --id ID` (the launcher's resolved fleet spec) or
    from flags alone; flags given beside `--fleet` override the file's values."""
    ap = argparse.ArgumentParser(
        prog="jitfleet agent",
        description="Run one robot agent: it costs its own rows on its own inflated map, builds its own chain "
                    "from the coordinator's assignments and drives its body in the sim2d world.")
    ap.add_argument("--id", required=True, help="robot id (unique in the fleet)")
    ap.add_argument("--fleet", default=None,
                    help="the fleet spec file `jitfleet up` writes (runs/<ns>/fleet.json): the robot's values "
                         "come from it; the flags below override them")
    add_bus_arguments(ap)
    ap.add_argument("--map", default=str(default_map_path()), help="occupancy map YAML (default: bundled warehouse)")
    ap.add_argument("--pose", type=point, default=None, help="spawn pose x,y (default: its charger)")
    ap.add_argument("--speed", type=positive("--speed"), default=None, help="maximum speed, m/s (default 1)")
    ap.add_argument("--accel", type=positive("--accel"), default=None, help="maximum acceleration, m/s^2 (default 1)")
    ap.add_argument("--radius", type=positive("--radius"), default=None, help="footprint radius, m (default 0.3)")
    ap.add_argument("--skills", default=None, help="comma-separated skills, e.g. heavy,cold")
    ap.add_argument("--mode", choices=("active", "rest"), default=None,
                    help="start active (default), or at rest (a restarted robot rejoins as rest)")
    ap.add_argument("--charger", type=point, default=None,
                    help="where it rests, x,y (default: the map's nearest charging station)")
    ap.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS,
                    help=f"Zenoh lease announced by this agent, ms (default {DEFAULT_LEASE_MS})")
    ap.add_argument("--world", dest="world", action="store_true", default=True,
                    help="drive a body in the sim2d world (default)")
    ap.add_argument("--no-world", dest="world", action="store_false",
                    help="no world: integrate a kinematic body and use the wall clock")
    ap.add_argument("--margin", type=float, default=2.0, help="arrive this many world seconds before delivery")
    ap.add_argument("--control-dt", type=positive("--control-dt"), default=0.1,
                    help="world seconds between velocity commands")
    ap.add_argument("--journal", default=None,
                    help="the robot's durable journal of what it did, replayed to a (re)started coordinator "
                         "(default runs/agents/<ns>/<id>.journal.jsonl; 'none': in memory only)")
    a = ap.parse_args(argv)
    given: dict[str, Any] = {k: getattr(a, k) for k in OVERRIDES if getattr(a, k) is not None}
    if "skills" in given:
        given["skills"] = [s.strip() for s in given["skills"].split(",") if s.strip()]
    try:
        base = FleetSpec.load(a.fleet).robot(a.id).to_dict() if a.fleet else {"id": a.id}
        base.update(given)
        if "pose" not in base or "charger" not in base:
            omap = OccupancyMap.load(a.map)
            if "charger" not in base:
                base["charger"] = nearest_charger(omap, base.get("pose", (0.0, 0.0))) or base.get("pose", (0.0, 0.0))
            base.setdefault("pose", base["charger"])
        spec = RobotSpec.from_dict(base)
    except ValidationError as e:
        ap.error(str(e))
    return AgentConfig(spec=spec, bus=BusConfig(a.connect, a.ns, a.lease_ms, auth=a.auth), map=a.map, world=a.world,
                       control_dt=a.control_dt, margin=a.margin, journal=a.journal)


def nearest_charger(omap: OccupancyMap, pose) -> tuple[float, float] | None:
    st = omap.station_points("charging")
    if not st:
        return None
    return min(st.values(), key=lambda p: math.hypot(p[0] - pose[0], p[1] - pose[1]))


# --- costing (pure: unit-testable without Zenoh) -------------------------------------------------
class TaskCache:
    """The tasks this agent has costed, as Task objects with their pick-up -> delivery leg d(P_j, D_j).

    Every plan request carries the whole open set (so nothing can be missed); most of it is the same from one
    round to the next, and the legs are one Python path lookup per task. An entry is reused only for the same
    task id with the same points, times and skills, on the same oracle and map version; only the tasks of the
    latest request are kept."""

    def __init__(self) -> None:
        self.oracle = None
        self.map_version: int | None = None
        self.items: dict[tuple, tuple[Task, float]] = {}
        self.hits = self.misses = 0

    def tasks(self, table, oracle, map_version: int):
        if oracle is not self.oracle or map_version != self.map_version:
            self.oracle, self.map_version, self.items = oracle, map_version, {}
        items, new = self.items, {}
        skills = table.skills
        legs = np.empty(len(table))
        tasks: list[Task] = []
        for j, (tid, r) in enumerate(zip(table.ids, table.values.tolist())):
            key = (tid, *r, tuple(skills[j]) if j in skills else ())
            hit = items.get(key)
            if hit is None:
                self.misses += 1
                t = table.task(j)
                hit = (t, float(task_legs([t], oracle)[0]))  # the cost builder's own leg (its delivery's field)
            else:
                self.hits += 1
            new[key] = hit
            tasks.append(hit[0])
            legs[j] = hit[1]
        self.items = new
        return tasks, legs


def cost_rows(spec: RobotSpec, req: PlanRequest, oracle: Any, map_version: int,
              cache: TaskCache | None = None) -> CostRows | None:
    """This robot's CostRows for a PlanRequest, or None if it is not a candidate of that plan.

    `cache` (the agent's TaskCache) saves rebuilding the tasks and their legs on every round."""
    t0 = time.perf_counter()
    av = req.robots.get(spec.id)
    if av is None:
        return None
    tasks, legs = (cache or TaskCache()).tasks(req.tasks, oracle, map_version)
    robot = Robot(spec.id, (av.pose[0], av.pose[1]), spec.speed, spec.radius, frozenset(spec.skills),
                  Mode(av.mode) if av.mode in (Mode.ACTIVE, Mode.REST) else Mode.ACTIVE, av.time)
    fr = first_row(robot, tasks, oracle, req.t_ref, req.speed_factor, KAPPA, legs)
    shard = [k for k in req.shards.get(spec.id, []) if 0 <= k < len(tasks)]
    rows = {}
    if shard:
        cls = RobotClass(spec.speed, spec.radius, tuple(spec.skills))
        mat = subsequent_rows(cls, tasks, shard, oracle, req.speed_factor, KAPPA, legs)
        rows = {int(k): mat[i] for i, k in enumerate(shard)}
    return CostRows(plan_id=req.plan_id, robot=spec.id, map_version=map_version, first=fr.cost,
                    first_distance=fr.distance, first_late=fr.late, rows=rows, kappa=KAPPA,
                    compute_ms=(time.perf_counter() - t0) * 1e3)


def chain_for(robot: str, asg) -> tuple[list[Task], set[str]]:
    """This robot's chain (paper Algorithm 2) and the task ids the assignment gives to other robots."""
    index = {tid: j for j, tid in enumerate(asg.tasks.ids)}
    ids = chain_from_links(robot, asg.first, asg.next)
    chain = [asg.tasks.task(index[i]) for i in ids if i in index]
    elsewhere: set[str] = set()
    for other in asg.first:
        if other != robot:
            elsewhere.update(chain_from_links(other, asg.first, asg.next))
    return chain, elsewhere


class KinematicBody:
    """The body of a world-less agent: velocity tracks the command within the speed and accel limits."""

    def __init__(self, pose, speed: float, accel: float) -> None:
        self.x, self.y = pose
        self.vx = self.vy = 0.0
        self.speed, self.accel = speed, accel

    def apply(self, cmd, dt: float) -> None:
        vx, vy = cmd
        s = math.hypot(vx, vy)
        if s > self.speed:
            vx, vy = vx / s * self.speed, vy / s * self.speed
        dvx, dvy = vx - self.vx, vy - self.vy
        dv = math.hypot(dvx, dvy)
        lim = self.accel * dt
        if dv > lim:
            dvx, dvy = dvx / dv * lim, dvy / dv * lim
        self.vx += dvx
        self.vy += dvy
        self.x += self.vx * dt
        self.y += self.vy * dt


# --- the process -------------------------------------------------------------------------------
class Agent:
    def __init__(self, cfg: AgentConfig, session, stop) -> None:
        self.cfg = cfg
        self.spec = cfg.spec
        self.session = session
        self.stop = stop
        self.keys = Keys(cfg.bus.ns)
        self.base_map = OccupancyMap.load(cfg.map)
        self.map = self.base_map
        if self.spec.charger is None:
            self.spec = self.spec.with_(charger=nearest_charger(self.base_map, self.spec.pose) or self.spec.pose)
        assert self.spec.charger is not None
        self.map.check_point(self.spec.pose, f"agent {self.spec.id}: spawn pose")
        self.map.check_point(self.spec.charger, f"agent {self.spec.id}: charger")
        self.oracle = oracle_for(self.map, self.spec.radius)
        self.make_follower = lambda omap: default_follower_factory(self.spec.speed, self.spec.accel,
                                                                   self.spec.radius, omap,
                                                                   dt=cfg.control_dt)
        self.stations = [p for kind in self.base_map.stations.values() for p in kind.values()]
        self.executor = Executor(self.spec.id, self.oracle, self.spec.charger, self.make_follower(self.map),
                                 margin=cfg.margin, pose=self.spec.pose, rest=self.spec.mode == Mode.REST,
                                 speed=self.spec.speed, accel=self.spec.accel, stations=self.stations)
        self.clock = WorldClock() if cfg.world else WallClock(start=time.time())  # Unix seconds, as the coordinator
        self.q: queue.Queue[tuple] = queue.Queue()
        self._poses_lock = threading.Lock()
        self._poses: WorldPoses | None = None  # latest WorldPoses
        self._poses_pending = False
        self.pose: Point = self.spec.pose
        self.velocity = (0.0, 0.0)
        self.neighbours: list = []
        self.body = None if cfg.world else KinematicBody(self.spec.pose, self.spec.speed, self.spec.accel)
        self.last_cmd_t = -math.inf
        self.last_cmd = (0.0, 0.0)
        self.poses_seq = -1  # the last world poses message seen (lockstep: every command answers it)
        self.last_state_wall = 0.0
        self.plans_seen = 0
        self.rows_sent = 0
        self.task_cache = TaskCache()  # tasks and legs costed in earlier rounds (costing thread only)
        self.plan_q: queue.Queue = queue.Queue()  # PlanRequests for the costing thread
        self._costing: threading.Thread | None = None
        self.decl: list[Any] = []  # every declared entity, kept alive for the process's life
        jpath = cfg.journal if cfg.journal is not None else default_journal_path(cfg.bus.ns, self.spec.id)
        self.journal = Journal(None if str(jpath).lower() == "none" else jpath)
        self.coordinator_up: bool | None = None  # the coordinator's liveliness token, as last seen
        self.last_replay_wall = -math.inf
        self.due: dict[str, float] = {}  # delivery time of each task an assignment gave this robot
        self.last_clock_wall: float | None = None  # when the last world clock sample arrived (wall)
        self.respawning = False
        self.coordinator: str | None = None  # the coordinator followed (module docstring)
        self.ignored = 0  # plan requests and assignments from another coordinator
        self.bad: dict[str, int] = {}  # key -> messages on it this agent could not use (AgentStatus.bad_messages)
        self._bad_lock = threading.Lock()
        self.coordinator_gone_wall: float | None = None  # when the coordinator's token vanished (wall)
        self.router_gone_wall = -math.inf  # when a router's token last vanished (wall)
        self.cut_off = False  # the coordinator's site is cut off: only what is on board is kept
        self.spawned_wall: float | None = None  # when the world last spawned our body (wall; None: never)
        self.missing_wall = -math.inf  # when we last found the world without our body (wall)

    def warm_up(self) -> tuple[int, float]:
        """Compute the distance field of every station (pick-up, packing, charging) and of the spawn pose.

        The first plan round then only needs the fields of its own pose and of off-station task points:
        without this, several agents computing cold fields at once on a small machine miss the row
        deadline. Returns (fields, wall seconds).
        """
        t0 = time.perf_counter()
        n = warm_fields(self.oracle, self.base_map, [self.spec.pose], self.stop)
        return n, time.perf_counter() - t0

    # --- callbacks: decode and enqueue only -------------------------------------------------------
    def _put_bad(self, bad: Bad) -> None:
        self.q.put(("bad", (bad.key, bad.reason)))

    def bad_counts(self) -> dict[str, int]:
        with self._bad_lock:
            return dict(self.bad)

    def count_bad(self, key: str, why: str) -> None:
        """A message on `key` this agent could not use: counted per key, logged at the first and every 100th."""
        with self._bad_lock:  # the loop and the costing thread both count
            n = self.bad[key] = self.bad.get(key, 0) + 1
        if n % 100 == 1:
            log.warning("bad message on %s: %s (%d on that key so far)", key, why, n)

    def _cb(self, tag: str, *types: type) -> Any:
        """A decode-and-enqueue callback: (tag, message) into the loop's queue, or ("bad", why)."""
        return decoder(lambda item: self._put_bad(item) if isinstance(item, Bad) else self.q.put(item), *types,
                       wrap=lambda key, msg: (tag, msg))

    def _on_poses(self, sample):
        try:
            msg = decode(sample.payload.to_bytes(), WorldPoses)
        except WireError as e:
            self.q.put(("bad", (str(sample.key_expr), str(e))))
            return
        with self._poses_lock:
            self._poses = msg
            pending, self._poses_pending = self._poses_pending, True
        if not pending:
            self.q.put(("poses", None))

    def _on_clock(self, sample):
        try:
            m = decode(sample.payload.to_bytes(), ClockMsg)
        except WireError as e:
            self.q.put(("bad", (str(sample.key_expr), str(e))))
            return
        if isinstance(self.clock, WorldClock):  # subscribed only with a world
            self.clock.update(m.t, m.speed)
        wall = time.monotonic()
        last, self.last_clock_wall = self.last_clock_wall, wall
        lease_s = (self.cfg.bus.lease_ms or DEFAULT_LEASE_MS) / 1000.0
        if last is not None and wall - last > max(2.0, 2.0 * lease_s):
            self.q.put(("link", wall - last))  # no clock for longer than a lease: our own link was down

    def _on_plan_request(self, item: Any) -> None:
        """A plan request goes to the costing thread (rows do not wait for a control step of the loop);
        a Hello to the loop, as every other message."""
        if isinstance(item, Bad):
            self._put_bad(item)
        elif isinstance(item, PlanRequest):
            self.plan_q.put(item)
        else:
            self.q.put(("plan", item))

    def costing(self) -> None:
        """The costing thread: answer plan requests, the newest first (an older queued one is already
        superseded: the coordinator ignores rows for a stale plan). Reads only the request, the config and
        one oracle reference; the executor stays the loop's."""
        while not self.stop.is_set():
            try:
                req = self.plan_q.get(timeout=1.0)
            except queue.Empty:
                continue
            while True:
                try:
                    newer = self.plan_q.get_nowait()
                except queue.Empty:
                    break
                if req.coordinator != self.coordinator:  # superseded, and not ours anyway: counted
                    self.from_coordinator(req, "plan request")
                req = newer
            try:
                self.on_plan(req)
            except Exception:  # one bad request must not stop the costing
                log.exception("error costing plan %s", getattr(req, "plan_id", "?"))

    # --- setup ---------------------------------------------------------------------------------
    def declare(self) -> None:
        s, k, cfg = self.session, self.keys, self.cfg
        self.token = s.liveliness().declare_token(k.alive(self.spec.id))
        self.pub_report = declare_publisher(s, k.agent_report(self.spec.id), Role.REPORT)
        self.pub_rows = declare_publisher(s, k.plan_rows(self.spec.id), Role.ROWS)
        self.pub_register = declare_publisher(s, k.agent_register(self.spec.id), Role.REPORT)
        self.pub_cmd = declare_publisher(s, k.world_cmd(self.spec.id), Role.COMMAND) if cfg.world else None
        self.decl += [
            self.token, self.pub_report, self.pub_rows, self.pub_register,
            s.declare_subscriber(k.plan_request, decoder(self._on_plan_request, PlanRequest, Hello)),
            s.declare_subscriber(k.assignment, self._cb("assignment", Assignment)),
            s.declare_queryable(k.agent_status(self.spec.id), lambda q: self.q.put(("status", q))),
            s.liveliness().declare_subscriber(
                k.coordinator_alive, lambda smp: self.q.put(("coordinator", is_put(smp))),
                history=True),
            s.liveliness().declare_subscriber(
                k.router_alive_all, lambda smp: self.q.put(("router", is_put(smp))), history=True),
        ]
        if self._costing is None:
            self._costing = threading.Thread(target=self.costing, name=f"costing-{self.spec.id}", daemon=True)
            self._costing.start()
        if cfg.world:
            self.decl += [
                s.declare_subscriber(k.world_poses, self._on_poses),
                s.declare_subscriber(k.world_clock, self._on_clock),
                s.declare_subscriber(k.world_map, self._cb("map", MapChange)),
            ]

    def spawn(self) -> None:
        """Ask the world for a body at the spawn pose; a stale body of the same id is replaced."""
        cfg = self.cfg
        sp = self.spec
        req = SpawnRobot(sp.id, sp.pose[0], sp.pose[1], sp.radius, sp.speed, sp.accel)
        deadline = time.monotonic() + cfg.spawn_timeout
        replaced = False
        last = "no answer from the world's control queryable"
        while time.monotonic() < deadline and not self.stop.is_set():
            reply = None
            for r in self.session.get(self.keys.world_body(sp.id), payload=encode(req), timeout=3.0):
                if r.ok is not None:
                    try:
                        reply = decode(r.ok.payload.to_bytes(), ControlReply)
                    except WireError as e:
                        last = f"bad reply from the world: {e}"
                else:
                    last = f"world error: {r.err.payload.to_bytes()[:200]!r}"
            if reply is not None:
                if reply.ok:
                    self.spawned_wall = time.monotonic()
                    return
                last = f"world refused the spawn: {reply.reason}"
                if not replaced and "exist" in reply.reason.lower():
                    # a restart: the old body (failed, or not yet marked so) is replaced by this agent's,
                    # where the old one stands (the same robot rebooted)
                    replaced = True
                    old = self.world_body()
                    list(self.session.get(self.keys.world_body(self.spec.id), payload=encode(RemoveRobot(self.spec.id)),
                                          timeout=3.0))
                    if old is not None:
                        req.x, req.y = old.x, old.y
                        self.spec = self.spec.with_(pose=(old.x, old.y))
                        self.pose = self.spec.pose
                        self.executor.pose = self.spec.pose
                    log.info("replaced a stale body of %s at (%.2f, %.2f)", self.spec.id, req.x, req.y)
                    continue
                raise RuntimeError(last)
            self.stop.wait(0.2)
        raise RuntimeError(f"agent {self.spec.id}: cannot spawn its body: {last}")

    def world_body(self):
        """This robot's body in the world's status, or None."""
        for r in self.session.get(self.keys.world_status, payload=encode(StatusRequest()), timeout=3.0):
            if r.ok is None:
                continue
            try:
                st = decode(r.ok.payload.to_bytes(), WorldStatus)
            except WireError:
                continue
            for b in st.robots:
                if b.id == self.spec.id:
                    return b
        return None

    def register(self) -> None:
        """Publish this robot's spec (its Register) for the coordinator."""
        self.pub_register.put(encode(Register(self.spec, os.getpid())))

    # --- reports -------------------------------------------------------------------------------
    def mode(self) -> Mode:
        """REST at (or on the way to) its charger with nothing to do, else ACTIVE."""
        ex = self.executor
        if ex.committed is None and not ex.queue and ex.phase in (Phase.TO_REST, Phase.RESTING):
            return Mode.REST
        if ex.committed is None and not ex.queue and ex.phase == Phase.IDLE and self.spec.mode == Mode.REST \
                and ex.plan_id == 0:
            return Mode.REST
        return Mode.ACTIVE

    def availability(self) -> Availability:
        """Where and from when (world time) this robot is free, as the coordinator plans it."""
        pose, t, committed = self.executor.availability(self.clock.now())
        return Availability((pose[0], pose[1]), float(t), self.mode(), committed)

    def report(self, kind: ReportKind | str, task: str | None = None, detail: str = "",
               t: float | None = None) -> None:
        """Publish an AgentReport of `kind` at world time `t` (now by default), with the availability."""
        rep = AgentReport(self.spec.id, ReportKind(kind), self.clock.now() if t is None else t, self.pose, task,
                          self.executor.plan_id, self.availability(), detail)
        self.pub_report.put(encode(rep))
        if kind not in ("state",):
            log.info("%s %s %s %s", kind, task or "", detail, f"t={rep.t:.2f}")

    def flush_events(self) -> None:
        for ev in self.executor.drain():
            detail = ev.detail
            if ev.kind == "delivered":
                detail = f"{ev.detail}; actual={ev.data.get('actual', ev.t):.3f}"
            if ev.kind in JOURNALED and ev.task:
                self.journal.append(ev.kind, ev.task, ev.t, detail, self.executor.plan_id,  # on disk first
                                    self.due.get(ev.task))
            self.report(ev.kind, ev.task, detail, t=ev.t)

    def replay(self, why: str) -> None:
        """Re-send the journal (oldest first), then the current state: a (re)started coordinator rebuilds
        what this robot did while it was away, before it plans this robot again."""
        if time.monotonic() - self.last_replay_wall < 0.5:
            return  # a Hello and the coordinator's token arrive together: one replay
        self.last_replay_wall = time.monotonic()
        av = self.availability()
        entries = self.replay_entries()
        for e in entries:
            self.pub_report.put(encode(AgentReport(self.spec.id, ReportKind(e.kind), e.t, self.pose, e.task, e.plan_id,
                                                   av, e.detail, replay=True, due=e.due)))
        self.report("state", None, f"replayed {len(entries)} journal entr{'y' if len(entries) == 1 else 'ies'}")
        log.info("replayed %d journal entries (%s)", len(entries), why)

    def replay_entries(self) -> list:
        """One entry per journaled task, its last: a delivery or failure always; a start or pick-up only for
        the task this robot still holds (an older one it no longer has is not its to claim); a released
        task not at all. Oldest first."""
        last: dict[str, Any] = {}
        for e in self.journal.replay():
            last.pop(e.task, None)
            last[e.task] = e
        ex = self.executor
        held = ex.committed.id if ex.committed is not None else None
        return [e for e in last.values()
                if e.kind in ("delivered", "failed") or (e.kind in ("started", "picked") and e.task == held)]

    def on_link(self, gap: float) -> None:
        """Our own link was down for `gap` wall seconds (longer than our lease): the coordinator has taken
        our tasks not on board away, so drop them; the loaded one we still deliver. Then tell it all.
        Unless the world answers without our body: then it was the world that was away (it restarted) and
        the coordinator still counts on our chain (`body_missing`)."""
        if self.cfg.world and self.coordinator_up and (
                self.missing_wall >= time.monotonic() - gap - 2.0 or self.world_body() is None):
            log.warning("no world clock for %.1f s but the coordinator stayed: the world restarted", gap)
            if not self.respawning and self.missing_wall < time.monotonic() - gap - 2.0:
                self.body_missing()
            return
        dropped = self.executor.keep_on_board(f"link down for {gap:.1f} s")
        log.warning("own link was down for %.1f s: kept only what is on board (%s); dropped %s", gap,
                    self.executor.loaded or "nothing", dropped or "nothing")
        self.flush_events()
        self.register()
        self.last_replay_wall = -math.inf
        self.replay("own link back")

    def respawn(self) -> None:
        """Our body is frozen in the world (we were declared failed while unreachable): take a new one where
        it stands, so that we are not a zombie; the coordinator plans us only once we report again."""
        self.respawning = True
        try:
            self.executor.keep_on_board("body frozen")
            self.spawn()
            log.warning("our body had been frozen (declared failed while unreachable): respawned at (%.2f, %.2f)",
                        *self.spec.pose)
            self.flush_events()
            self.register()
            self.last_replay_wall = -math.inf
            self.replay("body respawned")
        except RuntimeError as e:
            log.error("our body is frozen and could not be respawned: %s; staying silent (failed)", e)
        finally:
            self.respawning = False

    def body_missing(self) -> None:
        """The world publishes poses without our body: it restarted (`jitfleet up --supervise-world` brings
        it back empty, its clock at the fleet's time). Take a new body where we stand and keep the chain:
        nothing was reassigned, the coordinator never lost us."""
        self.respawning = True
        self.missing_wall = time.monotonic()
        try:
            self.spec = self.spec.with_(pose=self.pose)
            self.spawn()
            log.warning("the world has no body of ours (it restarted): respawned at (%.2f, %.2f); chain kept %s",
                        *self.spec.pose, self.executor.chain_ids())
            self.register()
            self.report("state", None, "body respawned in a restarted world")
        except RuntimeError as e:
            log.error("the world has no body of ours and could not spawn one: %s", e)
            self.spawned_wall = time.monotonic()  # try again in a while, not at every poses message
        finally:
            self.respawning = False

    def on_coordinator(self, up: bool) -> None:
        """The coordinator's liveliness token came or went. Gone with our link up: keep executing the
        committed chain (the plan stays valid until a newer one). Back: register and replay the journal."""
        was, self.coordinator_up = self.coordinator_up, up
        if up and was is not True:
            self.register()
            self.replay("coordinator appeared" if was is None else "coordinator came back")
        elif not up and was:
            self.coordinator_gone_wall = time.monotonic()
            log.warning("the coordinator's liveliness token vanished: keeping the committed chain %s",
                        self.executor.chain_ids())
        if up:
            self.coordinator_gone_wall, self.cut_off = None, False
        self.check_cut_off()

    CUT_WINDOW = 2.0  # wall seconds: a router's token and the coordinator's vanishing this close is one cut

    def on_router(self, up: bool) -> None:
        """A router's token came or went (keys.router_alive_all)."""
        if not up:
            self.router_gone_wall = time.monotonic()
            self.check_cut_off()

    def check_cut_off(self) -> None:
        """The coordinator's token and a router's vanished together: the coordinator's site is cut off from
        ours (its process may well be alive and reassigning our work), which is our link down, not a crash:
        keep only what is on board and drop the rest, as after our own link was down. The world's clock
        may keep coming (it is on our side), so this is not seen by the clock's silence."""
        gone = self.coordinator_gone_wall
        if self.cut_off or gone is None or abs(gone - self.router_gone_wall) > self.CUT_WINDOW:
            return
        self.cut_off = True
        dropped = self.executor.keep_on_board("the coordinator's site is cut off (its router's token vanished)")
        log.warning("the coordinator's token vanished with a router's: its site is cut off; kept only what is "
                    "on board (%s); dropped %s", self.executor.loaded or "nothing", dropped or "nothing")
        self.flush_events()

    # --- handlers ------------------------------------------------------------------------------
    def from_coordinator(self, msg, what: str) -> bool:
        """True for a plan request or assignment of the coordinator this agent follows (before any, the first
        one heard is adopted); another coordinator's is counted and logged (the first and every 100th)."""
        sender = getattr(msg, "coordinator", "")
        if self.coordinator is None:
            self.coordinator = sender
            log.info("following coordinator %r (its %s)", sender, what)
        if sender == self.coordinator:
            return True
        self.ignored += 1
        self.count_bad(self.keys.assignment if what == "assignment" else self.keys.plan_request,
                       f"a {what} from coordinator {sender!r}, not from {self.coordinator!r}")
        if self.ignored % 100 == 1:
            log.warning("ignored a %s from coordinator %r: this agent follows %r (%d ignored so far)", what,
                        sender, self.coordinator, self.ignored)
        return False

    def on_plan(self, msg) -> None:
        if isinstance(msg, Hello):
            if msg.coordinator != self.coordinator:
                log.info("following coordinator %r (its Hello; was %r)", msg.coordinator, self.coordinator)
                self.coordinator = msg.coordinator
            self.register()
            self.replay("hello")
            return
        if not self.from_coordinator(msg, "plan request"):
            return
        self.plans_seen += 1
        oracle = self.oracle  # one reference for the whole request: a map change replaces it, not this one
        version = oracle.map.version if hasattr(oracle, "map") else self.map.version
        rows = cost_rows(self.spec, msg, oracle, version, self.task_cache)
        if rows is not None:
            self.rows_sent += 1
            rows.seq = self.rows_sent
            self.pub_rows.put(encode(rows))

    def on_assignment(self, asg) -> None:
        if not self.from_coordinator(asg, "assignment"):
            return
        if asg.plan_id <= self.executor.plan_id:
            self.count_bad(self.keys.assignment,
                           f"assignment {asg.plan_id}: not newer than plan {self.executor.plan_id}")
            return  # a stale plan epoch (a replay, or overtaken): fenced, changes nothing
        chain, elsewhere = chain_for(self.spec.id, asg)
        for t in chain:
            self.due[t.id] = float(t.delivery_time)
        if self.executor.apply(asg.plan_id, chain, elsewhere, rest=self.spec.id in asg.rest,
                               committed=asg.committed, release=asg.release):
            if self.spec.id in asg.rest and not chain:
                self.executor.go_rest()
            self.flush_events()
            self.report("state", None, f"plan {asg.plan_id}: chain {self.executor.chain_ids()}")

    def on_map(self, m) -> None:
        if m.version < self.map.version:  # an older map (a replay, or overtaken): never undo newer closures
            self.count_bad(self.keys.world_map, f"stale map version {m.version} (this agent has {self.map.version})")
            return
        if m.version == self.map.version:
            return
        try:
            rects = [Rect.from_list(c) for c in m.closures]
        except ValidationError as e:
            self.count_bad(self.keys.world_map, f"map change {m.version}: {e}")
            return
        self.map = self.base_map.with_closures(rects, m.version)
        self.oracle = oracle_for(self.map, self.spec.radius)
        self.executor.set_oracle(self.oracle, self.map, self.make_follower(self.map))
        self.flush_events()
        self.report("state", None, f"map version {m.version}: {len(rects)} closure(s)")

    def on_status(self, q) -> None:
        payload = q.payload
        data = payload.to_bytes() if payload is not None else b""
        if data:  # the CLI and the dashboard send nothing; anything else must be a StatusQuery
            try:
                decode(data, StatusQuery)
            except WireError as e:
                self.count_bad(self.keys.agent_status(self.spec.id), str(e))
                try:
                    q.reply_err(encode(ErrorReply(f"malformed status query: {e}")))
                finally:
                    q.drop()
                return
        ex = self.executor
        st = AgentStatus(self.spec.id, self.mode(), ex.phase.value, self.clock.now(), self.pose,
                         ex.committed.id if ex.committed else None, ex.loaded, ex.chain_ids(), ex.plan_id,
                         self.map.version, self.cfg.world, os.getpid(), len(ex.delivered), self.plans_seen,
                         self.rows_sent, self.coordinator or "", self.ignored, self.bad_counts())
        try:
            q.reply(self.keys.agent_status(self.spec.id), encode(st))
        finally:
            q.drop()

    # --- control -------------------------------------------------------------------------------
    def take_poses(self):
        with self._poses_lock:
            msg, self._poses, self._poses_pending = self._poses, None, False
        return msg

    def control(self, t: float) -> None:
        """One control step at world time t: executor -> velocity -> body."""
        cmd = self.executor.step(self.pose, self.velocity, self.neighbours, t)
        self.last_cmd_t = t
        self.last_cmd = (float(cmd[0]), float(cmd[1]))
        if not all(math.isfinite(v) for v in self.last_cmd):  # never a command the world refuses
            log.warning("the executor gave a non-finite command %s at t=%.2f: stopping instead", self.last_cmd, t)
            self.last_cmd = (0.0, 0.0)
        if self.pub_cmd is not None:
            self.pub_cmd.put(encode(VelocityCmd(self.spec.id, *self.last_cmd, t, self.poses_seq)))
        else:
            assert self.body is not None  # a world-less agent integrates its own body
            self.body.apply(cmd, self.cfg.control_dt)
            self.pose = (self.body.x, self.body.y)
            self.velocity = (self.body.vx, self.body.vy)
        self.flush_events()

    def on_poses(self) -> None:
        msg = self.take_poses()
        if msg is None:
            return
        me = None
        nbrs = []
        for r in msg.robots:
            if r.id == self.spec.id:
                me = r
        if me is None:
            if self.spawned_wall is not None and not self.respawning and time.monotonic() - self.spawned_wall > 1.0:
                self.body_missing()  # the world answers without our body: it restarted
            return
        if me.failed:
            if not self.respawning:
                self.respawn()
            return  # a frozen body is not ours to drive, and its pose is not news for the coordinator
        for r in msg.robots:
            if r.id != self.spec.id and (r.x - me.x) ** 2 + (r.y - me.y) ** 2 <= SENSE * SENSE:
                nbrs.append(Neighbour(r.x, r.y, 0.0 if r.failed else r.vx, 0.0 if r.failed else r.vy, r.radius, r.id))
        self.pose = (me.x, me.y)
        self.velocity = (me.vx, me.vy)
        self.neighbours = nbrs
        self.poses_seq = msg.seq
        if msg.t - self.last_cmd_t >= self.cfg.control_dt * 0.999 or msg.t < self.last_cmd_t:
            self.control(msg.t)
        elif msg.lockstep and self.pub_cmd is not None:
            # the world waits for an answer to every poses message: between two control periods, the last
            # command again (the body keeps it anyway), now answering this message

            self.pub_cmd.put(encode(VelocityCmd(self.spec.id, *self.last_cmd, self.last_cmd_t, msg.seq)))

    def wall_timeout(self) -> float:
        """Wall seconds until the next thing to do without new input (a timed step or a state report)."""
        speed = self.clock.speed if self.clock.speed > 0 else 1.0
        out = 1.0
        if not self.cfg.world:
            out = self.cfg.control_dt / speed - (time.monotonic() - self._last_tick_wall)
        dl = self.executor.next_deadline()
        if dl is not None:
            out = min(out, (dl - self.clock.now()) / speed)
        return max(0.0, min(out, 1.0))

    def loop(self) -> None:
        self._last_tick_wall = time.monotonic()
        handlers = {"plan": self.on_plan, "assignment": self.on_assignment, "map": self.on_map,
                    "status": self.on_status, "coordinator": self.on_coordinator, "link": self.on_link,
                    "router": self.on_router}
        while not self.stop.is_set():
            try:
                tag, item = self.q.get(timeout=self.wall_timeout())
            except queue.Empty:
                tag, item = None, None
            if tag == "poses":
                try:
                    self.on_poses()
                except Exception:  # forged or broken poses must not kill the robot
                    log.exception("error handling poses")
            elif tag == "bad":
                self.count_bad(*item)
            elif tag is not None:
                try:
                    handlers[tag](item)
                except Exception:  # one bad message must not kill the robot
                    log.exception("error handling %s", tag)
            now = self.clock.now()
            if not self.cfg.world:
                if time.monotonic() - self._last_tick_wall >= self.cfg.control_dt / max(self.clock.speed, 1e-9) - 1e-4:
                    self._last_tick_wall = time.monotonic()
                    self.control(now)
            else:
                dl = self.executor.next_deadline()
                if dl is not None and now >= dl and now > self.last_cmd_t:
                    self.control(now)  # deliver at the exact time, between two poses samples
            if time.monotonic() - self.last_state_wall >= 1.0:
                self.last_state_wall = time.monotonic()
                self.report("state")

    def halt(self) -> None:
        if self.pub_cmd is not None:
            try:
                # step -1: not an answer to a poses message
                self.pub_cmd.put(encode(VelocityCmd(self.spec.id, 0.0, 0.0, self.clock.now())))
            except Exception:
                pass


def run(cfg: AgentConfig) -> int:
    """Run the agent until SIGTERM/SIGINT: 0 after a clean stop, 1 when the bus or the world cannot be
    reached, 2 for a bad map or spec."""
    rid = cfg.spec.id
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s agent {rid} %(levelname)s %(message)s")
    try:
        OccupancyMap.load(cfg.map)
    except ValidationError as e:
        print(f"jitfleet agent {rid}: {e}", file=sys.stderr)
        return 2
    return run_node("agent", cfg.bus, lambda node: _serve(cfg, node), prog=f"jitfleet agent {rid}")


def _serve(cfg: AgentConfig, node: Node) -> int:
    rid = cfg.spec.id
    try:
        agent = Agent(cfg, node.session, node.stop)
    except ValidationError as e:
        print(f"jitfleet agent {rid}: {e}", file=sys.stderr)
        return 2
    try:
        agent.declare()
        if cfg.world:
            try:
                agent.spawn()
            except RuntimeError as e:
                print(f"jitfleet agent {rid}: {e}", file=sys.stderr)
                return 1
            if isinstance(agent.clock, WorldClock) and not agent.clock.wait_until_synced(cfg.spawn_timeout):
                print(f"jitfleet agent {rid}: no world clock on {agent.keys.world_clock}", file=sys.stderr)
                return 1
        n, dt = agent.warm_up()
        log.info("warmed %d distance field(s) in %.2f s", n, dt)
        # Everything alive now (modules, map, fields) lives as long as the process: keep it out of the
        # collector, so that a full collection during a plan round is not a 20-80 ms pause (measured).
        gc.collect()
        gc.freeze()
        if cfg.spec.mode == Mode.REST:
            agent.executor.go_rest()
        agent.register()
        agent.report("state", None, "registered")  # the coordinator plans a robot only once it reported
        node.ready(id=rid, pid=os.getpid(), mode=cfg.spec.mode.value, world=int(cfg.world))
        agent.flush_events()
        agent.loop()
        return 0
    finally:
        agent.halt()


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
