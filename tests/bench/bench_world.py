"""sim2d benchmark: world speed and just-in-time driving, pure (no Zenoh).

    .venv/bin/python -m tests.bench.bench_world                  # markdown section on stdout, seeds 1-5
    .venv/bin/python -m tests.bench.bench_world --quick          # shorter runs (a smoke check)
    .venv/bin/python -m tests.bench.bench_world --seeds 6,7,8 --plan-factor 0.6 --no-speed

1. Simulated seconds per wall second with 1, 10 and 50 robots on the bundled map: the pure World and the
   Follower (pure pursuit + ORCA) driving random station-to-station legs, one command per robot per
   control period (0.1 s, 5 Pymunk sub-steps).
2. A 10-minute (simulated) random task stream with 20 robots: each robot repeatedly takes a task
   (pick-up point P, delivery point D, delivery time tD), drives to P, loads for `LOAD` s, drives to D
   aiming to arrive `MARGIN` s early, waits, delivers at the first control tick at or after tD, unloads for
   `UNLOAD` s. tD = departure from P + d(P, D) / (PLAN_FACTOR * V) + a random slack in [0, 10] s, i.e. the
   planning speed is a fraction of the robot's maximum (docs/design.md §1). A delivery is on time if the robot
   arrived before tD and delivered within 0.5 s of it. A station serves one robot at a time (a robot
   only heads for a station no other robot is using or heading to).
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import time
from dataclasses import dataclass, field

from robot_agent.avoidance import WallField
from robot_agent.follower import Follower, travel_time
from shared.maps import OccupancyMap, default_map_path
from shared.paths import GridPaths
from sim2d.world import RobotSpec, World
from tests.harness import control_tick

RADIUS, VMAX, AMAX = 0.3, 1.0, 1.0
PLAN_FACTOR = 0.5
LOAD, UNLOAD = 3.0, 2.0
MARGIN = 2.0  # seconds early, at least
MARGIN_SHARE = 1.0  # ... and this share of the leg's slack (tD - now - time at full speed)
PLAN_INFLATE = 0.2  # paths keep this much clearance beyond the radius
ON_TIME_WINDOW = 0.5
DT, SUBSTEPS = 0.1, 5
FOLLOWER_KW: dict = {}


@dataclass
class Agent:
    rid: str
    state: str = "idle"  # idle | to_pick | loading | to_drop | waiting | unloading
    follower: Follower | None = None
    target: str | None = None  # station name held
    held: set = field(default_factory=set)
    until: float = 0.0
    t_deliver: float = 0.0
    arrived: float | None = None
    drop: str | None = None


@dataclass
class Result:
    robots: int
    sim_s: float
    wall_s: float
    deliveries: int = 0
    on_time: int = 0
    late: list = field(default_factory=list)
    rr: int = 0
    rw: int = 0
    stuck: int = 0

    @property
    def rate(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf


def spawn_points(omap: OccupancyMap, n: int) -> list[tuple[float, float]]:
    pts = list(omap.station_points("charging").values())
    if n > len(pts):  # more robots than chargers: a lattice in the open area at the top
        grid = omap.inflated(RADIUS + 0.3)
        y = 20.0
        while len(pts) < n and y < omap.height - 0.5:
            x = 7.0
            while len(pts) < n and x < omap.width - 0.5:
                if not grid[omap.cell_of((x, y))]:
                    pts.append((x, y))
                x += 1.5
            y += 1.5
    if n > len(pts):
        raise SystemExit(f"cannot place {n} robots")
    return pts[:n]


def run_stream(n_robots: int, sim_s: float, seed: int = 1) -> Result:
    omap = OccupancyMap.load(default_map_path())
    planner = GridPaths(omap, RADIUS + PLAN_INFLATE)
    walls = WallField(omap)
    rng = random.Random(seed)
    pickups = omap.station_points("pickup")
    drops = {**omap.station_points("packing"), **pickups}
    world = World(omap, dt=DT, substeps=SUBSTEPS)
    agents: dict[str, Agent] = {}
    followers: dict[str, Follower] = {}
    held: dict[str, str] = {}  # station -> robot
    for i, p in enumerate(spawn_points(omap, n_robots)):
        rid = f"r{i:02d}"
        world.add_robot(RobotSpec(rid, RADIUS, VMAX, AMAX), p)
        agents[rid] = Agent(rid)
    res = Result(n_robots, sim_s, 0.0)

    def pos(rid):
        x, y, _, _ = world.pose(rid)
        return (x, y)

    def go(a: Agent, station: str, pt, deadline=None):
        path = planner.path(pos(a.rid), pt)
        if path is None:
            return False
        f = Follower(path, VMAX, AMAX, RADIUS, 0.1, dt=DT, walls=walls, **FOLLOWER_KW)
        if deadline is not None:
            slack = deadline - world.time - travel_time(f.length, VMAX, AMAX)
            f.arrive_by(deadline, max(MARGIN, MARGIN_SHARE * slack))
        a.follower = f
        followers[a.rid] = f
        return True

    def release_far(a: Agent):
        # let go of stations the robot has left (more than a diameter away)
        p = pos(a.rid)
        for st in list(a.held):
            if st != a.target and math.dist(p, drops[st]) > 2 * RADIUS + 0.3:
                a.held.discard(st)
                held.pop(st, None)

    def take(a: Agent, names) -> str | None:
        free = [s for s in names if s not in held]
        if not free:
            return None
        s = rng.choice(free)
        held[s] = a.rid
        a.held.add(s)
        a.target = s
        return s

    t0 = time.perf_counter()
    while world.time < sim_s - 1e-9:
        t = world.time
        for a in agents.values():
            release_far(a)
            f = a.follower
            if a.state == "idle":
                s = take(a, pickups)
                if s is not None and go(a, s, pickups[s]):
                    a.state = "to_pick"
            elif a.state == "to_pick" and f is not None and f.done:  # (go() set f before it left)
                a.state, a.until = "loading", t + LOAD
            elif a.state == "loading" and t >= a.until - 1e-9:
                s = take(a, [d for d in drops if d != a.target])
                if s is None:
                    continue
                d = planner.distance(pos(a.rid), drops[s])
                a.t_deliver = t + d / (PLAN_FACTOR * VMAX) + rng.uniform(0.0, 10.0)
                a.arrived = None
                if go(a, s, drops[s], a.t_deliver):
                    a.state = "to_drop"
            elif a.state == "to_drop" and f is not None and f.done:
                a.arrived = f.arrived_at
                a.state = "waiting"
            if a.state == "waiting" and t >= a.t_deliver - 1e-9:
                res.deliveries += 1
                if a.arrived is not None and a.arrived <= a.t_deliver and t - a.t_deliver <= ON_TIME_WINDOW:
                    res.on_time += 1
                else:
                    res.late.append((a.rid, a.t_deliver, a.arrived, t))
                a.state, a.until = "unloading", t + UNLOAD
            elif a.state == "unloading" and t >= a.until - 1e-9:
                a.target = None  # the drop station is released once the robot has left it
                a.state = "idle"
        control_tick(world, followers)
    res.wall_s = time.perf_counter() - t0
    # deliveries still pending past their time count as late
    for a in agents.values():
        if a.state == "to_drop" and world.time > a.t_deliver + ON_TIME_WINDOW:
            res.deliveries += 1
            res.stuck += 1
            res.late.append((a.rid, a.t_deliver, None, world.time))
    res.rr = world.counts["robot-robot"]
    res.rw = world.counts["robot-wall"] + world.counts["robot-failed"]
    return res


def _pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:.1f} %" if b else "-"


def main(argv=None) -> int:
    """Print the benchmark as a markdown section; 0 if the targets are met, else 1."""
    global PLAN_FACTOR
    ap = argparse.ArgumentParser(prog="bench_world", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short runs (smoke check)")
    ap.add_argument("--seeds", default="1,2,3,4,5", help="comma-separated seeds of the task stream (1,2,3,4,5)")
    ap.add_argument("--seed", type=int, help="one seed only (same as --seeds N)")
    ap.add_argument("--plan-factor", type=float, default=PLAN_FACTOR,
                    help=f"planning speed as a share of the maximum ({PLAN_FACTOR})")
    ap.add_argument("--no-speed", action="store_true", help="skip the 1/10/50-robot speed table")
    args = ap.parse_args(argv)
    seeds = [args.seed] if args.seed is not None else [int(x) for x in args.seeds.split(",") if x.strip()]
    PLAN_FACTOR = args.plan_factor
    speed_s = 20.0 if args.quick else 120.0
    stream_s = 60.0 if args.quick else 600.0
    t_all = time.perf_counter()
    print("## sim2d: world speed, on-time delivery and contacts (tests/bench/bench_world.py)")
    print()
    print(f"Pure world (no Zenoh), r = {RADIUS} m, V = {VMAX} m/s, a = {AMAX} m/s², control {1 / DT:.0f} Hz "
          f"with {SUBSTEPS} sub-steps; follower = pure pursuit over the corridor-centred path + ORCA + "
          "detour around standing robots + braking-distance safety filter.")
    if not args.no_speed:
        print()
        print("| robots | simulated s | wall s | simulated s / wall s |")
        print("|---:|---:|---:|---:|")
        for n in (1, 10, 50):
            r = run_stream(n, speed_s, seed=seeds[0] if seeds else 1)
            print(f"| {n} | {r.sim_s:.0f} | {r.wall_s:.2f} | {r.rate:.0f}x |")
        sys.stdout.flush()
    print()
    print(f"Random task stream, 20 robots, {stream_s:.0f} simulated s per seed, planning speed "
          f"{PLAN_FACTOR:g}·V; on time = arrived before tD and delivered within {ON_TIME_WINDOW} s of it.")
    print()
    print("| seed | wall s | sim/wall | deliveries | on time | robot-robot contacts | robot-wall contacts | "
          "stuck at the end |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    tot = Result(20, 0.0, 0.0)
    per_seed_ok = True
    late_all = []
    for seed in seeds:
        r = run_stream(20, stream_s, seed=seed)
        print(f"| {seed} | {r.wall_s:.1f} | {r.rate:.0f}x | {r.deliveries} | {r.on_time} "
              f"({_pct(r.on_time, r.deliveries)}) | {r.rr} | {r.rw} | {r.stuck} |")
        sys.stdout.flush()
        tot.sim_s += r.sim_s
        tot.wall_s += r.wall_s
        tot.deliveries += r.deliveries
        tot.on_time += r.on_time
        tot.rr += r.rr
        tot.rw += r.rw
        tot.stuck += r.stuck
        late_all += [(seed, *x) for x in r.late]
        if r.deliveries and 100.0 * r.on_time / r.deliveries < 99.5:
            per_seed_ok = False
    print(f"| **all {len(seeds)}** | {tot.wall_s:.1f} | {tot.rate:.0f}x | {tot.deliveries} | {tot.on_time} "
          f"({_pct(tot.on_time, tot.deliveries)}) | {tot.rr} | {tot.rw} | {tot.stuck} |")
    if late_all:
        shown = [(sd, rid, round(tD, 1), None if arr is None else round(arr, 1)) for sd, rid, tD, arr, _ in late_all]
        print(f"\nlate (seed, robot, tD, arrived): {shown[:10]}{' ...' if len(shown) > 10 else ''}")
    share = 100.0 * tot.on_time / tot.deliveries if tot.deliveries else 0.0
    ok = share >= 99.5 and tot.rr == 0 and tot.rate >= 20
    print(f"\nTargets (>= 99.5 % on time over all seeds, 0 robot-robot contacts, >= 20x with 20 robots): "
          f"{'met' if ok else 'NOT met'}; >= 99.5 % on every single seed: {'yes' if per_seed_ok else 'no'}. "
          f"({time.perf_counter() - t_all:.0f} s wall in all)")
    return 0 if ok else 1


def run(report=None) -> int:
    """Entry point for a bench runner: `report` is ignored, the section goes to stdout."""
    return main([])


if __name__ == "__main__":
    raise SystemExit(main())
