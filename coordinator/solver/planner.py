"""The public `solve`: a Problem to a verified Plan by one of METHODS."""

from __future__ import annotations

import time

import numpy as np

from coordinator.errors import SolveError
from coordinator.solver.assignment import BoolArray, ClassSolution, FloatArray, IntArray, _valid
from coordinator.solver.explanations import _busy, explain
from coordinator.solver.heterogeneous import _solve_consistent
from coordinator.solver.milp import solve_milp
from coordinator.solver.params import CANDIDATES, SEARCH_BUDGET
from shared.costs import Problem
from shared.model import Mode
from shared.plan import Plan, Rejection
from shared.verify import PlanRejected, verify

METHODS = ("lexicographic", "dream", "milp")


def _plan_from(problem: Problem, sols: list[ClassSolution], robot_ok: BoolArray, method: str,
               solves: int, t0: float, pre_rejected: list[Rejection]) -> Plan:
    """The Plan of class solutions (`t0`: perf_counter at the start, for solve_ms)."""
    tasks, robots = problem.tasks, problem.robots
    by_robot: dict[int, list[str]] = {}
    distance = 0.0
    rejected = list(pre_rejected)
    for s in sols:
        nxt = s.next_of
        for i, j in s.first_of.items():
            chain = [tasks[j].id]
            k = nxt.get(j)
            while k is not None:
                chain.append(tasks[k].id)
                k = nxt.get(k)
            by_robot[i] = chain
        distance += s.distance
        rejected += [_busy(problem, j, robot_ok) for j in s.rejected]
    chains = {robots[i].id: by_robot[i] for i in sorted(by_robot)}  # in robot order
    activated = [r.id for i, r in enumerate(robots) if i in by_robot and r.mode == Mode.REST]
    rest = [r.id for i, r in enumerate(robots) if i not in by_robot]
    return Plan(chains, activated, rest, rejected, distance, solves, (time.perf_counter() - t0) * 1e3, method)


def solve(problem: Problem, method: str = "lexicographic", *, candidates: int | None = CANDIDATES,
          budget: int = SEARCH_BUDGET, check: bool = True, time_limit: float = 600.0, windows: bool = True) -> Plan:
    """Plan `problem` with `method`; the plan is verified (PlanRejected if it fails) unless check=False.

    `budget` bounds the heterogeneous label search in class solves (deterministic: the same problem
    always gives the same plan, whatever the machine's load); `time_limit` bounds each MILP stage.
    `windows=False` keeps the heterogeneous search in one piece at every size (above WINDOWS_ABOVE
    tasks it goes window by window otherwise: the benchmark's baseline)."""
    if method not in METHODS:
        raise SolveError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    t0 = time.perf_counter()
    usable, weights, tasks, pre = _prepare(problem)

    if method == "milp":
        sols, solves, optimal = solve_milp(problem, usable, tasks, time_limit)
        plan = _plan_from(problem, sols, usable, method, solves, t0, pre)
        plan.notes.append("MILP optimal" if optimal else
                          f"MILP stopped at its {time_limit:g} s time limit: best plan found, not proven optimal")
    elif method == "lexicographic":
        sols, solves = _solve_consistent(problem, usable, weights, tasks, candidates, budget, windows)
        plan = _plan_from(problem, sols, usable, method, solves, t0, pre)
    else:
        plan = _dream(problem, usable, tasks, candidates, budget, t0, pre)
    if check:
        verdict = verify(plan, problem)
        if not verdict.ok:
            raise PlanRejected(verdict)
    return plan


def _prepare(problem: Problem) -> tuple[BoolArray, FloatArray, IntArray, list[Rejection]]:
    """What every method starts from: the usable robots, the lexicographic activation weights (a robot
    costs 1 bound, waking one a little more), the tasks some usable robot can do alone, and the
    explained rejections of the others."""
    M, N = len(problem.tasks), len(problem.robots)
    usable = np.array([r.mode != Mode.FAILED for r in problem.robots], dtype=bool)
    fv = _valid(problem.first, problem.kappa)
    if not usable.all():
        fv &= usable[:, None]
    alone = fv.any(axis=0) if N else np.zeros(M, dtype=bool)
    pre = [explain(problem, int(j), usable) for j in np.nonzero(~alone)[0]]
    weights = np.where(problem.is_rest(), 1.0 + 1.0 / (N + 1), 1.0)
    return usable, weights, np.nonzero(alone)[0], pre


def _dream(problem: Problem, usable: BoolArray, tasks: IntArray, candidates: int | None, budget: int, t0: float,
           pre: list[Rejection]) -> Plan:
    """Paper Algorithm 1 with class-consistent inner solves: active robots, then q woken ones."""
    rest = problem.is_rest()
    active = usable & ~rest
    zero: FloatArray = np.zeros(len(problem.robots))
    sols, solves = _solve_consistent(problem, active, zero, tasks, candidates, budget)
    infeasible = [j for s in sols for j in s.rejected]
    if infeasible:
        woken = np.zeros(len(problem.robots), dtype=bool)
        pool = usable & rest
        for j in infeasible:  # the nearest rest robot that can do it, one per infeasible task
            d = np.where(pool & ~woken & _valid(problem.first[:, j], problem.kappa), problem.first[:, j], np.inf)
            if np.isfinite(d.min(initial=np.inf)):
                woken[int(np.argmin(d))] = True
        if woken.any():
            sols, more = _solve_consistent(problem, active | woken, zero, tasks, candidates, budget)
            solves += more
            return _plan_from(problem, sols, active | woken, "dream", solves, t0, pre)
    return _plan_from(problem, sols, active, "dream", solves, t0, pre)
