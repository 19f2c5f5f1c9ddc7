"""The random search behind the derandomised property tests (`make bench`; one section of tests/bench/README.md).

In CI (`make test`) every hypothesis test runs with one fixed seed (tests/conftest.py), so its examples are
the same on every run. Here they run with fresh seeds and more examples, and the heterogeneous solver-vs-MILP
comparison is sampled on its own to show the distribution its per-instance bounds come from.

    python -m tests.bench.bench_properties [--examples N] [--seed S] [--draws D]
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROPERTY_TESTS = [
    "tests/shared/test_verify_negative.py::test_every_random_corruption_of_a_valid_plan_is_rejected_with_its_message",
    "tests/coordinator/solver/test_masks.py",
    "tests/coordinator/solver/test_solver.py",
]


def gap_sample(draws: int, seed: int) -> list[dict]:
    """The distribution of test_heterogeneous_plans_never_orphan_and_stay_near_the_milp: seed 0-10000,
    8-30 tasks, 3-14 robots, rate 0.3; jitfleet's plan beside the MILP optimum."""
    from coordinator.solver import solve
    from shared.costs import build_problem
    from shared.generate import heterogeneous
    from shared.plan import RejectCode

    rng = random.Random(seed)
    out = []
    for _ in range(draws):
        s, n_tasks, n_robots = rng.randint(0, 10_000), rng.randint(8, 30), rng.randint(3, 14)
        robots, tasks = heterogeneous(n_tasks, n_robots, s, rate=0.3)
        problem = build_problem(robots, tasks, 0.0)
        plan, exact = solve(problem), solve(problem, "milp")
        ours = {r.task: r.code for r in plan.rejected}
        theirs = {r.task: r.code for r in exact.rejected}
        out.append({
            "saturated": n_robots < n_tasks / 4,
            "extra_rejected": len(ours) - len(theirs),
            "extra_not_busy": sum(1 for t, c in ours.items() if t not in theirs and c is not RejectCode.FLEET_BUSY),
            "extra_robots": plan.robots_used - exact.robots_used if len(ours) == len(theirs) else None,
            "gap": (plan.total_distance / exact.total_distance - 1) if (
                not ours and not theirs and plan.robots_used == exact.robots_used and exact.total_distance) else None,
        })
    return out


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--examples", type=int, default=100)
    ap.add_argument("--seed", type=int, default=None, help="hypothesis seed (default: a new one)")
    ap.add_argument("--draws", type=int, default=150,
                    help="instances in the gap sample (150: the sample the test cites)")
    args = ap.parse_args(argv)
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(2**31)
    print("## Property tests: the random search (`python -m tests.bench.bench_properties`)\n")
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--hypothesis-seed={seed}",
           "--hypothesis-profile=search", *PROPERTY_TESTS]
    env = {"JITFLEET_HYPOTHESIS_EXAMPLES": str(args.examples)}
    import os

    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, **env})
    last = res.stdout.strip().splitlines()[-1] if res.stdout.strip() else res.stderr[-500:]
    print(f"Hypothesis seed {seed}, up to {args.examples} examples per property test "
          f"(`{' '.join(cmd[2:])}` with JITFLEET_HYPOTHESIS_EXAMPLES={args.examples}): {last} "
          f"({time.perf_counter() - t0:.0f} s).\n")
    if res.returncode:
        print("```\n" + res.stdout[-4000:] + "\n```\n")
    t0 = time.perf_counter()
    sample = gap_sample(args.draws, 11)
    print(f"Heterogeneous plans beside the MILP: {args.draws} draws of the test's distribution "
          f"(python random.Random(11): seed 0-10000, 8-30 tasks, 3-14 robots), {time.perf_counter() - t0:.0f} s.\n")
    print("| regime | draws | extra rejections 0 / 1 / 2+ | extra ones not fleet_busy | extra robots at equal "
          "rejections 0 / 1 / 2+ | distance gap at the same fleet: median / p90 / max |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, sat in (("saturated (robots < tasks / 4)", True), ("enough robots", False)):
        rows = [r for r in sample if r["saturated"] is sat]
        ex = [r["extra_rejected"] for r in rows]
        rb = [r["extra_robots"] for r in rows if r["extra_robots"] is not None]
        gaps = [r["gap"] for r in rows if r["gap"] is not None]
        print(f"| {name} | {len(rows)} | {ex.count(0)} / {ex.count(1)} / {sum(1 for e in ex if e >= 2)} | "
              f"{sum(r['extra_not_busy'] for r in rows)} | {rb.count(0)} / {rb.count(1)} / "
              f"{sum(1 for e in rb if e >= 2)} | {_pct(gaps, 0.5):.2%} / {_pct(gaps, 0.9):.2%} / "
              f"{max(gaps, default=float('nan')):.2%} |")
    print(f"\nBelow the MILP (a broken optimum): {sum(1 for r in sample if r['extra_rejected'] < 0)} draws.")
    return res.returncode


if __name__ == "__main__":
    sys.exit(main())
