"""The world as a Zenoh process: `python -m sim2d.server --connect tcp/127.0.0.1:7447 --ns demo --speed 10`.

A client of the fleet's router. Zenoh callbacks only decode and enqueue (velocity commands) or enqueue
the query itself (status, control); the loop below owns the World, applies what is queued, steps at the
configured time scale and publishes poses and the clock at `--rate` Hz of simulated time, plus contact
and map-change events as they happen. Prints one readiness line (`READY sim2d ns=... `) once every
declaration is live; SIGTERM or SIGINT stops the loop and the session is closed in `finally`.
Messages: shared/msgs_world.py; keys: shared/keys.py (Keys.world_*).
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from shared.keys import DEFAULT_NS, Keys, robot_from_key
from shared.maps import OccupancyMap, Rect, default_map_path
from shared.model import ValidationError
from shared.msgs_world import (
    CONTROL_TYPES, CloseRoad, ContactEvent, ControlReply, FailRobot, MapChange, OpenRoad, RemoveRobot, RobotState, SpawnRobot, VelocityCmd, WorldClock, WorldPoses, WorldStatus,
)
from shared.wire import WireError, decode, encode
from sim2d.world import RobotSpec, World, WorldError
from deploy.cliargs import positive

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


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


def parse_args(argv) -> Config:
    ap = argparse.ArgumentParser(prog="jitfleet world", description="The jitfleet 2-D warehouse world (Pymunk) over Zenoh.")
    ap.add_argument("--connect", default=DEFAULT_ENDPOINT, help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    ap.add_argument("--ns", default=DEFAULT_NS, help="fleet namespace: keys live under jitfleet/<ns>/")
    ap.add_argument("--map", dest="map_path", type=Path, default=default_map_path(), help="map.yaml (ROS map_server format)")
    ap.add_argument("--speed", type=_speed, default=1.0, help="simulated seconds per wall second, or 'max'")
    ap.add_argument("--rate", type=positive("--rate"), default=20.0, help="poses/clock per simulated second")
    ap.add_argument("--record", type=Path, default=None, help="write poses as JSON lines to this file")
    ap.add_argument("--record-rate", type=positive("--record-rate"), default=10.0, help="samples per simulated second")
    ap.add_argument("--closure", type=_closure, action="append", default=[], metavar="x0,y0,x1,y1,t_close,t_open",
                    help="close a rectangle from t_close to t_open (simulated s); repeatable")
    ap.add_argument("--dt", type=positive("--dt"), default=0.05, help="control period in simulated s")
    ap.add_argument("--substeps", type=int, default=4, help="physics sub-steps per control period")
    ap.add_argument("--cmd-timeout", type=positive("--cmd-timeout"), default=1.0,
                    help="wall seconds without a command before a robot is stopped")
    a = ap.parse_args(argv)
    if a.substeps < 1:
        ap.error("--substeps must be >= 1")
    return Config(a.connect, a.ns, a.map_path, a.speed, a.rate, a.record, a.record_rate, a.closure,
                  a.dt, a.substeps, a.cmd_timeout)


def robot_states(world: World) -> list[RobotState]:
    out = []
    for rid, r in world.robots.items():
        p, v = r.body.position, r.body.velocity
        out.append(RobotState(rid, p.x, p.y, v.x, v.y, r.spec.radius, r.failed))
    return out


class Service:
    """Everything the loop does with one World, transport-agnostic: apply a request, build replies."""

    def __init__(self, world: World, speed: float) -> None:
        self.world = world
        self.speed = speed
        self.measured = 0.0
        self.last_cmd: dict[str, float] = {}

    def status(self) -> WorldStatus:
        w = self.world
        return WorldStatus(w.time, self.speed, robot_states(w), w.counts["robot-robot"], w.counts["robot-wall"],
                           w.counts["robot-failed"], w.map_version, [r.to_list() for r in w.closures],
                           self.measured)

    def control(self, msg) -> ControlReply:
        w = self.world
        try:
            if isinstance(msg, SpawnRobot):
                w.add_robot(RobotSpec(msg.id, msg.radius, msg.max_speed, msg.max_accel, msg.mass), (msg.x, msg.y))
                self.last_cmd[msg.id] = time.monotonic()
            elif isinstance(msg, FailRobot):
                w.fail_robot(msg.id)
            elif isinstance(msg, RemoveRobot):
                w.remove_robot(msg.id)
                self.last_cmd.pop(msg.id, None)
            elif isinstance(msg, CloseRoad):
                cid = w.close_road(Rect(msg.x0, msg.y0, msg.x1, msg.y1), msg.id)
                return ControlReply(True, "", w.time, cid, w.map_version)
            elif isinstance(msg, OpenRoad):
                w.open_road(msg.id)
            else:
                return ControlReply(False, f"unsupported request {type(msg).__name__}", w.time)
        except (WorldError, ValueError, ValidationError) as e:
            return ControlReply(False, str(e), w.time, map_version=w.map_version)
        return ControlReply(True, "", w.time, map_version=w.map_version)

    def command(self, rid: str, msg: VelocityCmd) -> None:
        if rid in self.world.robots:
            self.world.set_velocity(rid, msg.vx, msg.vy)
            self.last_cmd[rid] = time.monotonic()

    def stop_silent(self, timeout: float) -> None:
        now = time.monotonic()
        for rid, t in list(self.last_cmd.items()):
            if now - t > timeout and rid in self.world.robots:
                self.world.set_velocity(rid, 0.0, 0.0)
                self.last_cmd[rid] = math.inf  # until the next command


def run(cfg: Config, stop=None) -> int:
    import zenoh

    from deploy.process import StopFlag, ready
    from deploy.zsession import client_config

    if stop is None:
        stop = StopFlag()
    try:
        omap = OccupancyMap.load(cfg.map_path)
    except ValidationError as e:
        print(f"sim2d: {e}", file=sys.stderr)
        return 2
    world = World(omap, dt=cfg.dt, substeps=cfg.substeps)
    for c in cfg.closures:
        world.schedule_closure(c.rect, c.t_close, c.t_open)
    world.drain_map_events()
    service = Service(world, cfg.speed)
    keys = Keys(cfg.ns)
    inbox: "queue.Queue[tuple]" = queue.Queue()

    def on_cmd(sample) -> None:  # zenoh thread: decode and enqueue only
        try:
            rid = robot_from_key(str(sample.key_expr))
            msg = decode(sample.payload.to_bytes(), VelocityCmd)
        except (WireError, ValueError) as e:
            inbox.put(("bad", str(e)))
            return
        inbox.put(("cmd", rid, msg))

    record_fp = None
    try:
        session = zenoh.open(client_config(cfg.connect))
    except Exception as e:  # ZError when no router answers in time
        print(f"sim2d: cannot connect to the router at {cfg.connect}: {e}", file=sys.stderr)
        return 1
    try:
        if cfg.record is not None:
            record_fp = open(cfg.record, "w", buffering=1 << 16)
            world.record_to(record_fp, cfg.record_rate)
        pub_poses = session.declare_publisher(keys.world_poses)
        pub_clock = session.declare_publisher(keys.world_clock)
        pub_contacts = session.declare_publisher(keys.world_contacts)
        pub_map = session.declare_publisher(keys.world_map)
        subs = [
            session.declare_subscriber(keys.world_cmd_all, on_cmd),
            session.declare_queryable(keys.world_status, lambda q: inbox.put(("status", q))),
            session.declare_queryable(keys.world_control, lambda q: inbox.put(("control", q))),
        ]
        ready("sim2d", ns=cfg.ns, map=omap.name, speed=("max" if cfg.speed == 0 else f"{cfg.speed:g}"),
              dt=f"{cfg.dt:g}", rate=f"{cfg.rate:g}")

        def publish_state() -> None:
            pub_poses.put(encode(WorldPoses(world.time, robot_states(world))))
            pub_clock.put(encode(WorldClock(world.time, service.measured or cfg.speed, cfg.speed)))

        def handle(item) -> None:
            kind = item[0]
            if kind == "cmd":
                service.command(item[1], item[2])
            elif kind == "status":
                with item[1] as q:
                    q.reply(keys.world_status, encode(service.status()))
            elif kind == "control":
                with item[1] as q:
                    payload = q.payload
                    try:
                        msg = decode(payload.to_bytes() if payload is not None else b"", *CONTROL_TYPES)
                        reply = service.control(msg)
                    except WireError as e:
                        reply = ControlReply(False, f"bad control request: {e}", world.time)
                    q.reply(keys.world_control, encode(reply))
                    for ev in world.drain_map_events():
                        pub_map.put(encode(MapChange(ev.t, ev.version, [r.to_list() for r in ev.closures])))
            elif kind == "bad":
                print(f"sim2d: ignored a bad command: {item[1]}", file=sys.stderr, flush=True)

        publish_state()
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
            for c in world.drain_contacts():
                pub_contacts.put(encode(ContactEvent(c.t, c.kind, c.a, c.b, c.x, c.y)))
            for ev in world.drain_map_events():
                pub_map.put(encode(MapChange(ev.t, ev.version, [r.to_list() for r in ev.closures])))
            if world.time + 1e-9 >= next_pub:
                now = time.monotonic()
                if now - win_wall >= 0.5:
                    service.measured = (world.time - win_sim) / (now - win_wall)
                    win_wall, win_sim = now, world.time
                publish_state()
                next_pub += pub_period
        del subs
    finally:
        try:
            session.close()
        finally:
            if record_fp is not None:
                record_fp.close()
    return 0


def main(argv=None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
