"""Drive one robot from A to B through a running world over Zenoh, with the path follower.

    python -m deploy.drive_demo --connect tcp/127.0.0.1:7447 --ns demo --id r1 --start 10,7 --goal 30,7 \
        [--auth DIR/r1.json5]

Spawns the robot through its own body queryable (Keys.world_body(id): on a secured fleet the robot's
credentials allow exactly that, its own commands, and reading poses and the map), then for every poses
message computes a command from its own pose and its neighbours' (Follower: pure pursuit + ORCA) and publishes it on
Keys.world_cmd(id). Replans when the world announces a map change. Prints `READY drive id=...` once
spawned and `ARRIVED id=... t=...` when the follower is done, then exits 0 (1 on timeout, 2 on refusal).
A minimal agent for tests and demos; the real robot agent lives in robot_agent/.
"""

from __future__ import annotations

import argparse
import queue
import sys
import time

from robot_agent.avoidance import Neighbour, WallField
from robot_agent.follower import Follower
from shared.bus.errors import BusError
from shared.bus.node import StopFlag, ready
from shared.bus.options import add_bus_arguments
from shared.bus.session import BusConfig, open_session
from shared.errors import WireError
from shared.keys import Keys
from shared.maps import OccupancyMap, Rect, default_map_path
from shared.msgs_world import ControlReply, MapChange, RemoveRobot, SpawnRobot, VelocityCmd, WorldPoses
from shared.paths import GridPaths
from shared.wire import decode, encode


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y, got {text!r}") from None
    return (x, y)


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="deploy.drive_demo", description="Drive one robot A -> B in a sim2d world.")
    add_bus_arguments(ap)  # --connect, --ns, --auth (a secured fleet: the robot's own DIR/<id>.json5)
    ap.add_argument("--map", dest="map_path", default=str(default_map_path()))
    ap.add_argument("--id", required=True)
    ap.add_argument("--start", type=_xy, required=True)
    ap.add_argument("--goal", type=_xy, required=True)
    ap.add_argument("--radius", type=float, default=0.3)
    ap.add_argument("--max-speed", type=float, default=1.0)
    ap.add_argument("--max-accel", type=float, default=1.0)
    ap.add_argument("--timeout", type=float, default=60.0, help="wall seconds")
    ap.add_argument("--remove", action="store_true", help="remove the robot from the world on exit")
    return ap.parse_args(argv)


def run(cfg) -> int:


    stop = StopFlag()
    keys = Keys(cfg.ns)
    omap = OccupancyMap.load(cfg.map_path)
    inbox: queue.Queue = queue.Queue()

    def on_poses(sample):
        try:
            inbox.put(decode(sample.payload.to_bytes(), WorldPoses))
        except WireError:
            pass

    def on_map(sample):
        try:
            inbox.put(decode(sample.payload.to_bytes(), MapChange))
        except WireError:
            pass

    try:
        session = open_session(BusConfig(cfg.connect, cfg.ns, auth=cfg.auth))
    except BusError as e:
        print(f"drive {cfg.id}: {e}", file=sys.stderr, flush=True)
        return 2
    try:
        _subs = [session.declare_subscriber(keys.world_poses, on_poses),  # held until the session closes
                 session.declare_subscriber(keys.world_map, on_map)]
        pub = session.declare_publisher(keys.world_cmd(cfg.id))
        spawn = SpawnRobot(cfg.id, cfg.start[0], cfg.start[1], cfg.radius, cfg.max_speed, cfg.max_accel)
        reply = None
        for r in session.get(keys.world_body(cfg.id), payload=encode(spawn), timeout=5.0):
            if r.ok:
                reply = decode(r.ok.payload.to_bytes(), ControlReply)
        if reply is None or not reply.ok:
            why = reply.reason if reply else "no world answered (none running, or the credentials are not this robot's)"
            print(f"drive {cfg.id}: spawn refused: {why}",
                  file=sys.stderr, flush=True)
            return 2
        ready("drive", id=cfg.id)

        def plan(m, start):
            path = GridPaths(m, cfg.radius + 0.2).path(start, cfg.goal)
            if path is None:
                return None
            return Follower(path, cfg.max_speed, cfg.max_accel, cfg.radius, 0.1, dt=0.1, walls=WallField(m))

        follower = plan(omap, cfg.start)
        if follower is None:
            print(f"drive {cfg.id}: no path from {cfg.start} to {cfg.goal}", file=sys.stderr, flush=True)
            return 2
        deadline = time.monotonic() + cfg.timeout
        me = None
        while not stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                print(f"drive {cfg.id}: timed out, pose {me}", file=sys.stderr, flush=True)
                return 1
            try:
                msg = inbox.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if isinstance(msg, MapChange):
                m = omap.with_closures([Rect.from_list(c) for c in msg.closures], msg.version)
                if me is not None:
                    f = plan(m, (me.x, me.y))
                    if f is not None:
                        follower = f
                continue
            while not inbox.empty():  # only the newest poses matter
                nxt = inbox.get_nowait()
                if isinstance(nxt, MapChange):
                    inbox.put(nxt)
                    break
                msg = nxt
            me = next((r for r in msg.robots if r.id == cfg.id), None)
            if me is None:
                continue
            nbrs = [Neighbour(r.x, r.y, r.vx, r.vy, r.radius, r.id) for r in msg.robots if r.id != cfg.id]
            vx, vy = follower.command((me.x, me.y), (me.vx, me.vy), nbrs, msg.t)
            pub.put(encode(VelocityCmd(cfg.id, vx, vy, msg.t, msg.seq)))  # answers this poses message
            if follower.done:
                pub.put(encode(VelocityCmd(cfg.id, 0.0, 0.0, msg.t, msg.seq)))
                print(f"ARRIVED id={cfg.id} t={follower.arrived_at:.2f} x={me.x:.3f} y={me.y:.3f}", flush=True)
                return 0
        return 0
    finally:
        try:
            if cfg.remove:
                list(session.get(keys.world_body(cfg.id), payload=encode(RemoveRobot(cfg.id)), timeout=2.0))
        finally:
            session.close()


def main(argv=None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
