"""Planning-core benchmark: `python -m tests.bench.bench_solver [--quick]` (also run by `make bench`).

Three tables, every figure measured in this run, each comparison side by side on the same instance:
1. one robot class, 10 ... 10,000 tasks: jitfleet's solve beside a dense scipy linear_sum_assignment
   of the same (robots + tasks) x tasks matrix, with fleet size and cost gap;
2. three robot classes: jitfleet's class-consistent lexicographic solver beside the exact MILP
   (scipy.optimize.milp / HiGHS), and the tasks the paper's literal rows would orphan;
3. adding one task to a 500-task problem on a 150k-cell map: distance work per robot class with
   cached distance fields;
4. and tests/bench/bench_replan.py's: three classes at 2000 and 10,000 tasks (the windowed search beside
   today's single one), and incremental replans on a Poisson stream of events.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
from scipy.optimize import linear_sum_assignment

from coordinator.solver import coverage_bound, literal_orphans, solve
from coordinator.solver.horizon import HORIZON_ABOVE, HORIZON_BLOCK
from shared.costs import DENSE_LIMIT, build_problem, task_legs
from shared.generate import heterogeneous, random_tasks
from shared.maps import OccupancyMap
from shared.model import Robot, Task
from shared.paths import FieldCache, GridPaths
from tests.bench import bench_replan

MILP_LIMIT_S = 120.0  # per MILP stage; a row says so when the limit was hit
PAPER_MS = {10: 0.0481, 20: 0.1283, 50: 0.8929, 100: 4.9230, 200: 31.5588, 500: 408.9476}


def one_class(M: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    n_robots = 60
    robots = [Robot(f"R{i}", (float(x), float(y)), 1.0) for i, (x, y) in enumerate(rng.uniform(0, 40, (n_robots, 2)))]
    tasks = random_tasks(M, rng, rate=0.5)
    return robots, tasks


def dense_lsa(problem):
    """The paper's formulation as one dense rectangular LSA, with the same lexicographic weights."""
    t0 = time.perf_counter()  # timed like jitfleet's solve: from the matrices to the assignment
    first, sub, kappa = problem.first, problem.subsequent[0], problem.kappa
    R, M = first.shape
    fv = np.isfinite(first) & (first < kappa)
    sv = np.isfinite(sub) & (sub < kappa)
    np.fill_diagonal(sv, False)
    bound = float(np.maximum(np.where(fv, first, 0).max(0), np.where(sv, sub, 0).max(0)).sum()) + 1
    reject = 2 * bound * (R + 1)
    C = np.full((R + M, M), np.inf)
    C[:R][fv] = (first + bound)[fv]
    C[R:][sv] = sub[sv]
    C[R + np.arange(M), np.arange(M)] = reject
    rows, cols = linear_sum_assignment(C)
    ms = (time.perf_counter() - t0) * 1e3
    used = C[rows, cols]
    rejected = int((rows == R + cols).sum())
    robots = int((rows < R).sum())
    dist = float(used[rows != R + cols].sum() - bound * robots)
    return ms, robots, rejected, dist


def timed(fn, repeat):
    out, times = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return out, statistics.median(times)


def table_scaling(sizes, dense_max: int, log) -> list[str]:
    lines = ["| tasks | paper i7-8700 (ms) | jitfleet build (ms) | jitfleet solve (ms) | dense build (ms) "
             "| dense scipy LSA (ms) | solve speed-up | robots jitfleet / dense | rejected | cost gap vs dense "
             "| jitfleet method |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for M in sizes:
        log(f"  one class, {M} tasks ...")
        robots, tasks = one_class(M)
        t0 = time.perf_counter()
        problem = build_problem(robots, tasks, 0.0)  # jitfleet's own choice: dense, or sparse candidates
        build_ms = (time.perf_counter() - t0) * 1e3
        repeat = 5 if M <= 500 else 1
        ms = statistics.median(solve(problem, check=False).solve_ms for _ in range(repeat))
        plan = solve(problem)  # and once verified, as the coordinator does
        how = ("dense LSA" if M <= DENSE_LIMIT else "sparse candidates" if M <= HORIZON_ABOVE
               else f"rolling horizon ({HORIZON_BLOCK}-task windows)")
        if M <= dense_max:
            t0 = time.perf_counter()
            dense = build_problem(robots, tasks, 0.0, sparse=False)
            dbuild = (time.perf_counter() - t0) * 1e3
            (dms, drob, drej, ddist), _ = timed(lambda: dense_lsa(dense), 1 if M > 500 else 3)
            dms = statistics.median(dense_lsa(dense)[0] for _ in range(repeat))
            gap = (plan.total_distance / ddist - 1) * 100 if ddist else 0.0
            lines.append(f"| {M} | {PAPER_MS.get(M, '')} | {build_ms:.1f} | {ms:.2f} | {dbuild:.1f} | {dms:.2f} | "
                         f"{dms / ms:.1f}x | {plan.robots_used} / {drob} | {len(plan.rejected)} / {drej} | "
                         f"{gap:+.3f} % | {how} |")
        else:
            lines.append(f"| {M} | | {build_ms:.1f} | {ms:.2f} | - | not run ({M}x{M} dense matrices) | | "
                         f"{plan.robots_used} / - | {len(plan.rejected)} / - | - | {how} |")
    return lines


def table_heterogeneous(sizes, seeds, log) -> list[str]:
    """`seeds` maps a size to its seeds. jitfleet's time is the median of three solves (the plan is
    deterministic); the MILP runs once, in this run. The bound is the coverage Lagrangian's
    (`coverage_bound`, 100 subgradient steps): robots > bound - 1 (a plan's distance is below one
    robot unit), so at least floor(bound)."""
    top, verdict = max(sizes), []
    lines = ["| tasks | seed | robots | jitfleet (ms) | MILP (ms) | speed-up | robots jitfleet / MILP "
             "| rejected jitfleet / MILP | distance gap | coverage Lagrangian: robots >= (bound) "
             "| literal rows: orphaned tasks |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for M in sizes:
        for seed in seeds[M]:
            n_robots = max(6, M // 3)
            log(f"  three classes, {M} tasks, seed {seed} ...")
            robots, tasks = heterogeneous(M, n_robots, seed, rate=0.25)
            problem = build_problem(robots, tasks, 0.0)
            fast = solve(problem)
            ms = statistics.median([fast.solve_ms] + [solve(problem, check=False).solve_ms for _ in range(2)])
            exact = solve(problem, "milp", time_limit=MILP_LIMIT_S)
            lb, unit = coverage_bound(problem)
            same = fast.robots_used == exact.robots_used and len(fast.rejected) == len(exact.rejected)
            gap = f"{(fast.total_distance / exact.total_distance - 1) * 100:+.2f} %" if same else "(fleet differs)"
            lines.append(f"| {M} | {seed} | {n_robots} | {ms:.1f} | {exact.solve_ms:.0f} | "
                         f"{exact.solve_ms / ms:.0f}x | {fast.robots_used} / {exact.robots_used} | "
                         f"{len(fast.rejected)} / {len(exact.rejected)} | {gap} | "
                         f">= {int(np.floor(lb / unit + 1e-9))} ({lb / unit:.2f}) | {literal_orphans(problem)} |"
                         + ("" if exact.notes == ["MILP optimal"] else " MILP hit its time limit |"))
            if M == top:
                verdict.append((seed, same, same and fast.total_distance <= exact.total_distance * 1.01,
                                exact.solve_ms / ms >= 100))
    if verdict:
        says = lambda k: ", ".join(f"seed {v[0]}: {'met' if v[k] else 'missed'}" for v in verdict)
        lines += ["", f"Targets at {top} tasks: same fleet and rejections as the MILP: {says(1)}; "
                      f"distance <= 1 % above it: {says(2)}; >= 100x faster: {says(3)}."]
    return lines


def table_gap_distribution(n: int, log) -> list[str]:
    """Random small heterogeneous instances in two regimes, each beside the MILP optimum."""
    rng = np.random.default_rng(2026)
    lines = ["| regime | instances | extra rejections (0 / 1 / 2+) | extra robots, same rejections (0 / 1 / 2+) "
             "| distance gap, same fleet: median / p90 / max |",
             "|---|---:|---:|---:|---:|"]
    for regime, (lo, hi) in (("saturated (3-5 robots)", (3, 6)), ("enough robots (8-14)", (8, 15))):
        log(f"  gap distribution, {regime} ...")
        rej, rob, gaps = np.zeros(3, int), np.zeros(3, int), []
        for _ in range(n):
            seed, M, R = int(rng.integers(10_000)), int(rng.integers(8, 31)), int(rng.integers(lo, hi))
            robots, tasks = heterogeneous(M, R, seed, rate=0.3)
            problem = build_problem(robots, tasks, 0.0)
            fast, exact = solve(problem), solve(problem, "milp", time_limit=MILP_LIMIT_S)
            extra = len(fast.rejected) - len(exact.rejected)
            rej[min(extra, 2)] += 1
            if extra == 0:
                rob[min(fast.robots_used - exact.robots_used, 2)] += 1
                if not fast.rejected and fast.robots_used == exact.robots_used:
                    gaps.append((fast.total_distance / exact.total_distance - 1) * 100)
        g = (f"{np.median(gaps):.2f} % / {np.percentile(gaps, 90):.2f} % / {max(gaps):.2f} %" if gaps else "-")
        lines.append(f"| {regime} | {n} | {' / '.join(map(str, rej))} | {' / '.join(map(str, rob))} | {g} |")
    return lines


def warehouse_150k() -> OccupancyMap:
    """50 m x 30 m at 0.1 m (150,000 cells): shelf rows with aisles, like the bundled map but larger."""
    occ = np.zeros((300, 500), dtype=bool)
    occ[:2, :] = occ[-2:, :] = True
    occ[:, :2] = occ[:, -2:] = True
    for y in range(50, 260, 30):
        occ[y:y + 10, 80:240] = True
        occ[y:y + 10, 260:420] = True
    return OccupancyMap(occ, 0.1, name="bench150k")


def table_incremental(log) -> list[str]:
    log("  incremental: 500 tasks on a 150k-cell map ...")
    omap = warehouse_150k()
    rng = np.random.default_rng(7)
    cache = FieldCache()
    g = GridPaths(omap, 0.3, cache)
    free = np.argwhere(~omap.inflated(0.3))
    pick = lambda n: [omap.center_of(int(r), int(c)) for r, c in free[rng.integers(len(free), size=n)]]
    stations = pick(12)  # packing stations: deliveries go there
    P = pick(500)
    D = [stations[i] for i in rng.integers(len(stations), size=500)]
    robots = pick(10)
    t0 = time.perf_counter()
    g.matrix(D, P)  # rows of the existing problem: one field per distinct delivery point
    g.matrix(robots, P)
    build_ms = (time.perf_counter() - t0) * 1e3

    def add(p_new, d_new):
        t = time.perf_counter()
        g.matrix(D, [p_new])  # column: every existing task's delivery -> the new pick-up (cached fields)
        g.matrix(robots, [p_new])  # first-task entries of the class's robots (cached fields)
        task_legs([Task("new", p_new, d_new, 0.0)], g)  # its own leg, as the cost builder reads it (D's field)
        g.distances(d_new, P)  # its row: its delivery -> every pick-up (the same field)
        return (time.perf_counter() - t) * 1e3

    station_ms = statistics.median(add(p, stations[k % len(stations)]) for k, p in enumerate(pick(20)))
    new_ms = statistics.median(add(p, d) for p, d in zip(pick(10), pick(10)))
    cold = GridPaths(omap, 0.3, FieldCache())  # an empty cache: every field is computed
    t = time.perf_counter()
    for n in rng.integers(cold.n_nodes, size=5):
        cold.field_of_node(int(n))
    field_ms = (time.perf_counter() - t) * 1e3 / 5
    return [
        "| map | free nodes | fields for the 500-task problem | add a task, delivery at a packing station "
        "| add a task, delivery at a new point | one new distance field |",
        "|---|---:|---:|---:|---:|---:|",
        f"| 500 x 300 cells (150,000) | {g.n_nodes} | {build_ms:.0f} ms | {station_ms:.2f} ms | {new_ms:.1f} ms "
        f"| {field_ms:.1f} ms |",
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.bench.bench_solver", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    args = ap.parse_args(argv)
    log = lambda m: print(m, file=sys.stderr, flush=True)
    if args.quick:
        sizes, dense_max, het, seeds = [10, 100, 500, 3500], 500, [50], {50: [0]}
    else:
        sizes, dense_max, het = [10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000], 2000, [50, 100, 200, 400]
        seeds = {50: [0, 1], 100: [0, 1], 200: [0, 1, 2, 3], 400: [0, 1, 2, 3]}
    out = ["## Planning core (`python -m tests.bench.bench_solver`)", "",
           "### One robot class: jitfleet beside dense scipy on the same instance", "",
           "60 identical robots (1 m/s) on a 40 m x 25 m plane, Poisson deliveries at 0.5 per s, each due "
           "30-120 s after it appears. Solve times exclude matrix building and verification; the paper's "
           "column is its Table (i7-8700, literal formulation).", ""]
    out += table_scaling(sizes, dense_max, log)
    out += ["", "### Three robot classes: class-consistent lexicographic beside the exact MILP", "",
            "Classes (speed, radius, skills): (1.0, 0.30, -), (0.7, 0.45, heavy), (1.3, 0.25, cold); 40 % of "
            "tasks need a skill. Distance gap only where both plans have the same fleet and rejections.", ""]
    out += table_heterogeneous(het, seeds, log)
    out += ["", "Gap distribution: random instances of 8-30 tasks, 3 classes, beside the MILP optimum.", ""]
    out += table_gap_distribution(20 if args.quick else 100, log)
    out += ["", "### Adding one task with cached distance fields (per robot class)", ""]
    out += table_incremental(log)
    out += [""]
    more, missed = bench_replan.tables(args.quick, log)
    out += more
    print("\n".join(out))
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
