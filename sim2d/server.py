"""The world as a Zenoh process: `python -m sim2d.server --connect tcp/127.0.0.1:7447 --ns demo --speed 10`.

A client of the fleet's router. Zenoh callbacks only decode and enqueue (velocity commands) or enqueue
the query itself (status, control); the loop below owns the World, applies what is queued, steps at the
configured time scale and publishes poses and the clock at `--rate` Hz of simulated time, plus contact
and map-change events as they happen. Prints one readiness line (`READY sim2d ns=... `) once every
declaration is live; SIGTERM or SIGINT stops the loop and the session is closed in `finally`.
Messages: shared/msgs_world.py; keys: shared/keys.py (Keys.world_*).

Lockstep (`--lockstep`, the default with `--speed max`): instead of a time scale, the world waits after
every poses message until each participating agent has answered it (sim2d/lockstep.py: Barrier), or
`--lockstep-timeout` wall seconds; a silent agent is stepped with a zero command and counted; an agent
whose liveliness token goes (keys.alive_all), that is failed or removed is no longer waited for. A
WorldHold (keys.world_hold) stops the world at a world time while it is in force (the coordinator holds
it while a plan is in flight, a scenario at its next submission); `--paused` starts it held until someone
releases the holder "start". While held, the last poses and clock are re-published every 0.5 wall s so
that late subscribers synchronise.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from shared.bus.node import Bad, Node, StopFlag, run_node
from shared.bus.options import add_auth_argument, positive
from shared.bus.qos import Role, declare_publisher
from shared.bus.session import DEFAULT_ENDPOINT, BusConfig
from shared.errors import ValidationError, WireError
from shared.keys import DEFAULT_NS, Keys, robot_from_key
from shared.maps import OccupancyMap, Rect, default_map_path
from shared.msgs_world import (
    CONTROL_TYPES,
    CloseRoad,
    ContactEvent,
    ControlReply,
    FailRobot,
    MapChange,
    OpenRoad,
    RemoveRobot,
    RobotState,
    SpawnRobot,
    StatusRequest,
    VelocityCmd,
    WorldClock,
    WorldHold,
    WorldPoses,
    WorldStatus,
)
from shared.wire import ErrorReply, decode, encode
from sim2d.errors import WorldError
from sim2d.lockstep import Barrier, Holds
from sim2d.world import RobotSpec, World

log = logging.getLogger("jitfleet.sim2d")


@dataclass
class ClosureSpec:
    rect: Rect
    t_close: float
    t_open: float


@dataclass
class Config:
    connect: str = DEFAULT_ENDPOINT
    ns: str = DEFAULT_NS
    map_path: Path = field(default_factory=default_map_path)
    speed: float = 1.0  # 0.0 = as fast as possible
    rate: float = 20.0  # poses and clock per simulated second
    record: Path | None = None
    record_rate: float = 10.0
    closures: list[ClosureSpec] = field(default_factory=list)
    dt: float = 0.05
    substeps: int = 4
    cmd_timeout: float = 1.0  # wall seconds without a command -> the robot is told to stop
    lockstep: bool | None = None  # None: on exactly when speed is max; with a finite speed also paced to it
    lockstep_timeout: float = 2.0  # wall seconds the world waits for one agent's answer to one step
    paused: bool = False  # lockstep: start held by "start" until a WorldHold("start", inf) releases it
    auth: str | None = None  # client auth file of a secured fleet (--auth / $JITFLEET_AUTH)
    t0: float = 0.0  # world time at start (--t0)

    @property
    def is_lockstep(self) -> bool:
        return self.speed == 0 if self.lockstep is None else self.lockstep


def _speed(text: str) -> float:
    """A world speed factor > 0, or 'max' (0.0: as fast as the CPU allows)."""
    return 0.0 if text.strip().lower() == "max" else positive("--speed (a factor, or 'max')")(text)


def _closure(text: str) -> ClosureSpec:
    parts = text.split(",")
    if len(parts) != 6:
        raise argparse.ArgumentTypeError(
            f"--closure is x0,y0,x1,y1,t_close,t_open (t_open may be 'inf'), got {text!r}")
    try:
        x0, y0, x1, y1, tc, to = (float(p) for p in parts)
        rect = Rect(x0, y0, x1, y1)
    except (ValueError, ValidationError) as e:
        raise argparse.ArgumentTypeError(f"--closure {text!r}: {e}") from None
    if not (math.isfinite(tc) and tc >= 0 and to > tc):
        raise argparse.ArgumentTypeError(f"--closure {text!r}: needs 0 <= t_close < t_open")
    return ClosureSpec(rect, tc, to)


def _t0(text: str) -> float:
    """A start time in world seconds >= 0, or 'now' (the wall's Unix time)."""
    if text.strip().lower() == "now":
        return time.time()
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--t0 takes seconds >= 0 or 'now', got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"--t0 takes seconds >= 0 or 'now', got {text!r}")
    return v


def parse_args(argv) -> Config:
    ap = argparse.ArgumentParser(prog="jitfleet world",
                                 description="The jitfleet 2-D warehouse world (Pymunk) over Zenoh.")
    ap.add_argument("--connect", default=DEFAULT_ENDPOINT, help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    ap.add_argument("--ns", default=DEFAULT_NS, help="fleet namespace: keys live under jitfleet/<ns>/")
    add_auth_argument(ap)
    ap.add_argument("--map", dest="map_path", type=Path, default=default_map_path(),
                    help="map.yaml (ROS map_server format)")
    ap.add_argument("--speed", type=_speed, default=1.0, help="simulated seconds per wall second, or 'max'")
    ap.add_argument("--rate", type=positive("--rate"), default=20.0, help="poses/clock per simulated second")
    ap.add_argument("--record", type=Path, default=None, help="write poses as JSON lines to this file")
    ap.add_argument("--record-rate", type=positive("--record-rate"), default=10.0, help="samples per simulated second")
    ap.add_argument("--closure", type=_closure, action="append", default=[], metavar="x0,y0,x1,y1,t_close,t_open",
                    help="close a rectangle from t_close to t_open (simulated s); repeatable")
    ap.add_argument("--dt", type=positive("--dt"), default=0.05, help="control period in simulated s")
    ap.add_argument("--substeps", type=int, default=4, help="physics sub-steps per control period")
    ap.add_argument("--cmd-timeout", type=positive("--cmd-timeout"), default=1.0,
                    help="wall seconds without a command before a robot is stopped (not in lockstep)")
    ap.add_argument("--lockstep", dest="lockstep", action="store_true", default=None,
                    help="advance only when every agent has answered the last poses (default with --speed max; "
                         "with a finite --speed, also no faster than it)")
    ap.add_argument("--no-lockstep", dest="lockstep", action="store_false",
                    help="--speed max runs free, without waiting for agents")
    ap.add_argument("--lockstep-timeout", type=positive("--lockstep-timeout"), default=2.0,
                    help="lockstep: wall seconds to wait for one agent's answer before stepping without it")
    ap.add_argument("--paused", action="store_true",
                    help="lockstep: start held (holder 'start') until a WorldHold releases it")
    ap.add_argument("--t0", type=_t0, default=0.0, metavar="SECONDS|now",
                    help="world time at start (default 0); 'now': the wall's Unix time, so that with --speed 1 "
                         "the fleet's clock is the wall's, as on a real site")
    a = ap.parse_args(argv)
    if a.substeps < 1:
        ap.error("--substeps must be >= 1")
    cfg = Config(a.connect, a.ns, a.map_path, a.speed, a.rate, a.record, a.record_rate, a.closure,
                 a.dt, a.substeps, a.cmd_timeout, a.lockstep, a.lockstep_timeout, a.paused, a.auth, a.t0)
    if cfg.paused and not cfg.is_lockstep:
        ap.error("--paused needs lockstep (--speed max or --lockstep)")
    return cfg


def robot_states(world: World) -> list[RobotState]:
    out = []
    for rid, r in world.robots.items():
        p, v = r.body.position, r.body.velocity
        out.append(RobotState(rid, p.x, p.y, v.x, v.y, r.spec.radius, r.failed))
    return out


class Service:
    """Everything the loop does with one World, transport-agnostic: apply a request, build replies."""

    def __init__(self, world: World, speed: float, barrier: Barrier | None = None) -> None:
        self.world = world
        self.speed = speed
        self.measured = 0.0
        self.last_cmd: dict[str, float] = {}
        self.barrier = barrier  # lockstep, or None
        self.holds = Holds()
        self.seq = 0
        self.held: list[str] = []
        self.refused_cmds: dict[str, int] = {}  # key's robot -> commands naming another robot
        self.bad: dict[str, int] = {}  # key -> messages on it that could not be used (WorldStatus.bad_messages)

    def count_bad(self, key: str, why: str) -> None:
        """A message on `key` the world could not use: counted per key, logged at the first and every 100th."""
        n = self.bad[key] = self.bad.get(key, 0) + 1
        if n % 100 == 1:
            log.warning("ignored a bad message on %s: %s (%d on that key so far)", key, why, n)

    def status(self) -> WorldStatus:
        w, b = self.world, self.barrier
        st = WorldStatus(w.time, self.speed, robot_states(w), w.counts["robot-robot"], w.counts["robot-wall"],
                         w.counts["robot-failed"], w.map_version, [r.to_list() for r in w.closures],
                         self.measured, lockstep=b is not None, seq=self.seq, closure_ids=list(w.closure_ids()),
                         refused_cmds=dict(self.refused_cmds), bad_messages=dict(self.bad))
        if b is not None:
            st.waited, st.stale, st.missed, st.dropped = b.waited(), b.stale(), dict(b.missed), dict(b.dropped)
            st.held_by, st.lockstep_wait_s = list(self.held), round(b.timed_out_s, 3)
        return st

    def control(self, msg) -> ControlReply:
        w = self.world
        try:
            if isinstance(msg, SpawnRobot):
                w.add_robot(RobotSpec(msg.id, msg.radius, msg.max_speed, msg.max_accel, msg.mass), (msg.x, msg.y))
                self.last_cmd[msg.id] = time.monotonic()
                if self.barrier is not None:
                    self.barrier.admit(msg.id)
            elif isinstance(msg, FailRobot):
                w.fail_robot(msg.id)
                if self.barrier is not None:
                    self.barrier.drop(msg.id, "failed")
            elif isinstance(msg, RemoveRobot):
                w.remove_robot(msg.id)
                self.last_cmd.pop(msg.id, None)
                if self.barrier is not None:
                    self.barrier.drop(msg.id, "removed")
            elif isinstance(msg, CloseRoad):
                cid = w.close_road(Rect(msg.x0, msg.y0, msg.x1, msg.y1), msg.id)
                return ControlReply(True, "", w.time, cid, w.map_version)
            elif isinstance(msg, OpenRoad):
                w.open_road(msg.id)
            else:
                return ControlReply(False, f"unsupported request {type(msg).__name__}", w.time)
        except (WorldError, ValueError, ValidationError) as e:
            return ControlReply(False, str(e), w.time, map_version=w.map_version)
        except Exception as e:  # the physics refused it (a request no check above foresaw): refused, not a crash
            log.exception("control request %s failed", type(msg).__name__)
            return ControlReply(False, f"the world could not do it: {type(e).__name__}: {e}", w.time,
                                map_version=w.map_version)
        return ControlReply(True, "", w.time, map_version=w.map_version)

    def command(self, rid: str, msg: VelocityCmd, key: str = "") -> None:
        """`msg` arrived on robot `rid`'s command key. A command naming another robot is refused (counted,
        logged at the first and every 100th): the router's access control lets only `rid` publish on its key,
        so a mismatch is a bug or a forgery by `rid` itself, never a reason to drive anyone."""
        if msg.robot != rid:
            n = self.refused_cmds[rid] = self.refused_cmds.get(rid, 0) + 1
            self.count_bad(key or rid, f"a velocity command naming robot {msg.robot!r}")
            if n % 100 == 1:
                log.warning("refused a velocity command on %s's key naming robot %r (%d refused so far)",
                            rid, msg.robot, n)
            return
        r = self.world.robots.get(rid)
        if r is None:
            self.count_bad(key or rid, f"a velocity command for {rid}, which has no body")
        else:
            if not r.failed:
                self.world.set_velocity(rid, msg.vx, msg.vy)
            self.last_cmd[rid] = time.monotonic()
            if self.barrier is not None and not r.failed:
                self.barrier.answer(rid, msg.step)

    def alive(self, rid: str, alive: bool) -> None:
        """A liveliness token appeared or went (lockstep: a dead agent is no longer waited for)."""
        if self.barrier is None:
            return
        if alive:
            self.barrier.admit(rid)
        else:
            self.barrier.drop(rid, "liveliness token gone")

    def hold(self, msg: WorldHold, now: float) -> None:
        self.holds.set(msg.holder, msg.until, msg.lease, now)

    def stop_late(self, late: list[str]) -> None:
        """Lockstep: robots that did not answer in time are stepped with a zero command."""
        for rid in late:
            r = self.world.robots.get(rid)
            if r is not None and not r.failed:
                self.world.set_velocity(rid, 0.0, 0.0)

    def stop_silent(self, timeout: float) -> None:
        now = time.monotonic()
        for rid, t in list(self.last_cmd.items()):
            if now - t > timeout and rid in self.world.robots:
                self.world.set_velocity(rid, 0.0, 0.0)
                self.last_cmd[rid] = math.inf  # until the next command


def run(cfg: Config, stop: StopFlag | None = None) -> int:
    """Run the world until SIGTERM/SIGINT (or `stop`): 0 after a clean stop, 1 when the router cannot be
    reached, 2 for a bad map."""
    try:
        omap = OccupancyMap.load(cfg.map_path)
    except ValidationError as e:
        log.error("%s", e)
        return 2
    return run_node("sim2d", BusConfig(cfg.connect, cfg.ns, auth=cfg.auth), lambda node: _serve(cfg, omap, node),
                    stop=stop, prog="sim2d")


def _serve(cfg: Config, omap: OccupancyMap, node: Node) -> int:
    stop, session = node.stop, node.session
    world = World(omap, dt=cfg.dt, substeps=cfg.substeps)
    if cfg.t0:
        world.start_at(cfg.t0)
    for c in cfg.closures:
        world.schedule_closure(c.rect, c.t_close, c.t_open)
    world.drain_map_events()
    lockstep = cfg.is_lockstep
    service = Service(world, cfg.speed, Barrier(cfg.lockstep_timeout) if lockstep else None)
    if lockstep and cfg.paused:
        service.holds.set("start", -math.inf, math.inf, time.monotonic())
    keys = Keys(cfg.ns)
    inbox: queue.Queue[tuple[Any, ...]] = queue.Queue()

    def put(item: Any) -> None:  # zenoh threads: enqueue only
        inbox.put(("bad", item.key, item.reason) if isinstance(item, Bad) else item)

    def on_alive(sample: zenoh.Sample) -> None:
        try:
            inbox.put(("alive", robot_from_key(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT))
        except ValueError:
            pass

    record_fp = None
    try:
        if cfg.record is not None:
            # a world started at a later time (restarted by `jitfleet up --supervise-world`) continues its record
            record_fp = open(cfg.record, "a" if cfg.t0 and cfg.record.exists() else "w", buffering=1 << 16)
            world.record_to(record_fp, cfg.record_rate)
        pub_poses = declare_publisher(session, keys.world_poses, Role.STATE)
        pub_clock = declare_publisher(session, keys.world_clock, Role.STATE)
        pub_contacts = declare_publisher(session, keys.world_contacts, Role.EVENT)
        pub_map = declare_publisher(session, keys.world_map, Role.PLAN)  # closures: never dropped
        node.keep(pub_poses, pub_clock, pub_contacts, pub_map)
        node.subscribe(keys.world_cmd_all, put, VelocityCmd,
                       wrap=lambda key, m: ("cmd", robot_from_key(key), m, key))
        node.keep(session.declare_queryable(keys.world_status, lambda q: inbox.put(("status", q))),
                  session.declare_queryable(keys.world_control, lambda q: inbox.put(("control", q))),
                  session.declare_queryable(keys.world_body_all, lambda q: inbox.put(("body", q))))
        if lockstep:
            node.subscribe(keys.world_hold, put, WorldHold, wrap=lambda key, m: ("hold", m))
            node.keep(session.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True))
        node.ready(ns=cfg.ns, map=omap.name, speed=("max" if cfg.speed == 0 else f"{cfg.speed:g}"),
                   dt=f"{cfg.dt:g}", rate=f"{cfg.rate:g}", lockstep=int(lockstep))

        def publish_state() -> None:
            pub_poses.put(encode(WorldPoses(world.time, robot_states(world), service.seq, lockstep)))
            speed = 0.0 if lockstep else (service.measured or cfg.speed)
            pub_clock.put(encode(WorldClock(world.time, speed, cfg.speed)))

        map_said = [time.monotonic()]  # wall time the current map was last published

        def publish_events() -> None:
            for c in world.drain_contacts():
                pub_contacts.put(encode(ContactEvent(c.t, c.kind, c.a, c.b, c.x, c.y)))
            for ev in world.drain_map_events():
                pub_map.put(encode(MapChange(ev.t, ev.version, [r.to_list() for r in ev.closures], list(ev.ids))))
                map_said[0] = time.monotonic()
            # A change is published once: a coordinator or agent that (re)starts or reconnects after it would
            # plan on the map it started with until the next one. Say the current map every second (receivers
            # ignore a version they hold; a starting coordinator plans once it has heard it).
            if time.monotonic() - map_said[0] >= MAP_REPEAT_S:
                map_said[0] = time.monotonic()
                pub_map.put(encode(MapChange(world.time, world.map_version, [r.to_list() for r in world.closures],
                                             list(world.closure_ids()))))

        def handle(item) -> None:
            try:
                handle_one(item)
            except Exception as e:  # one message must not stop the world; a query still gets its answer
                log.exception("error handling %s", item[0])
                if item[0] in ("status", "control", "body"):
                    try:
                        item[1].reply_err(encode(ErrorReply(f"internal error in the world: {type(e).__name__}: {e}")))
                        item[1].drop()
                    except Exception:  # answered and dropped already, or the asker is gone
                        pass

        def handle_one(item) -> None:
            kind = item[0]
            if kind == "cmd":
                service.command(item[1], item[2], item[3])
            elif kind == "status":
                with item[1] as q:
                    payload = q.payload
                    data = payload.to_bytes() if payload is not None else b""
                    try:
                        if data:
                            decode(data, StatusRequest)
                    except WireError as e:
                        service.count_bad(keys.world_status, str(e))
                        q.reply_err(encode(ErrorReply(f"bad status request: {e}")))
                        return
                    q.reply(keys.world_status, encode(service.status()))
            elif kind == "control":
                with item[1] as q:
                    payload = q.payload
                    try:
                        msg = decode(payload.to_bytes() if payload is not None else b"", *CONTROL_TYPES)
                        reply = service.control(msg)
                    except WireError as e:
                        service.count_bad(keys.world_control, str(e))
                        reply = ControlReply(False, f"bad control request: {e}", world.time)
                    q.reply(keys.world_control, encode(reply))
                    for ev in world.drain_map_events():
                        pub_map.put(encode(MapChange(ev.t, ev.version, [r.to_list() for r in ev.closures],
                                                     list(ev.ids))))
            elif kind == "body":  # a robot's own body: the id in the key must be the id in the request
                with item[1] as q:
                    rid = str(q.key_expr).rsplit("/", 1)[-1]
                    payload = q.payload
                    try:
                        msg = decode(payload.to_bytes() if payload is not None else b"", SpawnRobot, RemoveRobot)
                        assert isinstance(msg, SpawnRobot | RemoveRobot)  # decode gives one of the types asked for
                        reply = (service.control(msg) if msg.id == rid else
                                 ControlReply(False, f"{keys.world_body(rid)} is for {rid}'s body, not {msg.id}'s",
                                              world.time))
                        if msg.id != rid:
                            service.count_bad(keys.world_body(rid), reply.reason)
                    except WireError as e:
                        service.count_bad(keys.world_body(rid), str(e))
                        reply = ControlReply(False, f"bad body request: {e}", world.time)
                    q.reply(keys.world_body(rid), encode(reply))
            elif kind == "hold":
                service.hold(item[1], time.monotonic())
            elif kind == "alive":
                service.alive(item[1], item[2])
            elif kind == "bad":
                service.count_bad(item[1], item[2])

        publish_state()
        if lockstep:
            run_lockstep(cfg, world, service, inbox, handle, publish_state, publish_events, stop)
        else:
            run_scaled(cfg, world, service, inbox, handle, publish_state, publish_events, stop)
    finally:
        if record_fp is not None:
            record_fp.close()
    return 0


def run_scaled(cfg, world, service, inbox, handle, publish_state, publish_events, stop) -> None:
    """At a time scale (or free-running max): step when the next tick is due, whatever the agents do."""
    pub_period = 1.0 / cfg.rate
    next_pub = world.time + pub_period
    wall0, sim0 = time.monotonic(), world.time
    win_wall, win_sim = wall0, sim0
    while not stop.is_set():
        # drain what is queued; at a finite speed wait (for work) until the next tick is due
        due = wall0 + (world.time + world.dt - sim0) / cfg.speed if cfg.speed > 0 else 0.0
        while True:
            left = due - time.monotonic()
            try:
                item = inbox.get(timeout=left) if left > 0 else inbox.get_nowait()
            except queue.Empty:
                break
            handle(item)
            if stop.is_set():
                break
        if cfg.speed > 0 and time.monotonic() - due > 1.0:
            wall0, sim0 = time.monotonic(), world.time  # fell behind: do not try to catch up in a burst
        service.stop_silent(cfg.cmd_timeout)
        world.step()
        publish_events()
        if world.time + 1e-9 >= next_pub:
            now = time.monotonic()
            if now - win_wall >= 0.5:
                service.measured = (world.time - win_sim) / (now - win_wall)
                win_wall, win_sim = now, world.time
            publish_state()
            next_pub += pub_period


HEARTBEAT = 0.5  # wall s: while held or waiting, re-publish the last poses and clock this often
MAP_REPEAT_S = 1.0  # wall s: the current map (version, closures) is re-published this often


def run_lockstep(cfg, world, service, inbox, handle, publish_state, publish_events, stop) -> None:
    """Lockstep: one tick (the physics steps up to the next poses message) per answered poses message.

    With a finite --speed the ticks are also paced to it (never faster; slower when agents are slow)."""
    barrier = service.barrier
    pub_period = 1.0 / cfg.rate
    next_pub = world.time + pub_period
    now = time.monotonic()
    barrier.open(service.seq, now)
    last_pub = now
    win_wall, win_sim = now, world.time
    wall0, sim0 = now, world.time  # pacing origin (finite speed only)
    while not stop.is_set():
        now = time.monotonic()
        service.held = service.holds.held_by(world.time, now)
        due = wall0 + (next_pub - sim0) / cfg.speed if cfg.speed > 0 else now
        if service.held:
            barrier.hold(now)
            wall0, sim0 = now, world.time  # after a hold, pace from where it ended
        elif barrier.ready(now) and now >= due:
            if now - due > 1.0:
                wall0, sim0 = now, world.time  # fell behind (slow agents): do not catch up in a burst
            late = barrier.close(now)
            if late:
                service.stop_late(late)
                log.warning("lockstep: %s did not answer poses %d within %g s: stepped with a zero command, "
                            "not waited for until it answers (missed so far: %s)", ", ".join(late), barrier.seq,
                            barrier.timeout, ", ".join(f"{r}={barrier.missed[r]}" for r in late))
            while world.time + 1e-9 < next_pub:
                world.step()
            next_pub += pub_period
            publish_events()
            service.seq += 1
            now = time.monotonic()
            if now - win_wall >= 0.5:
                service.measured = (world.time - win_sim) / (now - win_wall)
                win_wall, win_sim = now, world.time
            publish_state()
            last_pub = now
            barrier.open(service.seq, now)
            # take whatever is queued (the answers usually are not yet) without blocking
            while not stop.is_set():
                try:
                    handle(inbox.get_nowait())
                except queue.Empty:
                    break
            continue
        # wait for an answer, a hold to change or the timeout
        wait = min(HEARTBEAT - (now - last_pub), service.holds.next_change(now))
        if not service.held:
            wait = min(wait, max(barrier.wait_left(now), due - now))
        try:
            item = inbox.get(timeout=max(0.0, min(wait, HEARTBEAT)))
        except queue.Empty:
            item = None
        if item is not None:
            handle(item)
        if time.monotonic() - last_pub >= HEARTBEAT:
            publish_state()  # late subscribers (agents starting while the world is held) synchronise
            last_pub = time.monotonic()


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="sim2d %(levelname)s %(message)s")
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
