"""Heterogeneous fleets at warehouse scale and incremental replans: `python -m tests.bench.bench_replan
[--quick]` (also part of `python -m tests.bench.bench_solver`, hence of `make bench`).

Two tables, every figure measured in this run, side by side on the same instances:
1. three robot classes, 2000 and 10,000 open tasks: the windowed label search (coordinator/solver/
   windows.py, what `solve` runs above WINDOWS_ABOVE tasks) beside today's single search
   (`solve(..., windows=False)`) on the same Problem; the single search runs in a child process with a
   time limit, since at 10,000 tasks it may not finish;
2. a Poisson stream of events (arrivals, cancellations, lost robots) replayed on 400 open heterogeneous
   tasks and on 2000 open tasks of one class: each event is planned by `replan` from the previous plan
   and, for the comparison, by a full `solve`; the previous plan of the next event is the replan, or the
   full solve on a refresh (every REFRESH-th event, and after a replan that grew the fleet or the
   rejections, as coordinator/rounds.py does). Every plan passes the verifier.
Times are CPU seconds of this process (`time.process_time`), wall time beside them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from coordinator.rounds import FULL_REFRESH_EVERY
from coordinator.solver import replan, solve
from coordinator.solver.incremental import grew
from coordinator.solver.windows import WINDOWS_ABOVE
from shared.costs import build_problem
from shared.generate import heterogeneous, random_robots, random_tasks
from shared.verify import verify

BASELINE_LIMIT_S = 600.0  # the single search's time limit per instance (child process, CPU and wall)
REFRESH = FULL_REFRESH_EVERY


def scale_instance(M: int, seed: int):
    """The heterogeneous bench's instance family (tests/bench/bench_solver.py): M // 3 robots of 3 classes."""
    return heterogeneous(M, max(6, M // 3), seed, rate=0.25)


def _baseline(M: int, seed: int, limit: float) -> dict | None:
    """Today's single search on the same instance, in a child process; None if it did not finish in time."""
    code = ("import json, sys, time\n"
            "from coordinator.solver import solve\n"
            "from shared.costs import build_problem\n"
            "from tests.bench.bench_replan import scale_instance\n"
            f"p = build_problem(*scale_instance({M}, {seed}), 0.0)\n"
            "c, w = time.process_time(), time.perf_counter()\n"
            "plan = solve(p, windows=False, check=False)\n"
            "print(json.dumps({'cpu': time.process_time() - c, 'wall': time.perf_counter() - w,"
            " 'robots': plan.robots_used, 'rejected': len(plan.rejected), 'distance': plan.total_distance}))\n")
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=limit, check=True)
    except subprocess.TimeoutExpired:
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def table_scale(cases, limit: float, log) -> tuple[list[str], list[str]]:
    lines = ["| tasks | seed | robots | windows CPU (ms) | wall (ms) | single search CPU (s) | speed-up | "
             "robots windows / single | rejected | distance gap, same fleet |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    missed = []
    for M, seed in cases:
        log(f"  scale: {M} tasks, seed {seed} ...")
        problem = build_problem(*scale_instance(M, seed), 0.0)
        c0, w0 = time.process_time(), time.perf_counter()
        plan = solve(problem, check=False)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        assert verify(plan, problem).ok
        base = _baseline(M, seed, limit)
        target = 0.6 if M <= 2000 else 5.0
        if cpu > target:
            missed.append(f"{M} tasks seed {seed}: {cpu:.2f} s CPU > {target:g} s")
        if base is None:
            lines.append(f"| {M} | {seed} | {len(problem.robots)} | {cpu * 1e3:.0f} | {wall * 1e3:.0f} | "
                         f"did not finish in {limit:.0f} s | > {limit / cpu:.0f}x | {plan.robots_used} / - | "
                         f"{len(plan.rejected)} / - | - |")
            continue
        same = plan.robots_used == base["robots"] and len(plan.rejected) == base["rejected"]
        gap = f"{(plan.total_distance / base['distance'] - 1) * 100:+.2f} %" if same else "(fleet differs)"
        if (len(plan.rejected), plan.robots_used) > (base["rejected"], base["robots"]):
            missed.append(f"{M} tasks seed {seed}: fleet {plan.robots_used} > {base['robots']}")
        elif same and plan.total_distance > base["distance"] * 1.01:
            missed.append(f"{M} tasks seed {seed}: distance {gap} > 1 %")
        lines.append(f"| {M} | {seed} | {len(problem.robots)} | {cpu * 1e3:.0f} | {wall * 1e3:.0f} | "
                     f"{base['cpu']:.1f} | {base['cpu'] / cpu:.0f}x | {plan.robots_used} / {base['robots']} | "
                     f"{len(plan.rejected)} / {base['rejected']} | {gap} |")
    return lines, missed


def stream(M: int, events: int, seed: int, classes: int, mix: dict[str, float], log):
    """Replay `events` Poisson events on M open tasks; per event: kind, replan CPU ms, wall ms, full CPU ms,
    robots and rejections (replan - full), distance drift (%, same fleet), and whether it was a refresh."""
    rng = np.random.default_rng(seed)
    if classes == 1:
        robots = random_robots(60, rng)
        pool = random_tasks(M + events + 1, rng, rate=0.5)
    else:
        robots, pool = heterogeneous(M + events + 1, max(6, M // 3), seed, rate=0.25)
    live, open_, nxt = list(robots), pool[:M], M
    previous = solve(build_problem(live, open_, 0.0))
    kinds, weights = list(mix), np.array(list(mix.values()))
    since, rows = 0, []
    for _ in range(events):
        kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
        if kind == "arrival":
            open_, nxt = open_ + [pool[nxt]], nxt + 1
        elif kind == "cancellation":
            k = int(rng.integers(len(open_)))
            open_ = open_[:k] + open_[k + 1:]
        else:  # a robot with work is lost
            busy = sorted(previous.chains)
            gone = busy[int(rng.integers(len(busy)))]
            live = [r for r in live if r.id != gone]
        problem = build_problem(live, open_, 0.0)
        c0, w0 = time.process_time(), time.perf_counter()
        inc = replan(problem, previous, check=False)
        cpu, wall = (time.process_time() - c0) * 1e3, (time.perf_counter() - w0) * 1e3
        assert verify(inc, problem).ok
        c0 = time.process_time()
        full = solve(problem, check=False)
        full_cpu = (time.process_time() - c0) * 1e3
        assert verify(full, problem).ok
        same = inc.robots_used == full.robots_used and len(inc.rejected) == len(full.rejected)
        drift = (inc.total_distance / full.total_distance - 1) * 100 if same else float("nan")
        since += 1
        refresh = since >= REFRESH or grew(inc, problem, previous)
        rows.append((kind, cpu, wall, full_cpu, inc.robots_used - full.robots_used,
                     len(inc.rejected) - len(full.rejected), drift, refresh, inc.robots_used - previous.robots_used))
        previous, since = (full, 0) if refresh else (inc, since)
    return rows


def table_stream(specs, log) -> tuple[list[str], list[str]]:
    lines = ["| open tasks | classes | event | events | replan CPU p50 / p99 (ms) | wall p50 / p99 (ms) | "
             "full solve CPU p50 (ms) | robots replan vs full: fewer / same / more | more than the plan before | "
             "more rejections | "
             "drift, same fleet: median / p90 / max | within 0.5 % |",
             "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    missed = []
    for M, classes, events, mix, target in specs:
        log(f"  stream: {M} open tasks, {classes} class(es), {events} events ...")
        rows = stream(M, events, 7, classes, mix, log)
        for kind in mix:
            rs = [r for r in rows if r[0] == kind]
            if not rs:
                continue
            cpu, wall = np.array([r[1] for r in rs]), np.array([r[2] for r in rs])
            d = np.array([r[6] for r in rs if r[6] == r[6]])
            fewer, more = sum(r[4] < 0 for r in rs), sum(r[4] > 0 for r in rs)
            within = f"{(d <= 0.5).mean() * 100:.0f} %" if len(d) else "-"
            ds = (f"{np.median(d):+.2f} % / {np.percentile(d, 90):+.2f} % / {d.max():+.2f} %" if len(d) else "-")
            lines.append(f"| {M} | {classes} | {kind} | {len(rs)} | {np.percentile(cpu, 50):.1f} / "
                         f"{np.percentile(cpu, 99):.1f} | {np.percentile(wall, 50):.1f} / "
                         f"{np.percentile(wall, 99):.1f} | "
                         f"{np.median([r[3] for r in rs]):.0f} | {fewer} / {len(rs) - fewer - more} / {more} | "
                         f"{sum(r[8] > 0 for r in rs)} | "
                         f"{sum(r[5] > 0 for r in rs)} | {ds} | {within} |")
            if kind == "arrival" and np.percentile(cpu, 99) > target:
                missed.append(f"{M} open tasks, {classes} class(es): arrival p99 {np.percentile(cpu, 99):.1f} ms "
                              f"> {target:g} ms")
            if kind == "arrival" and (more or (d > 0.5).any()):
                missed.append(f"{M} open tasks, {classes} class(es): {more} arrival(s) with more robots than the "
                              f"full solve, {int((d > 0.5).sum())} more than 0.5 % above its distance")
        refreshes = sum(r[7] for r in rows)
        lines.append(f"| {M} | {classes} | all | {len(rows)} | | | | | | | | {refreshes} refreshes |")
    return lines, missed


def tables(quick: bool, log, only: str | None = None) -> tuple[list[str], list[str]]:
    out = ["### Three robot classes at warehouse scale: windows beside the single search", "",
           f"Above {WINDOWS_ABOVE} tasks `solve` runs the heterogeneous label search window by window "
           "(coordinator/solver/windows.py); the single search is today's `solve(..., windows=False)` on the same "
           f"Problem, in a child process limited to {BASELINE_LIMIT_S:.0f} s. Instances as in the table above "
           "(M // 3 robots of the three classes, Poisson deliveries at 0.25 per s; sparse candidate matrices "
           "above 1000 tasks). Targets: 2000 tasks <= 0.6 s, 10,000 <= 5 s of CPU, fleet never above the "
           "single search's, distance within 1 % of it where the fleets are equal.", ""]
    cases = [(2000, 0)] if quick else [(2000, 0), (2000, 1), (2000, 2), (10000, 0)]
    if only == "stream":
        out, missed = [], []
    else:
        lines, missed = table_scale(cases, 120.0 if quick else BASELINE_LIMIT_S, log)
        out += lines
        if only == "scale":
            return out, missed
    out += ["", "### Incremental replans on a Poisson stream of events", "",
            "Each event is planned from the previous plan (`coordinator.solver.replan`: the windows around the "
            "change re-solved, the rest of the chains kept; with several classes, then every class solved exactly "
            "on the repaired labels and the shortest chains dissolved by insertion) and, beside it, from scratch "
            "(`solve`); drift is the "
            "replan's distance over the full solve's where both have the same fleet and rejections. The previous "
            f"plan of the next event is the replan, or the full solve on a refresh (every {REFRESH}th event, and "
            "after a replan that used more robots or rejected more than the plan before it, as the coordinator's "
            "rounds do). Arrivals are the next tasks of the stream; a cancellation removes an open task at "
            "random, a lost robot is one with work. \"More than the plan before\": replans that used more robots "
            "than the plan they started from (the coordinator checks those with a full solve at once). "
            "Targets: arrival p99 <= 50 ms at 400 heterogeneous tasks and <= 10 ms at 2000 tasks of one class; "
            "every arrival's plan with the full solve's fleet and within 0.5 % of its distance.", ""]
    n = 20 if quick else 200
    mix = {"arrival": 0.6, "cancellation": 0.3, "robot lost": 0.1}
    lines, missed2 = table_stream([(400, 3, n, mix, 50.0), (2000, 1, n // 2, {"arrival": 1.0}, 10.0)], log)
    out += lines
    missed += missed2
    out += ["", "Targets: " + ("all met." if not missed else "missed: " + "; ".join(missed) + ".")]
    return out, missed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.bench.bench_replan", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer instances and events (a smoke run)")
    ap.add_argument("--only", choices=("scale", "stream"),
                    help="only the first table (windows beside the single search) or only the second (replans on "
                         "a Poisson stream); default: both")
    args = ap.parse_args(argv)
    out, missed = tables(args.quick, lambda m: print(m, file=sys.stderr, flush=True), args.only)
    print("\n".join(out))
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
