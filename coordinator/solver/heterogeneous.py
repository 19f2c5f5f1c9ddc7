"""Class-consistent chains for a heterogeneous fleet: starting labels, the search schedule, and the
coverage lower bound."""

from __future__ import annotations

from typing import cast

import numpy as np

from coordinator.solver.assignment import BoolArray, ClassSolution, FloatArray, IntArray, _valid
from coordinator.solver.classsolve import _Classes
from coordinator.solver.eligibility import _eligible, _packings
from coordinator.solver.labelsearch import _LabelSearch
from coordinator.solver.lagrangians import _coverage_lagrangian, _distance_lagrangian, _lagrangian_sets
from coordinator.solver.params import CANDIDATES, SEARCH_BUDGET
from coordinator.solver.windows import WINDOWS_ABOVE, _solve_windows
from shared.costs import Problem
from shared.model import Mode

FLOW_LAGRANGE_MAX = 150  # the flow-Lagrangian start up to this many tasks (its LSA has L*M rows)
SEARCH_WORK = 60000  # the search budget is min(budget, max(100, SEARCH_WORK / tasks)) class solves
LAGRANGE_MAX_TASKS = 1500  # above this, labels start from the packings only (the relaxation is dense)
ILS_POLISH = 1  # cheap-move rounds after each perturbation
FLEET_COVERS = 400  # maximum matchings the fleet phase may spend
DESCEND_AFTER_DISTANCE = 40  # exact solves the descent may spend after the distance Lagrangian ...
DESCEND_WORK = 16000  # ... or this / tasks if more (small instances: solves are cheap, the search helps more)




def _solve_consistent(problem: Problem, robot_ok: BoolArray, weights: FloatArray, tasks: IntArray,
                      candidates: int | None, budget: int, windows: bool = True) -> tuple[list[ClassSolution], int]:
    """Class-consistent chains for `tasks` (problem indices) with the robots in `robot_ok`.

    Labels (which class does each task) start from the best of a few packings and the Lagrangian
    labels; the fleet phase lowers the robot count on class covers; the distance Lagrangian then
    relabels at that fleet; a local search improves the labels (`_LabelSearch.descend`), then
    iterated local search spends the rest of the budget: perturb a few flexible tasks (seeded, so the
    plan is reproducible), descend again, keep the result if it is better. After the distance
    Lagrangian the search gets DESCEND_AFTER_DISTANCE more solves (more on small instances).

    Above WINDOWS_ABOVE tasks (and with `windows`) the search runs window by window instead
    (windows.py): the same moves on small problems chained in delivery-time order.
    """
    L = len(problem.classes)
    K = _Classes(problem, robot_ok, weights, candidates)
    if L == 1 or len(tasks) == 0:
        return [K.solve(0, frozenset(np.asarray(tasks, dtype=np.int64).tolist()))] + [
            ClassSolution({}, {}, [], 0.0) for _ in range(L - 1)], K.solves
    if windows and len(tasks) > WINDOWS_ABOVE:
        return _solve_windows(problem, robot_ok, weights, tasks)
    elig = _eligible(problem, robot_ok)
    starts = _packings(problem, elig, tasks, robot_ok)
    if len(tasks) <= FLOW_LAGRANGE_MAX:
        lag, _ = _lagrangian_sets(problem, robot_ok, weights, elig, tasks, K)
        starts.append(cast(list[set[int]], lag))  # labels from its first iteration on (LAGRANGE_ITERS >= 1)
    if len(tasks) <= LAGRANGE_MAX_TASKS:
        known = [K.solve(c, frozenset(x)) for c, x in enumerate(min(starts, key=K.score_sets))]
        cover_labels, _, _ = _coverage_lagrangian(problem, robot_ok, weights, elig, tasks, K, known)
        starts.append(cast(list[set[int]], cover_labels))  # labels from its first iteration on (10 or more)
    search = _LabelSearch(problem, K, elig, tasks, robot_ok, min(starts, key=K.score_sets))
    search.reduce_fleet(FLEET_COVERS)
    search.polish()  # before the distance Lagrangian too: its tail exchanges merge chains, which frees robots
    budget = min(budget, max(100, SEARCH_WORK // len(tasks)))
    if len(tasks) <= LAGRANGE_MAX_TASKS:
        better = _distance_lagrangian(problem, robot_ok, weights, elig, K, search)
        if better is not None:
            search = _LabelSearch(problem, K, elig, tasks, robot_ok, better)
            search.polish()
        budget = min(budget, K.solves + max(DESCEND_AFTER_DISTANCE, DESCEND_WORK // len(tasks)))
    search.descend(budget)
    rng = np.random.default_rng(0)
    evals_cap = K.evals + 4 * budget  # memo hits cost no solve: cap the evaluations too, so this ends
    while K.solves < budget and K.evals < evals_cap and search.flexible:
        saved = search.snapshot()
        search.perturb(rng, min(len(search.flexible), 2 + int(rng.integers(3))))
        search.polish(ILS_POLISH)
        search.descend(budget)
        if not search.score < saved[3]:
            search.restore(saved)
    return search.sols, K.solves


def coverage_bound(problem: Problem, iters: int = 100) -> tuple[float, float]:
    """A lower bound on the lexicographic plan (all usable robots, activation weights as `solve`'s):
    (a bound on robot weights * unit + distance, the unit). With all robots active the optimum uses
    more than bound / unit - 1 robots, and at r robots at least bound - r * unit of distance. The
    coverage Lagrangian with `iters` steps aimed at `solve`'s own plan, halved when it stalls."""
    N = len(problem.robots)
    usable = np.array([r.mode != Mode.FAILED for r in problem.robots], dtype=bool)
    weights = np.where(problem.is_rest(), 1.0 + 1.0 / (N + 1), 1.0)
    tasks = np.nonzero((_valid(problem.first, problem.kappa) & usable[:, None]).any(axis=0))[0]
    known, _ = _solve_consistent(problem, usable, weights, tasks, CANDIDATES, SEARCH_BUDGET)
    K = _Classes(problem, usable, weights, None)
    _, lb, unit = _coverage_lagrangian(problem, usable, weights, _eligible(problem, usable), tasks, K,
                                       known, iters, stall=3)
    return lb, unit
