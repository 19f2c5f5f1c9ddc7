"""Exact class solves: `solve_class` (one assignment, or the rolling horizon when large and sparse)
and `_Classes`, one Problem's per-class sub-problems solved on demand and memoised."""

from __future__ import annotations

from collections.abc import Iterable
from functools import cached_property
from typing import Literal, TypeAlias, overload

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import maximum_bipartite_matching

from coordinator.solver.assignment import (
    BoolArray,
    ClassSolution,
    ClassSolve,
    FloatArray,
    IntArray,
    Matrix,
    _solve_assignment,
    _take,
    _valid,
)
from coordinator.solver.horizon import HORIZON_ABOVE, solve_class_horizon
from coordinator.solver.params import SPARSE_ABOVE
from shared.costs import Problem

Score: TypeAlias = tuple[int, int, int, float]  # rejections, robots, woken robots, distance (rounded)


@overload
def solve_class(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                candidates: int | None = None, order: FloatArray | None = None,
                col_costs: Literal[False] = False) -> tuple[IntArray, float]: ...
@overload
def solve_class(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                candidates: int | None = None, order: FloatArray | None = None, *,
                col_costs: Literal[True]) -> tuple[IntArray, float, FloatArray]: ...
@overload
def solve_class(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                candidates: int | None = None, order: FloatArray | None = None,
                col_costs: bool = False) -> ClassSolve: ...
def solve_class(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                candidates: int | None = None, order: FloatArray | None = None,
                col_costs: bool = False) -> ClassSolve:
    """Assign each column (task) one predecessor row: a robot (rows 0..R-1) or a task row (R..R+K-1).

    `first` is [R, M]; `sub` is [K, M] with K = M (one class), or K = L*M (the paper's literal rows:
    block c holds "class c has just done task k"), dense or a sparse matrix of feasible entries only;
    row k (mod M) is task k's, never its own predecessor. Returns
    pred[M] (row index, or -1 = rejected) and the distance of the used entries (and, with
    col_costs=True, each column's used distance, 0 for rejected ones). A sparse `sub` is solved by
    sparse matching; a dense one by scipy's dense LSA up to SPARSE_ABOVE tasks, pruned above.

    Rejecting task k is modelled as k being its own predecessor (row R+k, column k) at a cost larger
    than any set of feasible entries. That uses up k's row, so no chain can hang off a rejected task,
    and a full assignment always exists. Robot rows carry `robot_weight` (in units of a bound on the
    total distance), so the optimum minimises rejections, then the weighted robot count, then distance:
    exact for one robot class. `candidates` and `order` (delivery times) prune a dense `sub` above
    SPARSE_ABOVE tasks (`_prune`); a sparse one-class `sub` above HORIZON_ABOVE tasks, sorted by
    delivery time, goes to the rolling horizon (`solve_class_horizon`) unless col_costs is asked for.
    """
    M = first.shape[1]
    if sp.issparse(sub) and M > HORIZON_ABOVE and sub.shape[0] == M and not col_costs:
        return solve_class_horizon(first, sub, kappa, robot_weight)
    return _solve_assignment(first, sub, kappa, robot_weight, candidates, order, col_costs)


def _class_solution(pred: IntArray, robot_rows: IntArray, task_cols: IntArray, dist: float) -> ClassSolution:
    """A solve's predecessor array (over `robot_rows` and the tasks `task_cols`) as chains in problem indices."""
    R = len(robot_rows)
    if len(pred) < 16:  # a loop is cheaper than the masks for a few tasks (the label search's sets)
        first_of: dict[int, int] = {}
        next_of: dict[int, int] = {}
        rejected: list[int] = []
        for jj, p in enumerate(pred):
            j = int(task_cols[jj])
            if p < 0:
                rejected.append(j)
            elif p < R:
                first_of[int(robot_rows[p])] = j
            else:
                next_of[int(task_cols[p - R])] = j
        return ClassSolution(first_of, next_of, rejected, dist)
    task_cols = np.asarray(task_cols)
    pred = np.asarray(pred)
    by_robot = (pred >= 0) & (pred < R)
    by_task = pred >= R
    # dicts in column order, as the loop fills them
    first_of = dict(zip(np.asarray(robot_rows)[pred[by_robot]].tolist(), task_cols[by_robot].tolist(), strict=False))
    next_of = dict(zip(task_cols[pred[by_task] - R].tolist(), task_cols[by_task].tolist(), strict=False))
    return ClassSolution(first_of, next_of, task_cols[pred < 0].tolist(), dist)

# --- the lexicographic objective over classes -----------------------------------------------------


class _Classes:
    """Per-class sub-problems of one Problem, solved on demand and memoised by task set.

    `free` marks robot rows that cost nothing to use: in a window of the rolling horizon
    (`windows.py`), a robot whose chain already holds earlier tasks is a row at the end of that chain
    (weight 0), so extending it is neither a new robot nor a woken one. The score counts only the
    other robots, and class covers count the chains that no free row can start."""

    def __init__(self, problem: Problem, robot_ok: BoolArray, weights: FloatArray, candidates: int | None,
                 free: BoolArray | None = None) -> None:
        self.p = problem
        self.cls = problem.robot_class_index()
        self.robot_ok = robot_ok  # robots that may be used
        self.weights = weights  # per robot: activation weight in units of the distance bound
        self.candidates = candidates
        self.free = free if free is not None and free.any() else None
        # per robot: 1 if using it counts as a robot in the score (0 for free rows)
        self.paid: IntArray = np.ones(len(problem.robots), dtype=np.int64) if self.free is None else (
            (~self.free).astype(np.int64))
        self.memo: dict[tuple[int, frozenset[int]], ClassSolution] = {}
        self.solves = 0  # LSA solves done
        self.evals = 0  # class solutions asked for (solves + memo hits)
        self._arcs: dict[int, Matrix] = {}
        self._dense_arcs: dict[int, BoolArray] = {}
        self.cover_memo: dict[tuple[int, frozenset[int]], int] = {}
        self.cover_solves = 0  # maximum matchings done
        self._free_arcs: dict[int, BoolArray] = {}

    @cached_property
    def due(self) -> FloatArray:
        """Delivery times per task (the pruning order), built on first use: few solves need them."""
        return np.array([t.delivery_time for t in self.p.tasks], dtype=float)

    def arcs(self, c: int) -> Matrix:
        """Class c's feasible subsequent arcs (k -> j) as a 0/1 matrix over all the problem's tasks."""
        a = self._arcs.get(c)
        if a is None:
            sub = self.p.subsequent[c]
            if sp.issparse(sub):
                coo = sp.coo_array(sub)
                ok = (coo.row != coo.col) & (coo.data < self.p.kappa)
                a = sp.csr_array((np.ones(int(ok.sum()), dtype=np.int8), (coo.row[ok], coo.col[ok])), shape=sub.shape)
            else:
                v = _valid(sub, self.p.kappa)
                np.fill_diagonal(v, False)
                a = sp.csr_array(v.astype(np.int8))
            self._arcs[c] = a
        return a

    def cover(self, c: int, tasks: frozenset[int]) -> int:
        """Fewest class-c chains that cover `tasks`: |tasks| - a maximum matching of the feasible arcs among
        them (the minimum path cover; chains may skip tasks since feasibility is pairwise in time). A lower
        bound on the class's robots in its exact solve, equal when robots are plentiful: a cheap screen."""
        key = (c, tasks)
        v = self.cover_memo.get(key)
        if v is None:
            if not tasks:
                v = 0
            elif self.free is not None and (self.free & self.robot_ok & (self.cls == c)).any():
                v = self._cover_from_free(c, tasks)
            else:
                # Latest tasks first: scipy's Hopcroft-Karp was up to 1000x slower on time-ascending
                # order for these interval-like graphs (measured: 0.2 ms vs 240 ms at 300 tasks).
                idx = np.fromiter(sorted(tasks, reverse=True), dtype=np.int64, count=len(tasks))
                dense = self._dense_arcs.get(c)
                if len(idx) <= 80 and dense is None and not sp.issparse(self.p.subsequent[c]):
                    dense = self._dense_arcs[c] = self.arcs(c).toarray().astype(bool)
                if len(idx) <= 80 and dense is not None:  # small sets: a dense slice is 3x cheaper
                    m = maximum_bipartite_matching(sp.csr_array(dense[np.ix_(idx, idx)]), perm_type="column")
                else:
                    m = maximum_bipartite_matching(self.arcs(c)[idx][:, idx], perm_type="column")
                v = len(idx) - int((m >= 0).sum())
            self.cover_solves += 1
            self.cover_memo[key] = v
        return v

    def _cover_from_free(self, c: int, tasks: frozenset[int]) -> int:
        """`cover` when class c has free rows: the chains left after a maximum matching of the arcs
        among `tasks` and from the free rows into them (a free row starts a chain at no cost)."""
        idx = np.fromiter(sorted(tasks, reverse=True), dtype=np.int64, count=len(tasks))
        G = self._free_arcs.get(c)
        if G is None:  # [tasks + free rows, tasks]: arcs among the tasks, then from the free rows
            free = np.nonzero(self.free & self.robot_ok & (self.cls == c))[0]  # type: ignore[operator]
            starts = _valid(self.p.first[free], self.p.kappa)
            sub = self.p.subsequent[c]
            arcs = self.arcs(c).toarray().astype(bool) if sp.issparse(sub) else self._dense_arc(c)
            G = self._free_arcs[c] = np.vstack([arcs, starts])
        M = len(self.p.tasks)
        rows = np.concatenate([idx, np.arange(M, G.shape[0])])
        m = maximum_bipartite_matching(_bool_csr(G[np.ix_(rows, idx)]), perm_type="column")
        return len(idx) - int((m >= 0).sum())

    def _dense_arc(self, c: int) -> BoolArray:
        """Class c's feasible arcs as a dense boolean matrix (a dense class matrix's)."""
        dense = self._dense_arcs.get(c)
        if dense is None:
            dense = self._dense_arcs[c] = self.arcs(c).toarray().astype(bool)
        return dense

    def solve(self, c: int, tasks: frozenset[int]) -> ClassSolution:
        """Class c's exact solve on `tasks` (problem indices), memoised."""
        self.evals += 1  # memo hits too: the search budget counts evaluations, so it always ends
        key = (c, tasks)
        s = self.memo.get(key)
        if s is None:
            s = self._solve(c, tasks)
            self.memo[key] = s
        return s

    def _solve(self, c: int, tasks: frozenset[int]) -> ClassSolution:
        rows = np.nonzero((self.cls == c) & self.robot_ok)[0]
        cols = np.array(sorted(tasks), dtype=np.int64)
        N, M = self.p.first.shape
        if len(rows) == N and len(cols) == M:  # every robot and task (sorted, distinct): no copy
            first = self.p.first
        else:
            first = self.p.first[np.ix_(rows, cols)] if len(cols) else np.zeros((len(rows), 0))
        sub = _take(self.p.subsequent[c], cols) if len(cols) else np.zeros((0, 0))
        pred, dist = solve_class(first, sub, self.p.kappa, self.weights[rows],
                                 self.candidates if len(cols) > SPARSE_ABOVE else None,
                                 self.due[cols] if len(cols) > SPARSE_ABOVE else None)
        self.solves += 1
        return _class_solution(pred, rows, cols, dist)

    def score_sets(self, sets: Iterable[Iterable[int]]) -> Score:
        """The score of task sets per class (solved exactly)."""
        return self.score([self.solve(c, frozenset(ts)) for c, ts in enumerate(sets)])

    def score(self, sols: list[ClassSolution]) -> Score:
        """The lexicographic score of class solutions: (rejections, robots, woken robots, distance)."""
        rest = self.p.is_rest()
        if self.free is None:
            woken = sum(1 for s in sols for i in s.first_of if rest[i])
            robots = sum(s.robots for s in sols)
        else:
            paid = self.paid
            woken = sum(1 for s in sols for i in s.first_of if rest[i] and paid[i])
            robots = sum(int(paid[i]) for s in sols for i in s.first_of)
        return (sum(len(s.rejected) for s in sols), robots, woken, round(sum(s.distance for s in sols), 9))


def _bool_csr(D: BoolArray) -> Matrix:
    """A dense boolean matrix as a CSR of ones (without scipy's COO route, which costs more here)."""
    r, c = np.nonzero(D)
    indptr = np.zeros(D.shape[0] + 1, dtype=np.int32)
    np.cumsum(np.bincount(r, minlength=D.shape[0]), out=indptr[1:])
    return sp.csr_array((np.ones(len(c), dtype=np.int8), c.astype(np.int32), indptr), shape=D.shape)


def _rejected_set(sols: Iterable[ClassSolution]) -> set[int]:
    return {j for s in sols for j in s.rejected}


def _entry_cost(problem: Problem, c: int, j: int, members: Iterable[int], robot_ok: BoolArray, cls: IntArray) -> float:
    """The cheapest feasible way into task j within class c: a class-c robot or a class-c task."""
    row = problem.first[(cls == c) & robot_ok, j]
    best = float(row[_valid(row, problem.kappa)].min(initial=np.inf))
    if members:
        ks = np.fromiter(members, dtype=np.int64)
        sub = problem.subsequent[c]
        if sp.issparse(sub):
            col = sp.csc_array(sub)[:, [j]].toarray().ravel()[ks]
            col = col[col > 0]
        else:
            col = sub[ks, j]
            col = col[_valid(col, problem.kappa)]
        if col.size:
            best = min(best, float(col.min()))
    return best
