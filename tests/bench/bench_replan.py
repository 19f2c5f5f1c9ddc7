"""Heterogeneous fleets at warehouse scale and incremental replans: `python -m tests.bench.bench_replan
[--quick]` (also part of `python -m tests.bench.bench_solver`, hence of `make bench`).

Two tables, every figure measured in this run, side by side on the same instances:
1. three robot classes, 2000 and 10,000 open tasks: the windowed label search (coordinator/solver/
   windows.py, what `solve` runs above WINDOWS_ABOVE tasks) beside today's single search
   (`solve(..., windows=False)`) on the same Problem; the single search runs in a child process with a
   time limit, since at 10,000 tasks it may not finish;
2. a Poisson stream of events (arrivals, cancellations, lost robots; EVENT_RATE per second) replayed on
   400 open heterogeneous tasks and on 2000 open tasks of one class: each event is planned by `replan`
   from the previous plan and, for the comparison, by a full `solve`, under both of the coordinator's
   refresh policies side by side (`jitfleet coordinator --refresh`): `inline`, every REFRESH-th round
   solved from scratch in the round; `background`, every repaired round's problem solved from scratch
   beside the rounds and a round planned from it when it is better (`stream` says how it is replayed).
   Every plan passes the verifier.
With `--only lagrangian`, a third: `solve` with the distance Lagrangian's longer steps (what it runs) beside
its default steps alone, on instances of the same family.
Times are CPU seconds of this process (`time.process_time`), wall time beside them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from coordinator.rounds import FULL_REFRESH_EVERY, adopts
from coordinator.solver import replan, solve
from coordinator.solver.incremental import REPLAN_FULL_BELOW, grew, saves_robot
from coordinator.solver.incremental import plan_score as _score
from coordinator.solver.windows import WINDOWS_ABOVE
from shared.costs import build_problem
from shared.generate import heterogeneous, random_robots, random_tasks
from shared.verify import verify

BASELINE_LIMIT_S = 600.0  # the single search's time limit per instance (child process, CPU and wall)
REFRESH = FULL_REFRESH_EVERY
REFRESH_POLICIES = ("inline", "background")  # as coordinator --refresh
EVENT_RATE = 1.0  # events per wall second of the replayed stream: the background full solve's time to finish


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


def stream(M: int, events: int, seed: int, classes: int, mix: dict[str, float], log, refresh: str = "background"):
    """Replay `events` Poisson events (EVENT_RATE per wall second) on M open tasks as the coordinator's rounds
    plan them with `refresh` (REFRESH_POLICIES):
    - inline: every REFRESH-th round is solved from scratch in the round;
    - background: the full solve of each repaired round runs beside the rounds (coordinator/refresh.py: one
      at a time, the newest waiting problem next), taking its measured CPU time; when it finishes and beats
      the plan of its round (`adopts`), a round is planned from it and from the last plan, the better kept.
    Both: a repair that used more robots or rejected more than the plan before it, or one after a cancellation
    that likely keeps a robot a full solve would free (`saves_robot`), is checked with a full solve at once,
    the better kept. Per event: kind, replan CPU ms, wall ms, full CPU ms, the round's CPU ms
    (what the coordinator spends before it publishes), robots and rejections of the published plan minus the
    full solve's, its distance drift (%, same fleet), whether a full solve was adopted since the event
    before, the replan's robots minus the previous plan's, and whether the full solve of the instance before
    had fewer robots than the published plan (a refresh in time would have brought them), and whether the
    repair was checked with a full solve in the round, the CPU ms of the fleet probe (`saves_robot`) if it
    ran and its verdict (None: it did not run), and the repair's robots minus the full solve's. Also returns
    the CPU ms of each adopting round's replan.
    Not modelled: an adopting round's rows round (a request to every agent, ~50 ms of wall at 20 agents), and
    the child's wall time beyond its CPU time (it is niced: on a busy machine it takes longer)."""
    rng = np.random.default_rng(seed)
    gaps = np.random.default_rng(seed + 1).exponential(1.0 / EVENT_RATE, events)  # wall s before each event
    if classes == 1:
        robots = random_robots(60, rng)
        pool = random_tasks(M + events + 1, rng, rate=0.5)
    else:
        robots, pool = heterogeneous(M + events + 1, max(6, M // 3), seed, rate=0.25)
    live, open_, nxt = list(robots), pool[:M], M
    current = build_problem(live, open_, 0.0)
    previous = prev_full = solve(current)
    kinds, weights = list(mix), np.array(list(mix.values()))
    since, rows, t = 0, [], 0.0
    fulls: list = []  # per event: (full plan, its CPU s)
    sent: dict[int, tuple] = {}  # event -> the score of the plan its round published (background)
    job: tuple[int, float] | None = None  # (event, finish time) the background solver works on
    waiting: int | None = None
    refresh_cpu: list[float] = []  # CPU ms of each adopting round's replan from the background plan
    for e in range(events):
        t += gaps[e]
        adopted = False
        while job is not None and job[1] <= t:  # background solves finished before this event
            j, done = job
            job = None
            if adopts(_score(fulls[j][0]), sent[j]):  # a REFRESH round on the problem of that moment
                c0 = time.process_time()
                cand = replan(current, fulls[j][0], check=False)
                refresh_cpu.append((time.process_time() - c0) * 1e3)
                previous, adopted = _best(cand, previous), True
            if waiting is not None:
                job, waiting = (waiting, done + fulls[waiting][1]), None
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
        fulls.append((full, full_cpu / 1e3))
        # the coordinator's check (rounds.py): a repair that grew, or one after a cancellation that likely keeps
        # a robot a full solve frees, is checked with a full solve at once, the better kept
        check, probe_cpu, probed = grew(inc, problem, previous), 0.0, None
        if not check and kind == "cancellation" and len(problem.tasks) >= REPLAN_FULL_BELOW:
            c0 = time.process_time()
            check = probed = saves_robot(inc, problem)
            probe_cpu = (time.process_time() - c0) * 1e3
        published, round_cpu = (_best(full, inc), cpu + probe_cpu + full_cpu) if check else (inc, cpu + probe_cpu)
        if refresh == "inline":  # every REFRESH-th round solved from scratch, in the round
            since += 1
            if since >= REFRESH:
                published, round_cpu = full, full_cpu
            if since >= REFRESH or check:
                since, adopted = 0, True
        elif published is inc and len(problem.tasks) >= REPLAN_FULL_BELOW:  # a repaired round: to the solver
            sent[e] = _score(published)
            if job is None:
                job = (e, t + full_cpu / 1e3)
            else:
                waiting = e
        same = published.robots_used == full.robots_used and len(published.rejected) == len(full.rejected)
        drift = (published.total_distance / full.total_distance - 1) * 100 if same else float("nan")
        rows.append((kind, cpu, wall, full_cpu, round_cpu, published.robots_used - full.robots_used,
                     len(published.rejected) - len(full.rejected), drift, adopted,
                     inc.robots_used - previous.robots_used, prev_full.robots_used < published.robots_used, check,
                     probe_cpu, probed, inc.robots_used - full.robots_used))
        previous, prev_full, current = published, full, problem
    return rows, refresh_cpu


def _best(a, b):
    return a if _score(a) < _score(b) else b


def table_stream(specs, log, seed: int = 7) -> tuple[list[str], list[str]]:
    lines = ["| open tasks | classes | refresh | event | events | replan CPU p50 / p99 (ms) | wall p50 / p99 (ms) | "
             "round CPU p50 / p99 (ms) | full solve CPU p50 (ms) | robots published vs full: fewer / same / more | "
             "of the more: the full solve before had fewer | more than the plan before | more rejections | "
             "drift, same fleet: median / p90 / max | within 0.5 % |",
             "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    missed = []
    for M, classes, events, mix, target in specs:
        for refresh in REFRESH_POLICIES:
            log(f"  stream: {M} open tasks, {classes} class(es), {events} events, refresh {refresh} ...")
            rows, refresh_cpu = stream(M, events, seed, classes, mix, log, refresh)
            for kind in mix:
                rs = [r for r in rows if r[0] == kind]
                if not rs:
                    continue
                cpu, wall = np.array([r[1] for r in rs]), np.array([r[2] for r in rs])
                d = np.array([r[7] for r in rs if r[7] == r[7]])
                fewer, more = sum(r[5] < 0 for r in rs), sum(r[5] > 0 for r in rs)
                known = sum(r[5] > 0 and r[10] for r in rs)
                within = f"{(d <= 0.5).mean() * 100:.0f} %" if len(d) else "-"
                ds = (f"{np.median(d):+.2f} % / {np.percentile(d, 90):+.2f} % / {d.max():+.2f} %" if len(d) else "-")
                lines.append(f"| {M} | {classes} | {refresh} | {kind} | {len(rs)} | {np.percentile(cpu, 50):.1f} / "
                             f"{np.percentile(cpu, 99):.1f} | {np.percentile(wall, 50):.1f} / "
                             f"{np.percentile(wall, 99):.1f} | {np.percentile([r[4] for r in rs], 50):.0f} / "
                             f"{np.percentile([r[4] for r in rs], 99):.0f} | "
                             f"{np.median([r[3] for r in rs]):.0f} | {fewer} / {len(rs) - fewer - more} / {more} | "
                             f"{known} | {sum(r[9] > 0 for r in rs)} | "
                             f"{sum(r[6] > 0 for r in rs)} | {ds} | {within} |")
                if refresh != "background" or kind != "arrival":
                    continue
                if np.percentile(cpu, 99) > target:
                    missed.append(f"{M} open tasks, {classes} class(es): arrival p99 {np.percentile(cpu, 99):.1f} ms "
                                  f"> {target:g} ms")
                if more or (d > 0.5).any():
                    missed.append(f"{M} open tasks, {classes} class(es): {more} arrival(s) with more robots than the "
                                  f"full solve, {int((d > 0.5).sum())} more than 0.5 % above its distance")
            adopted = sum(r[8] for r in rows)
            if refresh == "inline":
                what = f"{adopted} full solves in the rounds"
            else:
                what = (f"{adopted} background full solves adopted"
                        + (f" (their rounds' replan CPU p50 {np.median(refresh_cpu):.0f} ms)" if refresh_cpu else ""))
            lines.append(f"| {M} | {classes} | {refresh} | all | {len(rows)} | | | | | | | | | | {what} |")
    return lines, missed


SEEDS = (7, 1, 2, 3, 11)  # the streams of `--only seeds`: the README's (7) and four more


def table_seeds(seeds, log, M: int = 400, events: int = 200) -> list[str]:
    """The background policy's heterogeneous stream (`stream`, 3 classes) at several seeds: the arrival targets
    per seed, and the fleet probe after cancellations: how often it said yes, how often that was right (the
    full solve had fewer robots than the repair), and the cancellations where it said no and the full solve
    had fewer (missed)."""
    lines = ["| seed | arrivals | with a robot more than the full solve | above 0.5 % | max drift | cancellations | "
             "probe: yes / of them right / missed | cancellation round CPU p50 / p99 (ms) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    mix = {"arrival": 0.6, "cancellation": 0.3, "robot lost": 0.1}
    for seed in seeds:
        log(f"  seeds: {M} open tasks, seed {seed}, {events} events, refresh background ...")
        rows, _ = stream(M, events, seed, 3, mix, log, "background")
        arr = [r for r in rows if r[0] == "arrival"]
        d = np.array([r[7] for r in arr if r[7] == r[7]])
        can = [r for r in rows if r[0] == "cancellation"]
        yes = [r for r in can if r[13]]
        right = sum(r[14] > 0 for r in yes)
        missed = sum(r[14] > 0 for r in can if r[13] is False)
        rc = [r[4] for r in can] or [0.0]
        lines.append(f"| {seed} | {len(arr)} | {sum(r[5] > 0 for r in arr)} | {int((d > 0.5).sum())} | "
                     f"{(f'{d.max():+.2f} %' if len(d) else '-')} | {len(can)} | {len(yes)} / {right} / {missed} | "
                     f"{np.percentile(rc, 50):.0f} / {np.percentile(rc, 99):.0f} |")
    return lines


def table_extend(cases, log) -> list[str]:
    """The distance Lagrangian with its longer steps (lagrangians.DISTANCE_EXTEND, what `solve` runs) beside
    its default steps alone (DISTANCE_EXTEND = 1), on the same instances (`scale_instance`); every plan verified."""
    from coordinator.solver import lagrangians

    lines = ["| tasks | instances (seeds) | plans that differ | distance where they differ, longer vs default | "
             "fleet or rejections differ | CPU, longer / default |", "|---:|---:|---:|---|---:|---:|"]
    extend = lagrangians.DISTANCE_EXTEND
    for M, seeds in cases:
        gains, fleet, cpu = [], 0, [0.0, 0.0]
        for seed in seeds:
            log(f"  distance Lagrangian steps: {M} tasks, seed {seed} ...")
            problem = build_problem(*scale_instance(M, seed), 0.0)
            scores = []
            for k, x in enumerate((1, extend)):
                lagrangians.DISTANCE_EXTEND = x
                try:
                    c0 = time.process_time()
                    scores.append(_score(solve(problem)))  # verified (check=True)
                    cpu[k] += time.process_time() - c0
                finally:
                    lagrangians.DISTANCE_EXTEND = extend
            a, b = scores
            if a[:3] != b[:3]:
                fleet += 1
            elif a != b:
                gains.append((b[3] / a[3] - 1) * 100)
        shown = ", ".join(f"{g:+.2f} %" for g in gains) or "-"
        lines.append(f"| {M} | {len(seeds)} ({seeds[0]}-{seeds[-1]}) | {len(gains) + fleet} | {shown} | {fleet} | "
                     f"{cpu[1] / cpu[0]:.2f} |")
    return lines


def tables(quick: bool, log, only: str | None = None, seed: int = 7) -> tuple[list[str], list[str]]:
    out = ["### Three robot classes at warehouse scale: windows beside the single search", "",
           f"Above {WINDOWS_ABOVE} tasks `solve` runs the heterogeneous label search window by window "
           "(coordinator/solver/windows.py); the single search is today's `solve(..., windows=False)` on the same "
           f"Problem, in a child process limited to {BASELINE_LIMIT_S:.0f} s. Instances as in the table above "
           "(M // 3 robots of the three classes, Poisson deliveries at 0.25 per s; sparse candidate matrices "
           "above 1000 tasks). Targets: 2000 tasks <= 0.6 s, 10,000 <= 5 s of CPU, fleet never above the "
           "single search's, distance within 1 % of it where the fleets are equal.", ""]
    cases = [(2000, 0)] if quick else [(2000, 0), (2000, 1), (2000, 2), (10000, 0)]
    if only == "lagrangian":
        return ["### The distance Lagrangian's longer steps beside its default steps", "",
                "`solve` on instances of the bench's heterogeneous family (`scale_instance`: M // 3 robots of three "
                "classes, Poisson deliveries at 0.25 per s), with the distance Lagrangian's steps going on while it "
                "has found no better labels (up to `lagrangians.DISTANCE_EXTEND` times its default steps) and with "
                "its default steps alone; CPU summed over the instances.", ""] + table_extend(
                    [(240, [0, 1])] if quick else [(240, list(range(12))), (300, list(range(12))),
                                                   (400, list(range(4)))], log), []
    if only == "seeds":
        return ["### The background policy's stream at more seeds", "",
                "The 400-task heterogeneous stream of the table below (`stream`, refresh background) at seeds "
                f"{', '.join(map(str, SEEDS[:2 if quick else None]))}. The fleet probe runs after a cancellation "
                "unless the repair grew; \"right\": the full solve of that instance had fewer robots than the "
                "repair; \"missed\": it had, and the probe said no.", ""] + table_seeds(
                    SEEDS[:2] if quick else SEEDS, log, 130 if quick else 400, 20 if quick else 200), []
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
            "(`solve`). Events come at 1 per s (Poisson). Two refresh policies side by side, as "
            f"`jitfleet coordinator --refresh`: `inline`, every {REFRESH}th round is solved from scratch in the "
            "round; `background`, the full solve of every repaired round runs beside the rounds (one at a time, "
            "the newest waiting problem next, each taking its measured CPU time) and, when it finishes and beats "
            "its round's plan, a round is planned from it and from the last plan, the better kept. In both, a "
            "repair that used more robots or rejected more than the plan before it, or one after a cancellation "
            "that the fleet probe (`saves_robot`) says keeps a robot a full solve would free, is checked with a "
            "full solve at once, the better kept (the probe's CPU is in the round's). The published plan is "
            "compared with the full solve of the same instance: "
            "drift is its distance over the full solve's where both have the same fleet and rejections. Round "
            "CPU = what the coordinator spends before it publishes. Arrivals are the next tasks of the stream; a "
            "cancellation removes an open task at random, a lost robot is one with work. \"More than the plan "
            "before\": replans that used more robots than the plan they started from. "
            "Targets (the background policy, the default): arrival p99 <= 50 ms at 400 heterogeneous tasks and "
            "<= 10 ms at 2000 tasks of one class; "
            "every arrival's plan with the full solve's fleet and within 0.5 % of its distance.", ""]
    n = 20 if quick else 200
    mix = {"arrival": 0.6, "cancellation": 0.3, "robot lost": 0.1}
    lines, missed2 = table_stream([(400, 3, n, mix, 50.0), (2000, 1, n // 2, {"arrival": 1.0}, 10.0)], log, seed)
    out += lines
    missed += missed2
    out += ["", "Targets: " + ("all met." if not missed else "missed: " + "; ".join(missed) + ".")]
    return out, missed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.bench.bench_replan", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer instances and events (a smoke run)")
    ap.add_argument("--seed", type=int, default=7,
                    help="the replayed stream's seed (instances, events and their gaps; default 7, the README's)")
    ap.add_argument("--only", choices=("scale", "stream", "lagrangian", "seeds"),
                    help="only the first table (windows beside the single search), only the second (replans on "
                         "a Poisson stream), only the distance Lagrangian's longer steps beside its default "
                         "ones, or only the background policy's stream at seeds "
                         f"{', '.join(map(str, SEEDS))} (~20 min); default: the first two")
    args = ap.parse_args(argv)
    out, missed = tables(args.quick, lambda m: print(m, file=sys.stderr, flush=True), args.only, args.seed)
    print("\n".join(out))
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
