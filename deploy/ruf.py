"""`jitfleet ruf --rates 0.05,0.1,0.2`: the paper's resource-utilisation study (seed paper §4.2, RUF(n)).

OFFLINE, on the planning core only (no processes, no world): an event-driven simulation that, at each
Poisson task arrival, replans every task not yet started with `coordinator.solver.solve` on path distances
of the bundled warehouse map (`shared.costs.build_problem`), the way the coordinator does (tasks a robot
has started stay with it; the robot's availability is its committed task's (D, tD + tu); a new task that
no robot can serve in time, or whose admission would drop an accepted one, is rejected). Each robot's
active intervals come from its chain's times (`shared.verify.verify(...).times`): a robot is active for a
task from its latest departure (the delivery time minus the travel and loading time: a just-in-time robot
rests until it must leave) to the end of unloading; overlapping or touching intervals merge. Then

    RUF(n) = time with exactly n robots active / total time * 100      (paper §4.2)

over [0, end of the last task]. The shares of one rate sum to 100 %. Writes DIR/ruf.json and DIR/ruf.png
(grouped bars of RUF(n) per rate, like the paper's figure).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from coordinator.solver import solve
from deploy.report import plot_ruf, ruf_from_intervals
from deploy.scenario import Progress
from shared.costs import build_problem
from shared.generate import poisson_times
from shared.maps import OccupancyMap, default_map_path
from shared.model import Mode, Robot, Task
from shared.verify import TaskTimes, verify


def study(rate: float, duration: float, seed: int, robots: int = 10, speed: float = 1.0, radius: float = 0.3,
          speed_factor: float = 0.8, lead=(60.0, 120.0), omap=None, progress=None) -> dict:
    """One arrival rate. Returns counts, RUF(n) in %, per-robot active seconds and timing."""


    omap = omap or OccupancyMap.load(default_map_path())
    rng = np.random.default_rng(seed)
    picks = sorted(omap.station_points("pickup").values())
    packs = sorted(omap.station_points("packing").values())
    chargers = sorted(omap.station_points("charging").values())
    arrivals = poisson_times(rate, duration, rng)
    tasks = []
    for k, ta in enumerate(arrivals):
        P = picks[rng.integers(len(picks))]
        D = packs[rng.integers(len(packs))]
        tasks.append((float(ta), Task(f"T{k}", P, D, round(float(ta + rng.uniform(*lead)), 3),
                                      round(float(rng.uniform(1, 3)), 2), round(float(rng.uniform(1, 3)), 2))))
    fleet = [Robot(f"R{i}", chargers[i % len(chargers)], speed, radius, frozenset(), Mode.REST) for i in range(robots)]
    pose = {r.id: r.pose for r in fleet}  # where an idle robot is (it stays at its last delivery)
    committed: dict[str, list[TaskTimes]] = {r.id: [] for r in fleet}  # started tasks per robot
    executed: dict[str, TaskTimes] = {}  # task id -> TaskTimes of the plan that started it
    open_tasks: dict[str, Task] = {}
    planned: dict[str, TaskTimes] = {}  # open task id -> TaskTimes in the last plan
    rejected: dict[str, str] = {}
    solve_ms = []
    t_wall = time.perf_counter()

    def commit_until(t: float) -> None:
        """Tasks of the last plan whose robot left for them by t are started: they stay with it."""
        for tid, tt in sorted(planned.items(), key=lambda kv: kv[1].depart):
            if tt.depart <= t and tid in open_tasks:
                executed[tid] = tt
                committed[tt.robot].append(tt)
                del open_tasks[tid]
        for tid in list(planned):
            if tid not in open_tasks:
                del planned[tid]

    def robots_at(t: float) -> list:
        out = []
        for r in fleet:
            busy = [x for x in committed[r.id] if x.free > t]
            if busy:
                last = max(busy, key=lambda x: x.free)
                task = next(tk for _, tk in tasks if tk.id == [k for k, v in executed.items() if v is last][0])
                out.append(r.with_(pose=task.delivery, available_at=last.free, mode=Mode.ACTIVE))
            else:
                done = [x for x in committed[r.id] if x.free <= t]
                if done:
                    last = max(done, key=lambda x: x.free)
                    tid = [k for k, v in executed.items() if v is last][0]
                    p = next(tk for _, tk in tasks if tk.id == tid).delivery
                else:
                    p = pose[r.id]
                has_work = any(tt.robot == r.id for tt in planned.values())
                out.append(r.with_(pose=p, available_at=t, mode=Mode.ACTIVE if has_work else Mode.REST))
        return out

    def plan(t: float, ts: list) -> tuple:
        prob = build_problem(robots_at(t), ts, now=t, omap=omap, speed_factor=speed_factor)
        p = solve(prob)
        solve_ms.append(p.solve_ms)
        return p, prob

    for k, (ta, task) in enumerate(tasks):
        commit_until(ta)
        before = set(open_tasks)
        p, prob = plan(ta, list(open_tasks.values()) + [task])
        dropped = {r.task for r in p.rejected} & before
        if dropped:  # never drop an accepted task to admit a new one
            p, prob = plan(ta, list(open_tasks.values()))
            rejected[task.id] = "fleet_busy"
        else:
            rej = {r.task: r for r in p.rejected}
            if task.id in rej:
                rejected[task.id] = rej[task.id].code.value
            else:
                open_tasks[task.id] = task
        times = verify(p, prob).times
        planned.clear()
        planned.update({tid: times[tid] for tid in open_tasks if tid in times})
        if progress is not None:
            progress(k + 1, len(tasks))
    commit_until(math.inf)
    end = max([tt.free for tt in executed.values()] + [duration])
    intervals = {}
    for rid, tts in committed.items():
        # Latest departure that still makes the delivery: tD - (travel + load) = deliver - (arrive - depart).
        ivs = sorted((max(tt.depart, tt.deliver - (tt.arrive_delivery - tt.depart)), tt.free) for tt in tts)
        merged: list[tuple[float, float]] = []
        for a, b in ivs:
            if merged and a <= merged[-1][1] + 1e-9:
                merged[-1] = (merged[-1][0], max(merged[-1][1], b))
            else:
                merged.append((a, b))
        intervals[rid] = merged
    ruf = ruf_from_intervals(intervals, 0.0, end)
    top = max([int(n) for n, v in ruf.items() if v > 0] + [0])
    ruf = {n: v for n, v in ruf.items() if int(n) <= max(top, 1)}
    return {"rate": rate, "duration": duration, "seed": seed, "tasks": len(tasks), "served": len(executed),
            "rejected": len(rejected),
            "rejected_by_code": {c: list(rejected.values()).count(c) for c in set(rejected.values())},
            "robots": robots, "robots_used": sum(1 for v in intervals.values() if v), "end": round(end, 2),
            "ruf_percent": ruf, "ruf_sum": round(sum(ruf.values()), 3),
            "mean_active": round(sum(int(n) * v for n, v in ruf.items()) / 100.0, 3),
            "robot_active_s": {rid: round(sum(b - a for a, b in v), 2) for rid, v in intervals.items()},
            "solve_ms": {"n": len(solve_ms), "mean": round(float(np.mean(solve_ms)), 3) if solve_ms else None,
                         "max": round(float(np.max(solve_ms)), 3) if solve_ms else None},
            "wall_s": round(time.perf_counter() - t_wall, 2)}


def run_study(rates, duration, seed, out_dir, robots=10, speed_factor=0.8, lead=(60.0, 120.0), out=sys.stdout,
              plot=True) -> dict:

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prog = Progress(out, every=5.0)
    results = []
    for q in rates:
        def show(i, n, q=q):
            prog.show(f"[ruf] Q = {q:g}/s: replanned at arrival {i}/{n}")
        r = study(q, duration, seed, robots=robots, speed_factor=speed_factor, lead=lead, progress=show)
        prog.close()
        prog.say(f"[ruf] Q = {q:g}/s: {r['tasks']} tasks, {r['served']} served, {r['rejected']} rejected, "
                 f"{r['robots_used']} robot(s) used, mean {r['mean_active']:.2f} active; RUF(n) % {r['ruf_percent']} "
                 f"({r['wall_s']} s)")
        results.append(r)
    data = {"what": "offline event-driven simulation on the planning core (coordinator.solver.solve at each "
                    "arrival, active intervals from shared.verify times), bundled warehouse map",
            "robots": robots, "speed_factor": speed_factor, "lead": list(lead), "duration": duration, "seed": seed,
            "results": results}
    (out_dir / "ruf.json").write_text(json.dumps(data, indent=1))
    if plot:
        plot_ruf({f"Q = {r['rate']:g} /s ({r['tasks']} tasks)": r["ruf_percent"] for r in results},
                 out_dir / "ruf.png",
                 f"RUF(n) per arrival rate: {robots} identical robots, {duration:g} s of arrivals, seed {seed} "
                 "(offline)")
    prog.say(f"[ruf] wrote {out_dir / 'ruf.json'}" + (f" and {out_dir / 'ruf.png'}" if plot else ""))
    return data


def _rates(text: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rates is a comma-separated list of numbers, got {text!r}") from None
    if not v or any(not (x > 0 and math.isfinite(x)) for x in v):
        raise argparse.ArgumentTypeError(f"every rate must be > 0, got {text!r}")
    return v


def parse_args(argv):
    ap = argparse.ArgumentParser(
        prog="jitfleet ruf",
        description="The paper's resource-utilisation study: Poisson PJITD tasks (random pick-up and packing "
                    "stations of the bundled warehouse, delivery due 60-120 s after arrival) at several arrival "
                    "rates; RUF(n) = share of time with n robots active. OFFLINE: an event-driven simulation on "
                    "the planning core (coordinator.solver.solve replans at every arrival; each robot's active "
                    "intervals come from its chain's times, shared.verify), no processes and no world. Writes "
                    "DIR/ruf.json and DIR/ruf.png.")
    ap.add_argument("--rates", type=_rates, default=[0.05, 0.1, 0.2],
                    help="arrival rates Q per second (default 0.05,0.1,0.2)")
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of arrivals per rate (default 600)")
    ap.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    ap.add_argument("--robots", type=int, default=10, help="fleet size available, identical robots (default 10)")
    ap.add_argument("--speed-factor", type=float, default=0.8, help="planning speed factor (default 0.8)")
    ap.add_argument("--out", default="runs/ruf", help="output directory (default runs/ruf)")
    a = ap.parse_args(argv)
    if a.duration <= 0 or a.robots < 1 or not 0 < a.speed_factor <= 1:
        ap.error("--duration > 0, --robots >= 1 and --speed-factor in (0, 1] please")
    return a


def main(argv=None) -> int:
    a = parse_args(sys.argv[1:] if argv is None else argv)
    run_study(a.rates, a.duration, a.seed, a.out, robots=a.robots, speed_factor=a.speed_factor)
    return 0


if __name__ == "__main__":
    sys.exit(main())
