"""`jitfleet coordinator`: task intake, ledger, planning rounds over Zenoh, failure events, status.

One Zenoh client session. Every callback only decodes the key (or not even that) and enqueues into one
`queue.Queue`; a single loop thread (the main thread) does all the work through the pure
`coordinator.state.CoordinatorState`, so no lock guards the state. Keys are in shared/keys.py, messages
in shared/msgs_fleet.py.

- liveliness `alive/*` (history): PUT = agent alive, DELETE = lost -> robot failed, replan
- `agent/*/register`, `agent/*/report`, `plan/rows/*`: agents' specs, task events, cost rows
- `world/clock`, `world/map` (with --world): the fleet's time and road closures
- queryables `coordinator/tasks` (SubmitTask -> SubmitReply, answered when the plan that decides it is
  verified), `coordinator/status` (StatusQuery -> StatusReply) and `coordinator/control` (ControlRequest ->
  ControlResult: cancel, decommission, recommission, clear, close/open a road; coordinator/controls.py)
- publishes `plan/request` (Hello at start, then PlanRequests), `plan/assignment`, `events`
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import os
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import zenoh

from coordinator.ledger import DEFAULT_PATH, Ledger, LedgerError
from coordinator.refresh import BackgroundSolver
from coordinator.solver import METHODS
from coordinator.state import DEFAULT_SPEED_FACTOR, CoordinatorState, RoundResult
from shared.bus.node import Node, StopFlag, run_node
from shared.bus.options import add_bus_arguments
from shared.bus.qos import Role, declare_publisher
from shared.bus.seq import SeqGaps
from shared.bus.session import DEFAULT_ENDPOINT, BusConfig
from shared.clock import WallClock, WorldClock
from shared.errors import ValidationError, WireError
from shared.keys import DEFAULT_NS, Keys, robot_from_key
from shared.maps import OccupancyMap, default_map_path
from shared.msgs_fleet import (
    AgentReport,
    ClockStatus,
    ControlAction,
    ControlCode,
    ControlRequest,
    ControlResult,
    CostRows,
    EventKind,
    Hello,
    Register,
    ReplyCode,
    StatusQuery,
    SubmitReply,
    SubmitTask,
)
from shared.msgs_world import CloseRoad, ControlReply, FailRobot, MapChange, OpenRoad, RemoveRobot, WorldHold
from shared.msgs_world import WorldClock as ClockMsg
from shared.paths import oracle_for, warm_fields
from shared.wire import decode, encode, error_payload

log = logging.getLogger("jitfleet.coordinator")

WARN_EVENTS = frozenset({EventKind.BAD_MESSAGE, EventKind.TASK_FAILED, EventKind.ROBOT_FAILED, EventKind.LATE})
# bad_message events per key (or robot) per BAD_WINDOW_S wall seconds; beyond, the messages are counted and
# told in one summary event per key and window, so a flood of junk is neither an event nor a ledger row each,
# and every one is still counted (the events' `count`s add up to the messages)
BAD_EVENTS_PER_WINDOW = 10
BAD_WINDOW_S = 2.0
HELD_MAX = 20000  # input kept before the world clock arrives; beyond, the oldest are dropped and counted


@dataclass(slots=True)
class Config:
    connect: str = DEFAULT_ENDPOINT
    ns: str = DEFAULT_NS
    map: str | None = None
    method: str = "lexicographic"
    speed_factor: float = DEFAULT_SPEED_FACTOR
    row_deadline: float = 0.5
    ledger: str = str(DEFAULT_PATH)
    world: bool = True
    tolerance: float = 1.0
    submit_timeout: float = 4.0
    grace: float = 3.0
    log_level: str = "INFO"
    overdue_grace: float = 10.0
    auth: str | None = None  # client auth file of a secured fleet (--auth / $JITFLEET_AUTH)
    horizon: float = 3600.0
    refresh: str = "background"  # the periodic full solve: "background" (coordinator/refresh.py) or "inline"


def parse_args(argv: list[str]) -> Config:
    ap = argparse.ArgumentParser(prog="jitfleet coordinator",
                                 description="Run the fleet coordinator: accepts tasks, keeps them in an SQLite "
                                             "ledger, collects cost rows from the agents, plans, publishes "
                                             "assignments, tracks failures and answers status queries.")
    add_bus_arguments(ap)
    ap.add_argument("--map", default=None, help="map YAML (default: the bundled warehouse map)")
    ap.add_argument("--method", choices=METHODS, default="lexicographic", help="solver method")
    ap.add_argument("--speed-factor", type=float, default=DEFAULT_SPEED_FACTOR,
                    help="plan with this fraction of each robot's maximum speed (default "
                         f"{DEFAULT_SPEED_FACTOR:g}, measured on real runs: the slowest driven leg to a pick-up "
                         "reached 0.69 of top speed)")
    ap.add_argument("--row-deadline", type=float, default=0.5,
                    help="wall seconds to wait for the agents' cost rows (default 0.5)")
    ap.add_argument("--ledger", default=str(DEFAULT_PATH),
                    help=f"SQLite ledger file, or :memory: (default {DEFAULT_PATH})")
    ap.add_argument("--world", dest="world", action="store_true", default=True,
                    help="use the world's clock from the world clock topic (default)")
    ap.add_argument("--no-world", dest="world", action="store_false",
                    help="no world runs: use the wall clock (Unix seconds)")
    ap.add_argument("--tolerance", type=float, default=1.0,
                    help="seconds a delivery may differ from its time and still count as on time (default 1)")
    ap.add_argument("--submit-timeout", type=float, default=4.0,
                    help="wall seconds a submission may wait for its plan before it is answered 'busy'")
    ap.add_argument("--grace", type=float, default=3.0,
                    help="wall seconds after start before robots holding reloaded tasks count as failed")
    ap.add_argument("--overdue-grace", type=float, default=10.0,
                    help="fleet seconds after delivery time + tolerance before an accepted task without a "
                         "delivery report is marked failed (default 10)")
    ap.add_argument("--horizon", type=float, default=3600.0,
                    help="fleet seconds ahead a delivery time may be; later ones are refused (default 3600)")
    ap.add_argument("--refresh", choices=("background", "inline"), default="background",
                    help="where the full solve that checks the incremental replans runs: 'background' (default) "
                         "solves every replanned round's problem from scratch in a child process and plans a new "
                         "round from it when it is better; 'inline' solves every 10th round from scratch in the "
                         "round itself (that round waits for it: about 1 s at 400 open tasks of three classes)")
    ap.add_argument("--log-level", default="INFO", help="logging level on stderr (default INFO)")
    a = ap.parse_args(argv)
    if a.speed_factor <= 0 or a.speed_factor > 1.0:
        ap.error(f"--speed-factor must be in (0, 1], got {a.speed_factor}")
    if a.row_deadline <= 0:
        ap.error(f"--row-deadline must be > 0, got {a.row_deadline}")
    if a.overdue_grace < 0:
        ap.error(f"--overdue-grace must be >= 0, got {a.overdue_grace}")
    if not a.horizon > 0 or a.horizon == float("inf"):
        ap.error(f"--horizon must be a positive number of seconds, got {a.horizon}")
    return Config(a.connect, a.ns, a.map, a.method, a.speed_factor, a.row_deadline, a.ledger, a.world,
                  a.tolerance, a.submit_timeout, a.grace, a.log_level, a.overdue_grace, a.auth, a.horizon,
                  a.refresh)


# --- what the callbacks enqueue -------------------------------------------------------------------

class Topic(Enum):
    REGISTER = "register"
    REPORT = "report"
    ROWS = "rows"
    MAP = "map"
    SUBMIT = "submit"
    STATUS = "status"
    WORLD_REPLY = "world_reply"
    CONTROL = "control"
    BAD = "bad"  # a sample a callback could not decode (key, reason as UTF-8): a bad message for the loop


@dataclass(slots=True)
class Alive:
    robot: str
    alive: bool


@dataclass(slots=True)
class Sample:
    topic: Topic
    key: str
    data: bytes


@dataclass(slots=True)
class RoadAnswer:
    """The world's answer to a road request made for an operator's control query (replied by the loop)."""

    query: Query
    req: ControlRequest
    reply: ControlReply | None  # None: the world did not answer
    error: str = ""


@dataclass(slots=True)
class _BadWindow:
    """One key's bad_message window (Service.bad): when it began, the events told in it, what is held back."""

    start: float
    robot: str | None
    key: str | None
    events: int = 0
    held: int = 0  # messages beyond BAD_EVENTS_PER_WINDOW, told in the window's summary
    last: str = ""


@dataclass(slots=True)
class Query:
    topic: Topic
    query: Any  # zenoh.Query, replied to (and dropped) by the loop

    def payload(self) -> bytes:
        p = self.query.payload
        return b"" if p is None else p.to_bytes()


# --- the service --------------------------------------------------------------------------------

class Service:
    def __init__(self, cfg: Config, session: zenoh.Session, state: CoordinatorState, ledger: Ledger,
                 clock: WorldClock | WallClock) -> None:
        self.cfg = cfg
        self.s = session
        self.st = state
        self.ledger = ledger
        self.clock = clock
        self.keys = Keys(cfg.ns)
        self.inbox: queue.Queue[Alive | Sample | Query | RoadAnswer] = queue.Queue()
        self.started_wall = time.monotonic()
        self.reconciled = False
        self._hello_wall = 0.0
        self._overdue_wall = 0.0
        self._map_heard = not cfg.world  # the world's map message heard since this process started
        # this coordinator's id in its Hello, plan requests and assignments (agents follow the one that said
        # Hello last and ignore the others: README, "Run across hosts (secured)"); the session id makes it unique
        self.coord_id = f"coordinator-{os.getpid()}" + (f"-{session.zid()}" if session is not None else "")
        self._decl: list[Any] = []
        # input taken before the world clock arrived (stamped then), the newest HELD_MAX
        self._held: deque[Alive | Sample | RoadAnswer] = deque(maxlen=HELD_MAX)
        self.held_dropped = 0  # ... and how many older ones were dropped (told as one event at the clock)
        self._bad_rate: dict[str, _BadWindow] = {}  # key (or robot) -> its bad_message window
        self._registered_wall: dict[str, float] = {}  # when each robot's last Register arrived (wall)
        # Reports of robots not registered yet (an agent's journal replay may overtake its Register and its
        # liveliness token): kept, in order, until it registers; after UNREGISTERED_WAIT they are bad.
        self._early: dict[str, list[tuple[float, Sample]]] = {}
        self._early_dropped: dict[str, int] = {}  # reports beyond EARLY_REPORTS (counted, not kept)
        self.row_seq = SeqGaps()  # rows lost on the bus, per agent (CostRows.seq)
        self._warm_q: queue.SimpleQueue[tuple[OccupancyMap, float] | None] = queue.SimpleQueue()
        self._warmed: set[tuple[int, int, float]] = set()
        self._warmer = threading.Thread(target=self._warm, name="warm-fields", daemon=True)
        self._warmer.start()

    # callbacks (Zenoh threads): enqueue only
    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            rid = robot_from_key(str(sample.key_expr))
        except ValueError:
            return
        self.inbox.put(Alive(rid, sample.kind == zenoh.SampleKind.PUT))

    def _sub(self, topic: Topic) -> Callable[[zenoh.Sample], None]:
        return lambda sample: self.inbox.put(Sample(topic, str(sample.key_expr), sample.payload.to_bytes()))

    def _clock(self, sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), ClockMsg)
        except WireError as e:  # not used; a bad message for the loop (the next good sample will do)
            self.inbox.put(Sample(Topic.BAD, str(sample.key_expr), str(e).encode()))
            return
        if isinstance(self.clock, WorldClock):  # subscribed only with a world
            self.clock.update(m.t, m.speed)

    def declare(self) -> None:
        k, s = self.keys, self.s
        self.pub_request = declare_publisher(s, k.plan_request, Role.PLAN)
        self.pub_assign = declare_publisher(s, k.assignment, Role.PLAN)
        self.pub_events = declare_publisher(s, k.events, Role.EVENT)
        self.pub_hold = declare_publisher(s, k.world_hold, Role.PLAN)
        self._decl += [
            s.liveliness().declare_subscriber(k.alive_all, self._on_alive, history=True),
            s.declare_subscriber(k.agent_register_all, self._sub(Topic.REGISTER)),
            s.declare_subscriber(k.agent_report_all, self._sub(Topic.REPORT)),
            s.declare_subscriber(k.plan_rows_all, self._sub(Topic.ROWS)),
            s.declare_queryable(k.tasks, lambda q: self.inbox.put(Query(Topic.SUBMIT, q))),
            s.declare_queryable(k.status, lambda q: self.inbox.put(Query(Topic.STATUS, q))),
            s.declare_queryable(k.control, lambda q: self.inbox.put(Query(Topic.CONTROL, q))),
        ]
        if self.cfg.world:
            self._decl += [s.declare_subscriber(k.world_clock, self._clock),
                           s.declare_subscriber(k.world_map, self._sub(Topic.MAP))]
        # Last, once every subscriber exists: agents replay their journals when this token appears.
        self.token = s.liveliness().declare_token(k.coordinator_alive)
        self._decl.append(self.token)

    # distance fields, warmed off the loop
    def want_fields(self) -> None:
        """Warm, on a background thread, the distance fields the verifier (and rows computed locally)
        will read: every station, per registered footprint and map version. Without it the first rounds
        after start-up (and after each road closure) built the map's graph and computed station fields
        inside the loop: 1.1 s of the loop's time with 20 agents on the bundled map (py-spy on the
        coordinator during tests/bench/bench_fleet.py), while every submission and report waited."""
        omap = self.st.map
        if omap is None:
            return
        for rec in self.st.robots.values():
            if rec.spec is None:
                continue
            key = (id(omap), omap.version, round(float(rec.spec.radius), 6))
            if key not in self._warmed:
                self._warmed.add(key)
                self._warm_q.put((omap, float(rec.spec.radius)))

    def _warm(self) -> None:
        while True:
            item = self._warm_q.get()
            if item is None:
                return
            omap, radius = item
            t0 = time.perf_counter()
            try:
                n = warm_fields(oracle_for(omap, radius), omap)
            except Exception:  # a warm-up is an optimisation: the rounds compute what they need anyway
                log.exception("warming distance fields for radius %.2f failed", radius)
                continue
            log.info("warmed %d distance field(s) for radius %.2f on map version %s in %.2f s", n, radius,
                     omap.version, time.perf_counter() - t0)

    # the loop
    def now(self) -> float:
        return float(self.clock.now())

    def hello(self) -> None:
        self._hello_wall = time.monotonic()
        self.pub_request.put(encode(Hello(self.coord_id, self.now())))

    def loop(self, stop: StopFlag) -> None:
        while not stop.is_set():
            wait = 0.05
            rnd = self.st.round
            if rnd is not None:
                wait = max(0.0, min(wait, rnd.deadline_wall - time.monotonic()))
            try:
                item = self.inbox.get(timeout=wait)
            except queue.Empty:
                item = None
            n = 0
            while item is not None:
                self.handle(item)
                n += 1
                if self.st.round is not None and self.st.round_ready(time.monotonic()):
                    break  # finish the round before taking more input
                try:
                    item = self.inbox.get_nowait() if n < 500 else None
                except queue.Empty:
                    item = None
            self.tick()

    def handle(self, item: Alive | Sample | Query | RoadAnswer) -> None:
        if not isinstance(item, Query) and not self.clock.synced():
            # Without the world's clock every event would be stamped t = 0 (a restarted coordinator's
            # first events were): robots and reports wait until the first clock sample.
            if len(self._held) == HELD_MAX:
                self.held_dropped += 1
            self._held.append(item)
            return
        try:
            if isinstance(item, Alive):
                self.st.on_alive(item.robot, item.alive, self.now())
                if item.alive and self.st.needs_register(item.robot) and time.monotonic() - self._hello_wall > 0.5:
                    self.hello()  # a token without a spec: ask everyone to (re-)register
            elif isinstance(item, Query):
                {Topic.SUBMIT: self.on_submit, Topic.CONTROL: self.on_control}.get(item.topic, self.on_status)(item)
            elif isinstance(item, RoadAnswer):
                self.on_road_answer(item)
            elif isinstance(item, Sample):
                self.on_sample(item)
        except Exception as e:  # never crash on one bad item, and never leave a query unanswered
            log.exception("error handling %s", type(item).__name__)
            q = item if isinstance(item, Query) else item.query if isinstance(item, RoadAnswer) else None
            if q is not None:
                self.reply(q, error=f"internal error handling the {q.topic.value} query: {type(e).__name__}: {e}")

    def bad(self, what: str, robot: str | None = None, key: str | None = None, count: int = 1) -> None:
        """A bad_message event; `key` is the key it came on (in the event's data and its detail), `count`
        how many messages it stands for (reports of a robot that never registered are one event)."""
        if key is not None and key not in what:
            what = f"on {key}: {what}"
        wall = time.monotonic()
        name = key if key is not None else robot or ""
        w = self._bad_rate.get(name)
        if w is None or wall - w.start >= BAD_WINDOW_S:
            if w is not None:
                self._bad_summary(name, w)
            w = self._bad_rate[name] = _BadWindow(wall, robot, key)
        if w.events >= BAD_EVENTS_PER_WINDOW:  # told in the window's summary
            w.held += count
            w.last = what
            return
        w.events += 1
        self._bad_event(what, robot, key, count)

    def _bad_event(self, what: str, robot: str | None, key: str | None, count: int) -> None:
        log.warning("bad message: %s", what)
        data: dict[str, Any] = {"key": key, "count": count} if key is not None else {}
        self.st.event(self.now(), EventKind.BAD_MESSAGE, robot, detail=what, **data)

    def _bad_summary(self, name: str, w: _BadWindow) -> None:
        if w.held:
            where = f" on {name}" if name else ""
            self._bad_event(f"{w.held} more bad message(s){where} in {BAD_WINDOW_S:g} s (after {w.events} told "
                            f"one by one); the last: {w.last}", w.robot, w.key, w.held)

    def flush_bad(self, wall: float) -> None:
        """Tell the summaries of the windows that have ended, and forget those windows."""
        for name, w in list(self._bad_rate.items()):
            if wall - w.start >= BAD_WINDOW_S:
                self._bad_summary(name, w)
                del self._bad_rate[name]

    def on_sample(self, item: Sample) -> None:
        if item.topic == Topic.WORLD_REPLY:
            log.info("world: %s", item.key)
            return
        if item.topic == Topic.BAD:
            self.bad(item.data.decode("utf-8", "replace"), key=item.key)
            return
        types = {Topic.REGISTER: (Register,), Topic.REPORT: (AgentReport,), Topic.ROWS: (CostRows,)}
        if item.topic == Topic.MAP:
            try:
                m = decode(item.data, MapChange)
            except WireError as e:
                self.bad(f"on {item.key}: {e}", key=item.key)
                return
            if m.version < self.st.map_version:  # an older map (a replay): ignored, and said so
                self.bad(f"stale map version {m.version} (this coordinator has {self.st.map_version})", key=item.key)
                return
            self._map_heard = True
            err = self.st.on_map(m.version, m.closures, self.now())
            if err:
                self.bad(err, key=item.key)
            self.want_fields()
            return
        try:
            msg: Register | AgentReport | CostRows = decode(item.data, *types[item.topic])
            rid = robot_from_key(item.key)
        except (WireError, ValueError) as e:
            self.bad(f"on {item.key}: {e}", key=item.key.removeprefix("early:"))
            return
        if msg.robot != rid:
            self.bad(f"on {item.key}: message names robot {msg.robot!r}", rid, key=item.key.removeprefix("early:"))
            return
        if isinstance(msg, AgentReport) and self.st.needs_register(rid) and not item.key.startswith("early:"):
            # An agent whose Register we have not seen (it started first, we restarted, or its journal
            # replay overtook it): not a bad message yet. Keep the report for when it registers, ask
            # everyone to register; `expire_early` calls it bad if no Register comes.
            if rid not in self._early and len(self._early) >= self.EARLY_ROBOTS:
                self.bad(f"report from unknown robot {rid!r} (it never registered; already waiting for "
                         f"{len(self._early)} unknown robots)", rid, key=item.key)
                return
            early = self._early.setdefault(rid, [])
            if len(early) < self.EARLY_REPORTS:
                early.append((time.monotonic(), item))
            else:  # not kept, but counted when they are called bad
                self._early_dropped[rid] = self._early_dropped.get(rid, 0) + 1
            if time.monotonic() - self._hello_wall > 0.5:
                self.hello()
            return
        if not isinstance(msg, Register) and self.st.needs_register(rid) and self.is_live(rid):
            if time.monotonic() - self._hello_wall > 0.5:
                self.hello()
            log.debug("%s from %s before its register: asked to register", type(msg).__name__, rid)
            return
        if isinstance(msg, Register):
            self._registered_wall[rid] = time.monotonic()
            err = self.st.on_register(msg, self.now())
            self.want_fields()
            self._early_dropped.pop(rid, None)
            for _, kept in self._early.pop(rid, []):  # its reports that came first, in their order
                self.on_sample(Sample(kept.topic, "early:" + kept.key, kept.data))
        elif isinstance(msg, AgentReport):
            err = self.st.on_report(msg, self.now())
        else:
            if gap := self.row_seq.see(rid, msg.seq):
                log.warning("%d rows message(s) from %s lost on the bus (seq %d; %d lost in all)", gap, rid, msg.seq,
                            self.row_seq.lost)
            err = self.st.add_rows(msg, time.monotonic())
        if err:
            self.bad(err, rid, key=item.key.removeprefix("early:"))

    UNREGISTERED_WAIT = 5.0  # wall seconds a report may wait for its robot's Register
    EARLY_ROBOTS = 64  # unregistered robots whose reports are kept; more are bad at once
    EARLY_REPORTS = 256  # reports kept per unregistered robot (more are counted, not kept)

    def expire_early(self, wall: float) -> None:
        """Reports kept for a Register that never came: bad messages now, naming the robot."""
        for rid in [r for r, items in self._early.items() if items and wall - items[0][0] > self.UNREGISTERED_WAIT]:
            items = self._early.pop(rid)
            n = len(items) + self._early_dropped.pop(rid, 0)
            self.bad(f"{n} report(s) from unknown robot {rid!r} (it never registered)", rid,
                     key=items[0][1].key, count=n)

    def is_live(self, rid: str) -> bool:
        r = self.st.robots.get(rid)
        return r is not None and r.live

    def reply(self, q: Query, msg: Any = None, error: str | None = None) -> None:
        try:
            if error is not None:
                q.query.reply_err(error_payload(error))
            else:
                key = {Topic.SUBMIT: self.keys.tasks, Topic.CONTROL: self.keys.control}.get(q.topic, self.keys.status)
                q.query.reply(key, encode(msg))
        except Exception as e:  # the asker may be gone
            log.info("could not reply to a %s query: %s", q.topic.value, e)
        finally:
            try:
                q.query.drop()
            except Exception:
                pass

    def on_submit(self, q: Query) -> None:
        try:
            msg = decode(q.payload(), SubmitTask)
        except WireError as e:
            self.bad(f"submit: {e}", key=self.keys.tasks)
            self.reply(q, error=f"malformed submission: {e}")
            return
        if not self.clock.synced():
            self.reply(q, SubmitReply(False, msg.id or "", "the coordinator has no world clock yet "
                                      f"(nothing published on {self.keys.world_clock})", ReplyCode.NOT_READY))
            return
        rep = self.st.submit(msg, self.now(), time.monotonic(), q)
        if rep is not None:
            log.info("submission %s answered at once: %s %s", rep.task, rep.code or "accepted", rep.reason)
            self.reply(q, rep if self.persist() else self.not_durable(rep))

    # --- an operator's controls ------------------------------------------------------------------------
    def on_control(self, q: Query) -> None:
        try:
            req = decode(q.payload(), ControlRequest)
        except WireError as e:
            self.bad(f"control: {e}", key=self.keys.control)
            self.reply(q, error=f"malformed control request: {e}")
            return
        now = self.now()
        if req.action in (ControlAction.CLOSE_ROAD, ControlAction.OPEN_ROAD):
            self.road(q, req, now)
            return
        if not req.target:
            self.done(q, ControlResult(False, req.action, "", f"{req.action.value} needs a target (a "
                                       f"{'task' if req.action == ControlAction.CANCEL else 'robot'} id)",
                                       ControlCode.INVALID, now))
            return
        act = {ControlAction.CANCEL: self.st.cancel, ControlAction.DECOMMISSION: self.st.decommission,
               ControlAction.RECOMMISSION: self.st.recommission, ControlAction.CLEAR: self.st.clear}[req.action]
        res = act(req.target, now)
        if res.ok and req.action == ControlAction.CLEAR and self.cfg.world:
            self.ask_world(RemoveRobot(req.target), f"remove {req.target}")
        if res.ok and req.action in (ControlAction.DECOMMISSION, ControlAction.RECOMMISSION):
            out = sorted(r.id for r in self.st.robots.values() if r.decommissioned)
            self.ledger.set_meta("decommissioned", json.dumps(out))
        self.done(q, res)

    def done(self, q: Query, res: ControlResult) -> None:
        """Record a control request's outcome in the ledger, log it and answer it."""
        try:
            self.ledger.record_control(res.action.value, res.target, res.ok, res.code.value, res.reason, res.t)
        except Exception:
            log.exception("could not record control %s %s in the ledger", res.action.value, res.target)
        (log.info if res.ok else log.warning)("control %s %s: %s%s", res.action.value, res.target,
                                              "done: " if res.ok else f"refused ({res.code.value}): ", res.reason)
        self.reply(q, res)
        self.flush()

    def road(self, q: Query, req: ControlRequest, now: float) -> None:
        """Close or open a road: the world does it (and publishes the map change); answered when it replies."""
        a = req.action
        if not self.cfg.world:
            self.done(q, ControlResult(False, a, req.target, "no world runs (--no-world): roads are the world's",
                                       ControlCode.WORLD, now))
            return
        msg: CloseRoad | OpenRoad
        if a == ControlAction.OPEN_ROAD:
            if not req.target:
                self.done(q, ControlResult(False, a, "", "open_road needs a target: the road id", ControlCode.INVALID,
                                           now))
                return
            msg = OpenRoad(req.target)
        else:
            r = req.rect
            bad = len(r) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in r)
            if bad or not (r[0] < r[2] and r[1] < r[3]):
                self.done(q, ControlResult(False, a, req.target, f"rect must be [x0, y0, x1, y1] with x0 < x1 and "
                                           f"y0 < y1, got {r}", ControlCode.INVALID, now))
                return
            msg = CloseRoad(float(r[0]), float(r[1]), float(r[2]), float(r[3]), req.target)

        def on_reply(rep: zenoh.Reply) -> None:  # zenoh thread: decode and enqueue
            try:
                if rep.ok is not None:
                    self.inbox.put(RoadAnswer(q, req, decode(rep.ok.payload.to_bytes(), ControlReply)))
                elif rep.err is not None:
                    self.inbox.put(RoadAnswer(q, req, None, rep.err.payload.to_bytes().decode("utf-8", "replace")))
            except WireError as e:
                self.inbox.put(RoadAnswer(q, req, None, f"bad reply from the world: {e}"))

        try:
            self.s.get(self.keys.world_control, handler=on_reply, payload=encode(msg), timeout=2.0)
        except Exception as e:
            self.done(q, ControlResult(False, a, req.target, f"could not ask the world: {e}", ControlCode.WORLD, now))

    def on_road_answer(self, ans: RoadAnswer) -> None:
        now, a, req = self.now(), ans.req.action, ans.req
        w = ans.reply
        if w is None or not w.ok:
            why = (w.reason if w is not None else ans.error) or "no answer"
            code = ControlCode.NOT_FOUND if w is not None and "no closure" in why else ControlCode.WORLD
            self.st.event(now, EventKind.CONTROL_REFUSED, detail=f"{a.value} {req.target}: {why}", action=a.value,
                          target=req.target, code=code.value)
            self.done(ans.query, ControlResult(False, a, req.target, f"the world refused: {why}", code, now))
            return
        rid = w.closure or req.target
        if a == ControlAction.CLOSE_ROAD:
            self.st.event(now, EventKind.ROAD_CLOSED, detail=f"road {rid} closed: {req.rect}", road=rid,
                          rect=list(req.rect), map_version=w.map_version)
            text = f"road {rid} closed"
        else:
            self.st.event(now, EventKind.ROAD_OPENED, detail=f"road {rid} opened", road=rid,
                          map_version=w.map_version)
            text = f"road {rid} opened"
        self.done(ans.query, ControlResult(True, a, rid, text, ControlCode.NONE, now,
                                           {"road": rid, "map_version": w.map_version}))

    def ask_world(self, msg: RemoveRobot, what: str) -> None:
        """A request to the world whose answer is only logged (like tell_world)."""
        def on_reply(r: zenoh.Reply) -> None:
            self.inbox.put(Sample(Topic.WORLD_REPLY, f"{what}: {'ok' if r.ok is not None else 'error reply'}", b""))

        try:
            self.s.get(self.keys.world_control, handler=on_reply, payload=encode(msg), timeout=2.0)
        except Exception as e:
            log.info("could not ask the world to %s: %s", what, e)

    def on_status(self, q: Query) -> None:
        data = q.payload()
        if data:
            try:
                decode(data, StatusQuery)
            except WireError as e:
                self.bad(f"status: {e}", key=self.keys.status)
                self.reply(q, error=f"malformed status query: {e}")
                return
        st = self.st.status(self.now())
        st.last_plan.clock = ClockStatus("world" if self.cfg.world else "wall", self.clock.synced(), self.clock.speed)
        st.last_plan.ledger = self.ledger.path
        self.reply(q, st)

    def tick(self) -> None:
        st, wall = self.st, time.monotonic()
        if self._held and self.clock.synced():
            held, self._held = list(self._held), deque(maxlen=HELD_MAX)
            if self.held_dropped:
                log.warning("%d input(s) dropped while waiting for the world clock (%d kept)", self.held_dropped,
                            len(held))
                self.st.event(self.now(), EventKind.BAD_MESSAGE, detail=f"{self.held_dropped} message(s) dropped "
                              f"while waiting for the world clock (the newest {HELD_MAX} were kept)",
                              count=self.held_dropped)
                self.held_dropped = 0
            for item in held:
                self.handle(item)
        self.flush_bad(wall)
        st.poll_refresh()
        if st.round is not None and st.round_ready(wall):
            t0 = time.perf_counter()
            res = st.finish_round(self.now(), wall)
            self.publish(res, t0)
            self.hold_world(False)
        for token, rep in st.expire_pending(wall):
            self.reply(token, rep)
        self.expire_early(wall)
        if not self.reconciled and wall - self.started_wall > self.cfg.grace:
            self.reconciled = True
            st.reconcile_absent(self.now())
        # Reconcile before planning: no round and no overdue verdict until every robot the ledger names
        # has replayed its journal, or the grace period is over (then the absent ones failed above).
        settled = self.reconciled or st.settled()
        if settled and not self.reconciled:
            # A robot that registered just now reports its state (and journal) right after: wait for it a
            # moment, so the first plan neither ignores it nor plans what it may already have done.
            settled = not any(not r.heard and r.live and wall - self._registered_wall.get(rid, -1e9) < 2.0
                              for rid, r in st.robots.items())
        if self.clock.synced() and settled and wall - self._overdue_wall >= 0.2:
            self._overdue_wall = wall
            st.check_overdue(self.now())
            st.check_unreachable(self.now())
        # A (re)started coordinator plans on the world's current map (repeated every second by the world), not
        # on the one it loaded: after a failed body or a closed road every agent's rows are for the new version.
        map_ok = self._map_heard or wall - self.started_wall > self.cfg.grace
        if st.wants_round() and self.clock.synced() and settled and map_ok:
            rnd = st.begin_round(self.now(), wall, self.clock.speed)
            if rnd is not None:
                self.hold_world(True)
                rnd.request.coordinator = self.coord_id
                self.pub_request.put(encode(rnd.request))
                log.info("plan %d requested: %d open task(s), %d candidate robot(s), t_ref %.2f (now %.2f)",
                         rnd.plan_id, len(rnd.tasks), len(rnd.robots), rnd.request.t_ref, self.now())
        self.flush()

    def publish(self, res: RoundResult, t0: float) -> None:
        if res.assignment is not None:
            res.assignment.coordinator = self.coord_id
            self.pub_assign.put(encode(res.assignment))
            self.ledger.set_meta("last_plan_id", res.plan_id)
            a = res.assignment
            log.info("plan %d published: first %s, next %s, rest %s, missing %s (rows %.1f ms, solve %.1f ms, "
                     "local rows %d)", res.plan_id, a.first, a.next, a.rest, a.missing or "none", res.rows_ms,
                     res.solve_ms, res.local_rows)
        elif res.error:
            log.warning("%s", res.error)
        durable = self.persist()  # every decided submission is in the ledger before anyone hears of it
        for token, rep in res.replies:
            if not durable:
                rep = self.not_durable(rep)
            log.info("submission %s %s%s", rep.task, "accepted for " + str(rep.robot) if rep.accepted else
                     "rejected: ", "" if rep.accepted else rep.reason)
            self.reply(token, rep)
        self.st.last_plan["finish_ms"] = round((time.perf_counter() - t0) * 1e3, 3)

    def hold_world(self, on: bool) -> None:
        """A lockstep world starts no step while a plan is in flight (a free-running world ignores this)."""
        if self.cfg.world:
            until = self.now() if on else float("inf")
            lease = 2.0 * self.cfg.row_deadline + 10.0  # outlives a slow solve; lapses if we die mid-round
            self.pub_hold.put(encode(WorldHold("coordinator", until, lease)))

    def persist(self) -> bool:
        """Write the changed records to the ledger (fsync'd); False if that failed (they stay dirty)."""
        recs = self.st.drain_dirty()
        if recs:
            try:
                self.ledger.save(recs)
            except Exception:
                log.exception("ledger write failed (%d record(s)); they stay in memory", len(recs))
                self.st._dirty.update(r.task.id for r in recs)
                return False
        return True

    @staticmethod
    def not_durable(rep: SubmitReply) -> SubmitReply:
        """The answer when the decision could not be written: never 'accepted' for what is not on disk."""
        if not rep.accepted:
            return rep
        return SubmitReply(False, rep.task, "the coordinator could not write its ledger; the task is not "
                           "durably accepted: retry", ReplyCode.BUSY)

    def flush(self) -> None:
        self.persist()
        for ev in self.st.drain_events():
            (log.warning if ev.kind in WARN_EVENTS else log.info)(
                "event %s robot=%s task=%s %s", ev.kind, ev.robot, ev.task, ev.detail)
            try:
                self.pub_events.put(encode(ev))
            except Exception:
                log.exception("could not publish event %s", ev.kind)
            if ev.kind == EventKind.ROBOT_FAILED and self.cfg.world and ev.robot:
                self.tell_world(ev.robot)

    def tell_world(self, rid: str) -> None:
        """Ask the world to keep the failed robot's body as an obstacle; no world, no answer: fine."""
        def on_reply(r: zenoh.Reply) -> None:
            try:
                if r.ok is not None:
                    m = decode(r.ok.payload.to_bytes(), ControlReply)
                    text = f"fail {rid}: ok" if m.ok else f"fail {rid} refused: {m.reason}"
                else:
                    text = f"fail {rid}: error reply"
            except WireError as e:
                text = f"fail {rid}: bad reply ({e})"
            self.inbox.put(Sample(Topic.WORLD_REPLY, text, b""))

        try:
            self.s.get(self.keys.world_control, handler=on_reply, payload=encode(FailRobot(rid)), timeout=2.0)
        except Exception as e:
            log.info("could not tell the world that %s failed: %s", rid, e)

    def shutdown(self) -> None:
        """Answer whatever still waits, persist, undeclare."""
        self._warm_q.put(None)
        for p in self.st.pending:
            self.reply(p.token, SubmitReply(False, p.task.id, "the coordinator is shutting down", ReplyCode.SHUTDOWN))
        if self.st.round is not None:
            for p in self.st.round.pending:
                self.reply(p.token, SubmitReply(False, p.task.id, "the coordinator is shutting down",
                                                ReplyCode.SHUTDOWN))
        while True:
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, Query):
                self.reply(item, error="the coordinator is shutting down")
        self.flush()
        for d in self._decl:
            try:
                d.undeclare()
            except Exception:
                pass


def run(cfg: Config) -> int:
    """Run the coordinator until SIGTERM/SIGINT: 0 after a clean stop, 1 when the router cannot be reached,
    2 for a bad map or ledger."""
    logging.basicConfig(stream=sys.stderr, level=getattr(logging, cfg.log_level.upper(), logging.INFO),
                        format="coordinator %(levelname)s %(message)s")
    stop = StopFlag()
    map_path = Path(cfg.map) if cfg.map else default_map_path()
    try:
        omap = OccupancyMap.load(map_path)
    except ValidationError as e:
        print(f"jitfleet coordinator: {e}", file=sys.stderr)
        return 2
    try:
        ledger = Ledger(cfg.ledger)
        recs = ledger.load_tasks()
    except (LedgerError, ValueError) as e:
        print(f"jitfleet coordinator: {e}", file=sys.stderr)
        return 2
    # Plan ids only grow, across restarts too (agents ignore older ones): above the ledger's and the clock's.
    first_id = max(int(ledger.get_meta("last_plan_id", "0") or 0) + 1, int(time.time() * 1000))
    state = CoordinatorState(omap, method=cfg.method, speed_factor=cfg.speed_factor, row_deadline=cfg.row_deadline,
                             tolerance=cfg.tolerance, first_plan_id=first_id, submit_timeout=cfg.submit_timeout,
                             overdue_grace=cfg.overdue_grace, horizon=cfg.horizon, require_heard=True)
    state.restore(recs)
    try:
        for rid in json.loads(ledger.get_meta("decommissioned", "[]") or "[]"):
            state.registry.ensure(str(rid)).decommissioned = True
    except ValueError:
        log.warning("the ledger's list of decommissioned robots is unreadable; none restored")
    clock = WorldClock() if cfg.world else WallClock(start=time.time())
    # started before the Zenoh session opens, with subprocess (docs: never fork after zenoh.open)
    solver = BackgroundSolver() if cfg.refresh == "background" else None
    state.rounds.refresher = solver

    def serve(node: Node) -> int:
        svc = Service(cfg, node.session, state, ledger, clock)
        svc.declare()
        svc.hello()
        # What exists now lives as long as the process: out of the collector, so that a full collection
        # in a planning round is not a pause of tens of ms (measured 40-80 ms on this machine, loaded).
        gc.collect()
        gc.freeze()
        node.ready(connect=cfg.connect, ns=cfg.ns, pid=os.getpid(), ledger=ledger.path, reloaded=len(recs),
                   clock="world" if cfg.world else "wall")
        svc.loop(node.stop)
        svc.shutdown()
        return 0

    try:
        return run_node("coordinator", BusConfig(cfg.connect, cfg.ns, auth=cfg.auth), serve, stop=stop)
    finally:
        if solver is not None:
            solver.close()
        ledger.close()


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
