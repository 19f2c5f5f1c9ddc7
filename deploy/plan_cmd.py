"""`jitfleet plan INSTANCE`: offline planning of one instance file."""

from __future__ import annotations

import argparse
import json
import sys

from coordinator.solver import METHODS, solve
from shared.errors import ValidationError
from shared.instance import load_instance
from shared.verify import PlanRejected, verify


def parse_args(argv):
    ap = argparse.ArgumentParser(
        prog="jitfleet plan",
        description="Plan one PJITD instance (JSON or TOML) and print each robot's chain of tasks. "
                    "Distances come from the instance's map (shortest paths on the grid inflated by each "
                    "robot's radius), from the open plane when it has no map, or from its explicit `costs`.")
    ap.add_argument("instance", help="instance file (.json or .toml)")
    ap.add_argument("--method", choices=METHODS, default="lexicographic",
                    help="lexicographic (default): fewest robots then least distance in one solve per class; "
                         "dream: the paper's Algorithm 1; milp: the exact integer program (slow)")
    ap.add_argument("--speed-factor", type=float, default=None,
                    help="plan with this fraction of each robot's maximum speed (default: the file's, else 1.0)")
    ap.add_argument("--json", action="store_true", help="print the plan as JSON")
    return ap.parse_args(argv)


def run(args) -> int:
    try:
        inst = load_instance(args.instance, args.speed_factor)
        problem = inst.problem()
        plan = solve(problem, args.method)
    except ValidationError as e:
        print(f"jitfleet plan: {e}", file=sys.stderr)
        return 2
    except PlanRejected as e:
        print(f"jitfleet plan: internal error, the solver's plan failed verification: {e}", file=sys.stderr)
        return 1
    times = verify(plan, problem).times
    if args.json:
        out = plan.to_dict()
        out["times"] = {t: times[t].to_dict() for t in sorted(times)}
        print(json.dumps(out, indent=1))
        return 0
    print(f"{inst.name}: {len(inst.tasks)} tasks, {len(inst.robots)} robots, method {plan.method}")
    for rid, chain in plan.chains.items():
        steps = ", ".join(f"{t}@{times[t].deliver:g}s" for t in chain)
        print(f"  {rid}: {steps}")
    for rej in plan.rejected:
        print(f"  rejected {rej.task}: {rej.reason}")
    print(f"robots used {plan.robots_used}, woken {plan.activated or 'none'}, resting {plan.rest or 'none'}")
    print(f"total distance {plan.total_distance:.3f} m, {plan.solves} solve(s), {plan.solve_ms:.2f} ms")
    return 0


def main(argv=None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))
