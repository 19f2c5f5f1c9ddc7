"""PJITD solvers: pure functions over a `Problem`'s matrices (no transport, physics or storage).

Methods
- `lexicographic` (default): one assignment per robot class with an activation weight on every robot
  row (and a larger one on rest robots): fewest rejections, then fewest robots, then fewest woken
  robots, then least distance.
- `dream`: the paper's Algorithm 1: solve with the active robots, count the kappa assignments, wake that
  many rest robots nearest to those pick-ups, solve again, rest the robots left without work.
- `milp`: the exact integer program with per-class flow conservation (scipy.optimize.milp / HiGHS), in
  two stages (robots, then distance): the certificate for heterogeneous fleets.

Heterogeneous fleets. The paper's literal rows, one subsequent row per (class, task) in one assignment,
let a class-B row follow a task that a class-A robot executes, which orphans tasks
(`literal_orphans` measures it). Here every chain is built inside one class: tasks are labelled with a
class, each class is solved exactly on its own tasks (one assignment), and the labels are searched:
- starts: simple packings, the flow-Lagrangian labels (small instances) and the coverage Lagrangian
  (`_coverage_lagrangian`: a price per flexible task decouples the classes into exact assignments;
  labels recovered by class priority orders and ranked by class covers, i.e. minimum path covers
  from maximum matchings, ~20x cheaper than an assignment); it also gives a lower bound
  (`coverage_bound`);
- at the fleet found, the distance Lagrangian (`_distance_lagrangian`): coverage and the fleet size
  priced in distance units, the classes decoupled into sparse matchings; its labels close most of
  what the moves below leave (at 400 tasks 3-5 % above the MILP before it, 0.4-0.6 % with it);
- cheap moves priced from the matrices and confirmed by exact class solves: fleet-reducing moves and
  ejections on the covers, relocation by cheapest insertion, and tail exchanges between chains of
  different classes (2-opt* across classes, which also merges two chains);
- an exact descent (moves ranked by their priced change) and a seeded iterated local search, within
  a budget of class solves, so the plan is deterministic.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import maximum_bipartite_matching, min_weight_full_bipartite_matching

from shared.costs import Problem
from shared.model import Mode
from shared.plan import Plan, RejectCode, Rejection
from shared.verify import PlanRejected, verify

METHODS = ("lexicographic", "dream", "milp")
SPARSE_ABOVE = 1000  # tasks in one class solve above which candidate edges are pruned
FLOW_LAGRANGE_MAX = 150  # the flow-Lagrangian start up to this many tasks (its LSA has L*M rows)
SEARCH_WORK = 60000  # the search budget is min(budget, max(100, SEARCH_WORK / tasks)) class solves
LAGRANGE_ITERS = 12  # subgradient iterations of the Lagrangian labelling
LAGRANGE_MAX_TASKS = 1500  # above this, labels start from the packings only (the relaxation is dense)
SEARCH_BUDGET = 400  # class solves the heterogeneous label search may spend
HORIZON_ABOVE = 1500  # sparse class solves above this many tasks use the rolling horizon
HORIZON_BLOCK = 1000  # tasks per window of the rolling horizon (sparse, time-sorted problems)
HORIZON_OVERLAP = 0  # tasks at the end of a window re-solved by the next one
SWAP_WINDOW = 6  # swap partners tried per task, nearest in delivery time
EXCHANGE_ROUNDS = 3  # passes of the tail exchange over all pairs of chains of different classes
RELOCATE_REPEAT = 30  # relocations, each followed by exact solves of the changed classes
RELOCATE_ROUNDS = 2  # passes of the cheap relocation over the flexible tasks
COVER_WORK = 4000  # coverage Lagrangian: iterations = this / tasks, clipped to 10..20 (each is one LSA per class)
ILS_POLISH = 1  # cheap-move rounds after each perturbation
COVER_CANDIDATES = 8  # labellings with the fewest chains that the coverage Lagrangian solves exactly
COVER_SCREEN_MIN = 100  # flexible tasks above which chain dissolves are screened by covers (below, a solve is cheaper)
FLEET_WINDOW = 8  # ejection partners tried per task in the fleet phase, each side in delivery time
FLEET_COVERS = 400  # maximum matchings the fleet phase may spend
CANDIDATES = 24  # cheapest feasible predecessors kept per task in a sparse solve
DISTANCE_WORK = 8000  # subgradient steps of the distance Lagrangian (fleet held): this / tasks, clipped to 20..60;
#                       each step is one sparse matching per class
DISTANCE_RECOVER = 2  # it recovers labels every this many steps (from its 5th on) ...
DISTANCE_TRIALS = 2  # ... and solves exactly this many of them, those with the fewest chains
DISTANCE_PRED = 24  # predecessors kept per task in its matchings (cheapest and latest-due, as in _prune)
DISTANCE_ROBOTS = 6  # robots kept per task in its matchings (the nearest)
DISTANCE_THETA = 1.0  # its first step, in Polyak units (deflected steps and 0.5 measured worse)
DESCEND_AFTER_DISTANCE = 40  # exact solves the descent may spend after the distance Lagrangian ...
DESCEND_WORK = 16000  # ... or this / tasks if more (small instances: solves are cheap, the search helps more)


class SolveError(ValueError):
    """Bad solver input (unknown method, inconsistent problem)."""


# --- one class: the paper's linear sum assignment ------------------------------------------------

@dataclass(slots=True)
class ClassSolution:
    first_of: dict[int, int]  # robot row (problem index) -> first task (problem index)
    next_of: dict[int, int]  # task -> following task
    rejected: list[int]
    distance: float

    @property
    def robots(self) -> int:
        return len(self.first_of)


def _valid(a: np.ndarray, kappa: float) -> np.ndarray:
    return np.isfinite(a) & (a < kappa)


def _dense(sub) -> np.ndarray:
    """A dense copy; a sparse matrix's absent entries (infeasible or pruned) become inf."""
    if not sp.issparse(sub):
        return np.array(sub, dtype=float)
    coo = sp.coo_array(sub)
    out = np.full(coo.shape, np.inf)
    out[coo.row, coo.col] = coo.data
    return out


def _pred_lists(sub, M: int):
    """A sparse `sub` [K, M] as per-task predecessor lists: a canonical CSC (column j holds task j's
    candidate rows k, sorted) without the k (mod M) == j entries. Returns (indptr, lengths, rows, data,
    task of each entry)."""
    if sub.format == "csc" and sub.has_canonical_format:
        S = sub  # read only
    elif sub.format == "csr" and sub.has_canonical_format:
        S = sub.tocsc()  # a counting-sort transpose: rows sorted, and no duplicates to sum
    else:
        S = sp.csc_array(sub, copy=True)  # copied: summing duplicates sorts in place
        S.sum_duplicates()
    ptr, k, sd = S.indptr, S.indices, S.data
    ns = ptr[1:] - ptr[:-1]
    js = np.repeat(np.arange(M), ns)
    own = (k == js) if S.shape[0] == M else (k % M == js)
    if own.any():
        keep = ~own
        k, sd, js = k[keep], sd[keep], js[keep]
        ns = np.bincount(js, minlength=M)
        ptr = np.zeros(M + 1, dtype=np.int64)
        np.cumsum(ns, out=ptr[1:])
    return ptr, ns, k, sd, js


def _task_graph(first, fv, w, reject, ptr, ns, k, sd, js, K):
    """The sparse solve's graph as a canonical CSR, built without a COO sort: row j = task j, columns
    = robots 0..R-1 then task rows R + k, weights +1 (a sparse graph has no zero weights). Each row is
    laid out in a padded [M, R + 1 + max predecessors] block in column order (its robots, then its
    predecessors with its own reject entry R + j in place) and the used slots are read out row by
    row: the very matrix a COO build gives, with the int32 indices scipy's matching converts to."""
    R, M = first.shape
    W = R + 1 + int(ns.max(initial=0))
    itype = np.int32 if max(M * W, R + K) < np.iinfo(np.int32).max else np.int64
    vals = np.empty((M, W))
    cols = np.empty((M, W), dtype=itype)
    used = np.zeros((M, W), dtype=bool)
    robot = np.add(first.T, w)  # contiguous, then one copy into the block: twice as fast as in place
    robot += 1.0
    vals[:, :R] = robot
    cols[:, :R] = np.arange(R)
    used[:, :R] = fv.T
    slot = np.arange(len(k)) + (np.arange(M) * W + R - ptr[:-1])[js]
    last = ptr[1:][ns > 0] - 1  # each list's latest row: any after the task's own reject column?
    if np.any(k[last] > js[last]):
        after = k > js
        slot += after
        before = ns - np.bincount(js[after], minlength=M)
    else:
        before = ns
    vf, cf, uf = vals.reshape(-1), cols.reshape(-1), used.reshape(-1)
    vf[slot] = sd + 1.0
    cf[slot] = R + k
    uf[slot] = True
    slot = np.arange(M) * W + R + before
    vf[slot] = reject + 1.0
    cf[slot] = np.arange(R, R + M)
    uf[slot] = True
    indptr = np.zeros(M + 1, dtype=itype)
    np.cumsum(fv.sum(axis=0) + ns + 1, out=indptr[1:])
    return sp.csr_array((vals[used], cols[used], indptr), shape=(M, R + K))


def _take(sub, idx: np.ndarray):
    """sub[idx][:, idx] for a dense matrix or a sparse one (whose stored entries are the feasible ones)."""
    if len(idx) == sub.shape[0] and np.array_equal(idx, np.arange(len(idx))):
        return sub  # every task: nothing to take
    if sp.issparse(sub):
        return sp.csr_array(sub)[idx][:, idx]
    return sub[np.ix_(idx, idx)]


def solve_class(first: np.ndarray, sub, kappa: float, robot_weight: np.ndarray,
                candidates: int | None = None, order: np.ndarray | None = None,
                col_costs: bool = False):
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
    exact for one robot class.
    """
    R, M = first.shape
    if M == 0:
        return np.zeros(0, dtype=np.int64), 0.0
    K = sub.shape[0]
    sparse_in = sp.issparse(sub)
    if sparse_in and M > HORIZON_ABOVE and K == M and not col_costs:
        return solve_class_horizon(first, sub, kappa, robot_weight)
    fv = _valid(first, kappa)
    sparse_solve = sparse_in or M > SPARSE_ABOVE
    # The bound: the sum over columns of the largest usable entry (0 for a column without one).
    col_max = np.maximum.reduce(np.where(fv, first, 0.0), axis=0, initial=0.0)
    if sparse_solve:
        if sparse_in:
            ptr, ns, k, sd, js = _pred_lists(sub, M)
        else:
            sv = _valid(sub, kappa)
            for b in range(K // M):
                np.fill_diagonal(sv[b * M:(b + 1) * M], False)
            if candidates is not None and M > candidates * 4:
                edges = _prune(sub, sv, candidates, order)
            else:
                sr, sc = np.nonzero(sv)
                edges = sp.coo_array((sub[sr, sc], (sr, sc)), shape=sub.shape)
            ptr, ns, k, sd, js = _pred_lists(edges, M)
        has = ns > 0
        if has.any():
            col_max[has] = np.maximum(col_max[has], np.maximum.reduceat(sd, ptr[:-1][has]))
    else:
        sv = _valid(sub, kappa)
        for b in range(K // M):
            np.fill_diagonal(sv[b * M:(b + 1) * M], False)
        col_max = np.maximum(col_max, np.maximum.reduce(np.where(sv, sub, 0.0), axis=0, initial=0.0))
    bound = float(col_max.sum()) + 1.0
    w = np.asarray(robot_weight, dtype=float) * bound
    reject = (float(w.max(initial=0.0)) + bound) * (R + 1)
    if not sparse_solve:
        diag = np.arange(M)
        C = np.empty((R + K, M))
        C[:R] = np.where(fv, first + w[:, None], np.inf)
        C[R:] = np.where(sv, sub, np.inf)
        C[R + diag, diag] = reject
        rows, cols = linear_sum_assignment(C)
        used = C[rows, cols]
    else:
        # Tasks as the rows (the smaller side, all matched): a little faster than the transpose.
        G = _task_graph(first, fv, w, reject, ptr, ns, k, sd, js, K)
        cols, rows = min_weight_full_bipartite_matching(G)  # cols = 0..M-1: every task row matched
        # The matched weights, recomputed as the graph's entries were (bit for bit): a robot's, a
        # rejection's, or a predecessor's found in the sorted (task, row) keys of the lists.
        used = np.empty(M)
        robot, own = rows < R, rows == R + cols
        used[robot] = first[rows[robot], cols[robot]] + w[rows[robot]] + 1.0
        used[own] = reject + 1.0
        other = ~(robot | own)
        keys = js * K + k
        want = cols[other] * K + (rows[other] - R)
        at = np.searchsorted(keys, want)
        if not np.array_equal(keys.take(at, mode="clip"), want):
            raise ValueError("matched an edge that is not in the graph")
        used[other] = sd[at] + 1.0
        used -= 1.0
    robot, own = rows < R, rows == R + cols  # a robot row is never a task's own (reject) row
    pred = np.full(M, -1, dtype=np.int64)
    pred[cols] = np.where(own, -1, rows)
    cost = np.where(own, 0.0, used)
    cost[robot] -= w[rows[robot]]
    dist = float(cost.sum())
    if col_costs:
        per_col = np.zeros(M)
        per_col[cols] = cost
        return pred, dist, per_col
    return pred, dist


def solve_class_horizon(first: np.ndarray, sub, kappa: float, robot_weight: np.ndarray,
                        block: int = HORIZON_BLOCK, overlap: int = HORIZON_OVERLAP) -> tuple[np.ndarray, float]:
    """Rolling horizon for large sparse problems whose tasks are sorted by delivery time.

    Windows of `block` tasks are solved in time order; only the first `block - overlap` tasks of a
    window are committed (the overlap lets them see what comes next). Robots not used yet and the
    chain ends of committed tasks (without a successor, not rejected) stay rows for later windows, so
    chains grow across windows; each window is an exact assignment of its own columns.
    """
    R, M = first.shape
    sub = sub.tocsc() if sub.format == "csr" else sp.csc_array(sub, copy=True)
    sub.sum_duplicates()  # canonical (a no-op check when it is): each window below keeps its order
    pred = np.full(M, -1, dtype=np.int64)
    has_next = np.zeros(M, dtype=bool)
    robot_free = np.ones(R, dtype=bool)
    dist = 0.0
    step = max(1, block - overlap)
    for j0 in range(0, M, step):
        j1 = min(M, j0 + block)
        commit = M if j1 == M else j0 + step
        cols = np.arange(j0, j1)
        nb = j1 - j0
        # predecessors of this block's tasks (any earlier task): the block's CSC columns, in order
        a, b = sub.indptr[j0], sub.indptr[j1]
        row, data = sub.indices[a:b], sub.data[a:b]
        col = np.repeat(np.arange(nb), np.diff(sub.indptr[j0:j1 + 1]))
        earlier_open = ~has_next[row] & ((row >= j0) | (pred[row] >= 0))
        rows_k = np.unique(row[earlier_open & (row < j0)])  # open chain ends before the block
        ne = len(rows_k)
        rmap = np.full(M, -1, dtype=np.int64)
        # block-local rows: [free robots][chain ends before j0][block tasks]
        robots = np.nonzero(robot_free)[0]
        rmap[rows_k] = np.arange(ne)
        rmap[cols] = ne + np.arange(nb)
        local = rmap[row]
        ok = earlier_open & (local >= 0)
        # Chain ends are rows without a robot weight: build as [robots + ends] "first" rows.
        end = ok & (local < ne)
        ends = np.zeros((ne, nb))
        ends[local[end], col[end]] = data[end]
        ends[ends == 0] = np.inf
        f = np.vstack([first[robots, j0:j1], np.where(np.isfinite(ends), ends, kappa)])
        w = np.concatenate([np.asarray(robot_weight, dtype=float)[robots], np.zeros(ne)])
        # The block's own rows as a CSC of the same order (rows j - j0 keep the columns' sorting).
        own = ok & (local >= ne)
        iptr = np.zeros(nb + 1, dtype=np.int64)
        np.cumsum(np.bincount(col[own], minlength=nb), out=iptr[1:])
        inner = sp.csc_array((data[own], local[own] - ne, iptr), shape=(nb, nb))
        bp, _, bcost = solve_class(f, inner, kappa, w, col_costs=True)
        nr, ne = len(robots), len(rows_k)
        jj = np.nonzero(bp[:commit - j0] >= 0)[0]  # committed, not rejected
        for c in bcost[jj].tolist():  # summed one by one in task order, as ever
            dist += c
        p, j = bp[jj], j0 + jj
        by = p < nr  # a free robot (each row is matched at most once)
        pred[j[by]] = robots[p[by]]
        robot_free[robots[p[by]]] = False
        by = (p >= nr) & (p < nr + ne)  # an open chain end before the window
        pred[j[by]] = R + rows_k[p[by] - nr]
        has_next[rows_k[p[by] - nr]] = True
        by = p >= nr + ne  # a task of this window
        pred[j[by]] = R + j0 + (p[by] - nr - ne)
        has_next[j0 + (p[by] - nr - ne)] = True
        if j1 == M:
            break
    return pred, dist


def _prune(sub: np.ndarray, valid: np.ndarray, k: int, order: np.ndarray | None = None):
    """Candidate edges for a sparse solve, per task j: its k cheapest feasible predecessors and its k
    feasible predecessors latest in `order` (delivery time: the ones that keep a robot busiest, which
    is what fleet size depends on). Same rule as shared.costs.sparse_subsequent."""
    R, M = sub.shape
    masked = np.where(valid, sub, np.inf)
    keep = np.zeros(sub.shape, dtype=bool)
    kk = min(k, R)
    scores = [masked]
    if order is not None:  # rows of several blocks: row k is task k mod M
        scores.append(np.where(valid, -np.asarray(order, dtype=float)[np.arange(R) % M, None], np.inf))
    for score in scores:
        idx = np.argpartition(score, kk - 1, axis=0)[:kk]
        keep[idx, np.broadcast_to(np.arange(M), idx.shape)] = True
    keep &= valid
    r, c = np.nonzero(keep)
    return sp.coo_array((masked[r, c], (r, c)), shape=sub.shape)


def _class_solution(pred: np.ndarray, robot_rows: np.ndarray, task_cols: np.ndarray, dist: float) -> ClassSolution:
    R = len(robot_rows)
    if len(pred) < 16:  # a loop is cheaper than the masks for a few tasks (the label search's sets)
        first_of, next_of, rejected = {}, {}, []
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
    first_of = dict(zip(np.asarray(robot_rows)[pred[by_robot]].tolist(), task_cols[by_robot].tolist()))
    next_of = dict(zip(task_cols[pred[by_task] - R].tolist(), task_cols[by_task].tolist()))
    return ClassSolution(first_of, next_of, task_cols[pred < 0].tolist(), dist)


# --- the lexicographic objective over classes -----------------------------------------------------

class _Classes:
    """Per-class sub-problems of one Problem, solved on demand and memoised by task set."""

    def __init__(self, problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, candidates):
        self.p = problem
        self.cls = problem.robot_class_index()
        self.robot_ok = robot_ok  # robots that may be used
        self.weights = weights  # per robot: activation weight in units of the distance bound
        self.candidates = candidates
        self.memo: dict[tuple[int, frozenset], ClassSolution] = {}
        self.solves = 0  # LSA solves done
        self.evals = 0  # class solutions asked for (solves + memo hits)
        self._arcs: dict[int, sp.csr_array] = {}
        self._dense_arcs: dict[int, np.ndarray] = {}
        self.cover_memo: dict[tuple[int, frozenset], int] = {}
        self.cover_solves = 0  # maximum matchings done

    @cached_property
    def due(self) -> np.ndarray:
        """Delivery times per task (the pruning order), built on first use: few solves need them."""
        return np.array([t.delivery_time for t in self.p.tasks], dtype=float)

    def arcs(self, c: int) -> sp.csr_array:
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

    def cover(self, c: int, tasks: frozenset) -> int:
        """Fewest class-c chains that cover `tasks`: |tasks| - a maximum matching of the feasible arcs among
        them (the minimum path cover; chains may skip tasks since feasibility is pairwise in time). A lower
        bound on the class's robots in its exact solve, equal when robots are plentiful: a cheap screen."""
        key = (c, tasks)
        v = self.cover_memo.get(key)
        if v is None:
            if not tasks:
                v = 0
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

    def solve(self, c: int, tasks: frozenset) -> ClassSolution:
        self.evals += 1  # memo hits too: the search budget counts evaluations, so it always ends
        key = (c, tasks)
        s = self.memo.get(key)
        if s is None:
            s = self._solve(c, tasks)
            self.memo[key] = s
        return s

    def _solve(self, c: int, tasks: frozenset) -> ClassSolution:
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

    def score_sets(self, sets) -> tuple:
        return self.score([self.solve(c, frozenset(ts)) for c, ts in enumerate(sets)])

    def score(self, sols: list[ClassSolution]) -> tuple:
        rest = self.p.is_rest()
        woken = sum(1 for s in sols for i in s.first_of if rest[i])
        return (sum(len(s.rejected) for s in sols), sum(s.robots for s in sols), woken,
                round(sum(s.distance for s in sols), 9))


def _eligible(problem: Problem, robot_ok: np.ndarray) -> np.ndarray:
    """[L, M]: class c can do task j as someone's first task (hence at all)."""
    cls = problem.robot_class_index()
    L, M = len(problem.classes), len(problem.tasks)
    fv = _valid(problem.first, problem.kappa) & robot_ok[:, None]
    out = np.zeros((L, M), dtype=bool)
    for c in range(L):
        out[c] = fv[cls == c].any(axis=0)
    return out


def _packings(problem: Problem, elig: np.ndarray, tasks: np.ndarray, robot_ok: np.ndarray) -> list[list[set]]:
    """Simple starting labellings: every flexible task to the class with the most tasks it must do
    anyway (pack into few classes), to the fastest class, and to the class with the most robots."""
    L = len(problem.classes)
    cls = problem.robot_class_index()
    forced = np.zeros(L)
    for j in tasks:
        c = np.nonzero(elig[:, j])[0]
        if len(c) == 1:
            forced[c[0]] += 1
    robots = np.array([((cls == c) & robot_ok).sum() for c in range(L)], dtype=float)
    speed = np.array([c.speed for c in problem.classes])
    out = []
    for key in (forced + 1e-3 * robots, speed, robots + 1e-3 * speed):
        sets = [set() for _ in range(L)]
        for j in tasks:
            c = np.nonzero(elig[:, j])[0]
            sets[int(c[np.argmax(key[c])])].add(int(j))
        out.append(sets)
    return out


def _lagrangian_sets(problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, elig: np.ndarray,
                     tasks: np.ndarray, K: "_Classes", iters: int = LAGRANGE_ITERS):
    """Labels from a Lagrangian relaxation of the per-class flow constraints out_c(k) <= in_c(k).

    Each iteration solves the paper's literal stacked rows with costs shifted by multipliers mu[c, k]
    (+mu on edges leaving k as class c, -mu on edges entering k as class c), labels each task with its
    predecessor's class, scores those labels exactly with per-class solves, and moves mu along the
    violations with Polyak steps. Returns the best task sets per class and their score.
    """
    cls = K.cls
    L, M = len(problem.classes), len(tasks)
    rows = np.nonzero(robot_ok)[0]
    R = len(rows)
    first = problem.first[np.ix_(rows, tasks)]
    fv = _valid(first, problem.kappa)
    blocks = []
    for c in range(L):
        b = _dense(_take(problem.subsequent[c], tasks))
        bv = _valid(b, problem.kappa)
        np.fill_diagonal(bv, False)
        b[~bv] = np.inf
        blocks.append(b)
    col_max = np.zeros(M)
    for part in [np.where(fv, first, 0)] + [np.where(np.isfinite(b), b, 0) for b in blocks]:
        col_max = np.maximum(col_max, part.max(axis=0, initial=0))
    bound = float(col_max.sum()) + 1.0
    w = weights[rows] * bound
    reject = (float(w.max(initial=0.0)) + bound) * (R + 1)
    C0 = np.full((R + L * M, M), np.inf)
    C0[:R] = np.where(fv, first + w[:, None], np.inf)
    for c in range(L):
        C0[R + c * M:R + (c + 1) * M] = blocks[c]
    C0[R + np.arange(M), np.arange(M)] = reject  # rejecting k: its own row in block 0
    row_class = np.concatenate([cls[rows], np.repeat(np.arange(L), M)])
    row_task = np.concatenate([np.full(R, -1), np.tile(np.arange(M), L)])
    mu = np.zeros((L, M))
    best_sets, best_score, best_value = None, None, np.inf
    theta = 1.0
    for it in range(iters):
        C = C0 - mu[row_class]  # entering j as row_class
        blk = row_task >= 0
        C[blk] += mu[row_class[blk], row_task[blk]][:, None]  # leaving k as class c
        r, cidx = linear_sum_assignment(C)
        lag = float(C[r, cidx].sum())
        labels = row_class[r]
        is_reject = (r >= R) & (r < R + M) & (row_task[r] == cidx)
        sets = [set() for _ in range(L)]
        for jj, lab, rj in zip(cidx, labels, is_reject):
            j = int(tasks[jj])
            if rj or not elig[lab, j]:
                cands = np.nonzero(elig[:, j])[0]
                lab = cands[0] if len(cands) == 1 else min(
                    cands, key=lambda c: _entry_cost(problem, int(c), j, (), robot_ok, cls))
            sets[int(lab)].add(j)
        sols = [K.solve(c, frozenset(sets[c])) for c in range(L)]
        score = K.score(sols)
        value = (score[0] * reject + sum(float(w[np.searchsorted(rows, i)]) for s_ in sols for i in s_.first_of)
                 + score[3])
        if best_score is None or score < best_score:
            best_sets, best_score = sets, score
        best_value = min(best_value, value)
        # Subgradient of the flow constraints.
        out = np.zeros((L, M))
        inn = np.zeros((L, M))
        used_block = blk[r] & ~is_reject
        np.add.at(out, (row_class[r][used_block], row_task[r][used_block]), 1.0)
        np.add.at(inn, (labels[~is_reject], cidx[~is_reject]), 1.0)
        g = out - inn
        g[(mu <= 0) & (g < 0)] = 0.0
        norm = float((g * g).sum())
        if norm == 0:
            break  # the relaxation is class-consistent: its labels are optimal for it
        gap = max(best_value - lag, 1e-6 * bound)
        mu = np.maximum(0.0, mu + theta * gap / norm * g)
        theta *= 0.9
    return best_sets, best_score


def _class_orders(L: int) -> list[tuple]:
    """Priority orders of the classes for label recovery: all of them up to 4 classes, else rotations."""
    return list(itertools.permutations(range(L))) if L <= 4 else [tuple(np.roll(np.arange(L), k)) for k in range(L)]


def _order_labels(z: np.ndarray, E: np.ndarray, order) -> np.ndarray:
    """Labels from a relaxation's cover z [classes, tasks]: a covered task goes to the first class in
    `order` that covers it, an uncovered one to the last class in `order` able to do it (E)."""
    lab = np.full(z.shape[1], -1)
    for c in order[::-1]:
        lab[z[c]] = c
    for jj in np.nonzero(lab < 0)[0]:
        lab[jj] = next(c for c in order[::-1] if E[c, jj])
    return lab


def _coverage_lagrangian(problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, elig: np.ndarray,
                         tasks: np.ndarray, K: "_Classes", known: list, iters: int | None = None,
                         stall: int | None = None):
    """Labels and a lower bound from the Lagrangian relaxation of coverage (each flexible task done by
    exactly one class): with a price lam[t] per flexible task, the classes decouple, and each is one
    exact assignment over every task it can do, where leaving t out costs lam[t] (its self-assignment)
    and a task only it can do keeps the rejection cost. L(lam) = sum of the class optima - sum over
    flexible t of lam[t] * (classes able to do t - 1) is a lower bound on the weighted objective
    (rejections, robot weights, distance), and its best value equals the LP relaxation of the flow
    MILP's. Prices move along 1 - (classes covering t), deflected subgradient steps of Polyak size
    towards the weighted value of `known` (class solutions of a plan).

    Primal labels each iteration: every covered task to one of the classes that cover it, by each
    priority order of the classes (the class first in the order keeps what its own optimum took),
    uncovered ones to the last able class in the order; scored by class covers (`_Classes.cover`).
    Returns (the labels with the fewest chains, the best of up to COVER_CANDIDATES of them by exact
    score, the lower bound, its unit: the robot weight 1 in distance)."""
    cls = K.cls
    L, T = len(problem.classes), np.asarray(tasks, dtype=np.int64)
    M = len(T)
    iters = int(np.clip(COVER_WORK // max(M, 1), 10, 20)) if iters is None else iters
    E = elig[:, T]
    flex = E.sum(axis=0) > 1
    blocks, col_max = [], np.zeros(M)
    for c in range(L):
        cols = np.nonzero(E[c])[0]
        rows = np.nonzero((cls == c) & robot_ok)[0]
        f = problem.first[np.ix_(rows, T[cols])]
        fv = _valid(f, problem.kappa)
        b = _dense(_take(problem.subsequent[c], T[cols]))
        bv = _valid(b, problem.kappa)
        np.fill_diagonal(bv, False)
        np.maximum.at(col_max, cols, np.where(fv, f, 0).max(axis=0, initial=0))
        np.maximum.at(col_max, cols, np.where(bv, b, 0).max(axis=0, initial=0))
        blocks.append((cols, rows, f, fv, b, bv))
    bound = float(col_max.sum()) + 1.0
    w_all = np.asarray(weights, dtype=float) * bound
    reject = (float(w_all[robot_ok].max(initial=0.0)) + bound) * (int(robot_ok.sum()) + 1)
    mats = []
    for cols, rows, f, fv, b, bv in blocks:
        C = np.full((len(rows) + len(cols), len(cols)), np.inf)
        C[:len(rows)] = np.where(fv, f + w_all[rows][:, None], np.inf)
        C[len(rows):] = np.where(bv, b, np.inf)
        mats.append((cols, len(rows), C))
    n_able = E.sum(axis=0).astype(float)
    ub = sum(reject * len(x.rejected) + sum(w_all[i] for i in x.first_of) + x.distance for x in known)
    lam = np.where(flex, min(reject, bound * max(1.0, ub / bound) / max(M, 1)), 0.0)
    orders = _class_orders(L)
    best_lb, best_sets, best_cover, since = -np.inf, None, None, 0
    direction = np.zeros(M)
    theta = 1.0
    for _ in range(iters):
        z = np.zeros((L, M), dtype=bool)
        value = 0.0
        for c, (cols, R, C) in enumerate(mats):
            n = len(cols)
            C[R + np.arange(n), np.arange(n)] = np.where(flex[cols], lam[cols], reject)
            r, cc = linear_sum_assignment(C)
            value += float(C[r, cc].sum())
            took = r != R + cc
            z[c, cols[cc[took]]] = True
        lb = value - float((lam * (n_able - 1))[flex].sum())
        if lb > best_lb + 1e-9:
            best_lb, since = lb, 0
        else:
            since = since + 1 if best_lb > -np.inf else 0
        for order in (orders if stall is None else ()):  # the bound alone needs no labels
            lab = _order_labels(z, E, order)
            sets = [frozenset(T[lab == c].tolist()) for c in range(L)]
            cover = sum(K.cover(c, sets[c]) for c in range(L))
            if best_cover is None or cover < best_cover:
                best_cover, best_sets = cover, [sets]
            elif cover == best_cover and len(best_sets) < COVER_CANDIDATES and sets not in best_sets:
                best_sets.append(sets)
        g = np.where(flex, 1.0 - z.sum(axis=0), 0.0)
        direction = g + 0.5 * direction
        norm = float((direction * direction).sum())
        if not (g != 0).any() or norm == 0:
            break  # every flexible task covered exactly once: the relaxation's labels are optimal
        lam = np.clip(lam + theta * max(ub - lb, 1e-3 * bound) / norm * direction, 0.0, reject)
        if stall is None:
            theta *= 0.95
        elif since >= stall:  # for the bound: halve the step only when the bound stops rising
            theta, since = theta / 2, 0
    if best_sets is None:
        return None, best_lb, bound
    best = min(best_sets, key=K.score_sets)  # ties in cover: the exact solves decide (distance)
    return [set(x) for x in best], best_lb, bound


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


class _CoverMatchings:
    """The coverage relaxation with the fleet held, for `_distance_lagrangian`: one sparse matching
    per class over every task it can do (tasks as rows; each task's predecessors are class robots,
    pruned to the DISTANCE_ROBOTS nearest, other tasks, pruned as `_prune` does, or itself, which
    means "left out"). Only robot and self entries change between steps, so each class keeps its
    graph and rewrites those entries in place."""

    def __init__(self, problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, elig: np.ndarray,
                 T: np.ndarray, cls: np.ndarray) -> None:
        due = np.array([t.delivery_time for t in problem.tasks], dtype=float)[T]
        self.parts = []
        self.bound = 1.0
        for c in range(len(problem.classes)):
            cols = np.nonzero(elig[c, T])[0]
            rows = np.nonzero((cls == c) & robot_ok)[0]
            n, R = len(cols), len(rows)
            if n == 0:
                self.parts.append(None)
                continue
            f = problem.first[np.ix_(rows, T[cols])]
            fv = _valid(f, problem.kappa)
            if R:
                fm = np.where(fv, f, np.inf)
                kr = min(DISTANCE_ROBOTS, R)
                near = np.argpartition(fm, kr - 1, axis=0)[:kr]
                keep = np.zeros_like(fv)
                keep[near, np.broadcast_to(np.arange(n), near.shape)] = True
                fr, fc = np.nonzero(keep & fv)
            else:
                fr = fc = np.zeros(0, dtype=np.int64)
            sub = _take(problem.subsequent[c], T[cols])
            if sp.issparse(sub):
                coo = sp.coo_array(sub)
                ok = (coo.row != coo.col) & (coo.data < problem.kappa)
                sr, sc, sd = coo.row[ok], coo.col[ok], coo.data[ok]
            else:
                sv = _valid(sub, problem.kappa)
                np.fill_diagonal(sv, False)
                pruned = _prune(sub, sv, DISTANCE_PRED, due[cols]) if n > DISTANCE_PRED else None
                if pruned is None:
                    sr, sc = np.nonzero(sv)
                    sd = sub[sr, sc]
                else:
                    sr, sc, sd = pruned.row, pruned.col, pruned.data
            r = np.concatenate([fr, R + sr, R + np.arange(n)])
            j = np.concatenate([fc, sc, np.arange(n)])
            d = np.concatenate([f[fr, fc], sd, np.zeros(n)])
            kind = np.concatenate([np.zeros(len(fr), np.int8), np.ones(len(sr), np.int8), np.full(n, 2, np.int8)])
            order = np.lexsort((r, j))  # CSR order: by task (row), then predecessor
            r, j, d, kind = r[order], j[order], d[order], kind[order]
            self.bound += float(np.where(kind == 2, 0.0, d).max(initial=0.0)) * n
            rob = np.nonzero(kind == 0)[0]
            self.parts.append(dict(
                cols=cols, n=n, R=R, width=R + n, base=d, indices=r.astype(np.int32),
                indptr=np.concatenate([[0], np.cumsum(np.bincount(j, minlength=n))]).astype(np.int32),
                keys=j.astype(np.int64) * (R + n) + r, rob=rob, rob_w=weights[rows][r[rob]],
                diag=np.nonzero(kind == 2)[0]))

    def solve(self, lam: np.ndarray, mu: float, leave: np.ndarray):
        """Each class's optimum where a robot costs its first task + mu * its weight and leaving task t
        out costs lam[t] (`leave`: whether it may be left out at all). Returns (z [classes, tasks]: who
        covers what, the summed optima, robots used)."""
        z = np.zeros((len(self.parts), len(lam)), dtype=bool)
        value, robots = 0.0, 0
        big = self.bound * 1e3
        for c, part in enumerate(self.parts):
            if part is None:
                continue
            cols, n, R = part["cols"], part["n"], part["R"]
            d = part["base"].copy()
            d[part["rob"]] += mu * part["rob_w"]
            d[part["diag"]] = np.where(leave[cols], lam[cols], big)
            shift = 1.0 - min(0.0, float(d.min()))  # one entry per task: a shift moves no optimum
            G = sp.csr_array((d + shift, part["indices"], part["indptr"]), shape=(n, part["width"]))
            t, pred = min_weight_full_bipartite_matching(G)
            value += float(d[np.searchsorted(part["keys"], t.astype(np.int64) * part["width"] + pred)].sum())
            took = pred != R + t
            z[c, cols[t[took]]] = True
            robots += int((pred < R).sum())
        return z, value, robots


def _distance_lagrangian(problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, elig: np.ndarray,
                         K: "_Classes", search: "_LabelSearch", iters: int | None = None) -> list[set] | None:
    """Labels for less distance at the incumbent's fleet: a Lagrangian relaxation of coverage (each
    flexible task done by exactly one class, price lam[t]) and of the fleet (at most F robots, price mu
    per robot, in distance units, so that no big-M weight blurs the distance). The classes decouple
    into sparse matchings (`_CoverMatchings`); Polyak steps aim at the best distance known at the
    incumbent's (rejections, robots, woken robots). Measured on the bench's 400-task seed 0: run on the
    unpruned matrices for 80 steps, its bound is 0.09 % below the MILP's optimum; the label search
    alone had stopped 3.15 % above it.

    Labels are recovered from the classes' cover z every DISTANCE_RECOVER steps: the incumbent's labels
    where z is ambiguous (no class or several cover a task, the incumbent's among them), or every
    priority order of the classes; the DISTANCE_TRIALS candidates with the fewest class chains (covers)
    within the incumbent's fleet are solved exactly. Returns the best labels if they beat the incumbent,
    else None. Rejected tasks keep their labels and stay out of the relaxation."""
    L = len(problem.classes)
    rejected = _rejected_set(search.sols)
    T = np.array(sorted(set(search.cls_of) - rejected), dtype=np.int64)
    if len(T) == 0:
        return None
    E = elig[:, T]
    n_able = E.sum(axis=0)
    flex = n_able > 1
    if not flex.any():
        return None
    iters = int(np.clip(DISTANCE_WORK // len(T), 20, 60)) if iters is None else iters
    kept = [frozenset(j for j in rejected if search.cls_of[j] == c) for c in range(L)]
    relax = _CoverMatchings(problem, robot_ok, weights, elig, T, K.cls)
    fleet = search.score[1]
    target = search.score[3]
    lam = np.where(flex, target / len(T), 0.0)
    priced = bool(np.asarray(weights)[robot_ok].any())  # dream's inner solves give robots no weight
    mu = 0.3 * target / max(fleet, 1) if priced else 0.0
    orders = _class_orders(L)
    best_sets, best_score = None, search.score
    incumbent = np.array([search.cls_of[int(j)] for j in T])
    best_lb, since, theta = -np.inf, 0, DISTANCE_THETA
    for it in range(iters):
        z, value, robots = relax.solve(lam, mu, flex)
        lb = value - float((lam * (n_able - 1))[flex].sum()) - mu * fleet
        if lb > best_lb + 1e-9:
            best_lb, since = lb, 0
        else:
            since += 1
            if since >= 3:
                theta, since = theta / 2, 0
        cover = z.sum(axis=0)
        if it >= 4 and (it % DISTANCE_RECOVER == DISTANCE_RECOVER - 1 or it == iters - 1):
            sole = np.argmax(z, axis=0)
            lab = incumbent.copy()
            moved = (cover == 1) | ((cover > 1) & ~z[incumbent, np.arange(len(T))])
            lab[moved] = sole[moved]
            labs = [lab] + [_order_labels(z, E, order) for order in orders]
            trials = []
            for lab in labs:
                sets = [frozenset(T[lab == c].tolist()) | kept[c] for c in range(L)]
                if all(sets != t[1] for t in trials):
                    trials.append((sum(K.cover(c, x) for c, x in enumerate(sets)), sets, lab))
            trials.sort(key=lambda t: t[0])
            for cov, sets, lab in trials[:DISTANCE_TRIALS]:
                if cov > fleet:
                    break
                score = K.score_sets(sets)
                if score < best_score:
                    best_sets, best_score, incumbent = sets, score, lab
                    if score[:3] == search.score[:3]:
                        target = min(target, score[3])
        if target - best_lb <= 1e-6 * max(target, 1.0):
            break  # the relaxation proves the best labels optimal for it
        g = np.where(flex, 1.0 - cover, 0.0)
        g_fleet = robots - fleet if priced else 0
        norm = float((g * g).sum()) + g_fleet * g_fleet
        if norm == 0:
            break  # every flexible task covered once at exactly the fleet: the relaxation is integral
        step = theta * (target - lb) / norm  # Polyak, halved when the bound stalls for 3 steps
        lam = lam + step * g
        mu = max(0.0, mu + step * g_fleet)
    return None if best_sets is None else [set(x) for x in best_sets]


def _solve_consistent(problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, tasks: np.ndarray,
                      candidates: int | None, budget: int) -> tuple[list[ClassSolution], int]:
    """Class-consistent chains for `tasks` (problem indices) with the robots in `robot_ok`.

    Labels (which class does each task) start from the best of a few packings and the Lagrangian
    labels; the fleet phase lowers the robot count on class covers; the distance Lagrangian then
    relabels at that fleet; a local search improves the labels (`_LabelSearch.descend`), then
    iterated local search spends the rest of the budget: perturb a few flexible tasks (seeded, so the
    plan is reproducible), descend again, keep the result if it is better. After the distance
    Lagrangian the search gets DESCEND_AFTER_DISTANCE more solves (more on small instances).
    """
    L = len(problem.classes)
    K = _Classes(problem, robot_ok, weights, candidates)
    if L == 1 or len(tasks) == 0:
        return [K.solve(0, frozenset(np.asarray(tasks, dtype=np.int64).tolist()))] + [
            ClassSolution({}, {}, [], 0.0) for _ in range(L - 1)], K.solves
    elig = _eligible(problem, robot_ok)
    starts = _packings(problem, elig, tasks, robot_ok)
    if len(tasks) <= FLOW_LAGRANGE_MAX:
        lag, _ = _lagrangian_sets(problem, robot_ok, weights, elig, tasks, K)
        starts.append(lag)
    if len(tasks) <= LAGRANGE_MAX_TASKS:
        known = [K.solve(c, frozenset(x)) for c, x in enumerate(min(starts, key=K.score_sets))]
        starts.append(_coverage_lagrangian(problem, robot_ok, weights, elig, tasks, K, known)[0])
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


class _ArcCosts:
    """Subsequent costs S[rows, cols] by index (arrays broadcast), for the label search's move pricing,
    of a dense matrix or a sparse one, whose absent entries (infeasible or pruned) read as inf."""

    def __init__(self, S) -> None:
        self.dense = None if sp.issparse(S) else S
        if self.dense is None:
            G = sp.csr_array(S)
            G.sort_indices()
            self.n = G.shape[1]
            self.keys = np.repeat(np.arange(G.shape[0], dtype=np.int64), np.diff(G.indptr)) * self.n + G.indices
            self.data = G.data

    def __getitem__(self, idx):
        rows, cols = idx
        if self.dense is not None:
            return self.dense[rows, cols]
        rows, cols = np.broadcast_arrays(np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))
        want = rows * self.n + cols
        if len(self.keys) == 0:
            out = np.full(want.shape, np.inf)
        else:
            pos = np.minimum(np.searchsorted(self.keys, want), len(self.keys) - 1)
            out = np.where(self.keys[pos] == want, self.data[pos], np.inf)
        return out if out.ndim else float(out)


class _LabelSearch:
    """Task-to-class labels and their exact per-class solutions, improved by moves that keep only
    changes that improve the lexicographic score (rejections, robots, woken robots, distance)."""

    def __init__(self, problem: Problem, K: "_Classes", elig: np.ndarray, tasks: np.ndarray,
                 robot_ok: np.ndarray, sets: list) -> None:
        self.p, self.K, self.elig, self.robot_ok = problem, K, elig, robot_ok
        self.L = len(problem.classes)
        self.sets = [set(x) for x in sets]
        self.cls_of = {j: c for c in range(self.L) for j in self.sets[c]}
        self.sols = [K.solve(c, frozenset(self.sets[c])) for c in range(self.L)]
        self.score = K.score(self.sols)
        self.flexible = [int(j) for j in tasks if elig[:, j].sum() > 1]
        self.S = [_ArcCosts(x) for x in problem.subsequent]
        self.by_time = sorted(self.flexible, key=lambda j: problem.tasks[j].delivery_time)

    def snapshot(self):
        return ([set(x) for x in self.sets], dict(self.cls_of), list(self.sols), self.score)

    def restore(self, saved) -> None:
        self.sets, self.cls_of, self.sols, self.score = saved[0], saved[1], saved[2], saved[3]

    def commit_if_better(self, classes, saved) -> bool:
        """Solve `classes` exactly on the current labels; keep them if the score beats the snapshot
        `saved`, else restore it. Returns whether they were kept."""
        for c in classes:
            self.sols[c] = self.K.solve(c, frozenset(self.sets[c]))
        self.score = self.K.score(self.sols)
        if self.score < saved[3]:
            return True
        self.restore(saved)
        return False

    def others(self, j: int, c: int) -> list[int]:
        return [int(d) for d in np.nonzero(self.elig[:, j])[0] if d != c]

    def assign(self, changes: dict[int, int], keep_if_better: bool = True) -> bool:
        """Give each task in `changes` its new class; keep the change if the score improves (always,
        with keep_if_better=False)."""
        changes = {j: d for j, d in changes.items() if self.cls_of[j] != d}
        if not changes:
            return False
        new_sets: dict[int, set] = {}
        for j, d in changes.items():
            for c in (self.cls_of[j], d):
                new_sets.setdefault(c, set(self.sets[c]))
            new_sets[self.cls_of[j]].discard(j)
            new_sets[d].add(j)
        trial = list(self.sols)
        for c, ts in new_sets.items():
            trial[c] = self.K.solve(c, frozenset(ts))
        score = self.K.score(trial)
        if keep_if_better and not score < self.score:
            return False
        for c, ts in new_sets.items():
            self.sets[c] = ts
        self.cls_of.update(changes)
        self.sols, self.score = trial, score
        return True

    def relabel(self, changes: dict[int, int]) -> None:
        """Give tasks new classes without solving (the fleet phase works on covers only)."""
        for j, d in changes.items():
            self.sets[self.cls_of[j]].discard(j)
            self.sets[d].add(j)
            self.cls_of[j] = d

    def reduce_fleet(self, max_covers: int, window: int = FLEET_WINDOW) -> bool:
        """Fleet-reducing moves on the class covers (cheap maximum matchings, no assignment solves): a task
        whose removal frees a chain of its class moves to another class that absorbs it without a new
        chain; if none does, a task of that class due close to it in time is ejected to a third class
        that absorbs it (or back to the first one, keeping the freed chain). Then the classes are solved
        exactly and the labels are kept only if the exact score improves. Returns whether it did."""
        K, L = self.K, self.L
        saved = self.snapshot()
        cv = [K.cover(c, frozenset(self.sets[c])) for c in range(L)]
        start = K.cover_solves
        pos = {j: i for i, j in enumerate(self.by_time)}
        changed, improved = False, True
        while improved and K.cover_solves - start < max_covers:
            improved = False
            for j in self.by_time:
                if K.cover_solves - start >= max_covers:
                    break
                c = self.cls_of[j]
                minus = frozenset(self.sets[c]) - {j}
                if K.cover(c, minus) >= cv[c]:
                    continue  # j shares a chain in every minimum cover of its class: moving it frees nothing
                move = None
                for d in self.others(j, c):
                    if K.cover(d, frozenset(self.sets[d] | {j})) <= cv[d]:
                        move = {j: d}
                        break
                if move is None:
                    i = pos[j]
                    near = [m for m in self.by_time[max(0, i - window):i + window + 1] if m != j]
                    for d in self.others(j, c):
                        plus = frozenset(self.sets[d] | {j})
                        for m in near:
                            if self.cls_of[m] != d:
                                continue
                            for e in self.others(m, d):
                                base = minus if e == c else frozenset(self.sets[e])
                                want = cv[c] - 1 if e == c else cv[e]
                                if K.cover(d, plus - {m}) <= cv[d] and K.cover(e, base | {m}) <= want:
                                    move = {j: d, m: e}
                                    break
                            if move:
                                break
                        if move:
                            break
                if move:
                    self.relabel(move)
                    cv = [K.cover(c2, frozenset(self.sets[c2])) for c2 in range(L)]
                    improved = changed = True
        return changed and self.commit_if_better(range(L), saved)

    def relocate(self, rounds: int = RELOCATE_ROUNDS) -> bool:
        """Move single tasks between classes by cheapest insertion, priced from the matrices (no solve):
        take task j out of its chain (its neighbours join up, or its robot is freed when j was alone),
        put it where it costs least in another class's chains (before a chain's first task, between two
        tasks, or after the last), if that lowers (robots, woken robots, distance). Each such move is a
        feasible plan, so the exact class solves afterwards are at least as good; kept if they improve
        the score. Dense subsequent matrices only. Returns whether the score improved."""
        p, K, L = self.p, self.K, self.L
        if any(sp.issparse(x) for x in p.subsequent) or not self.flexible:
            return False
        kappa, first, rest = p.kappa, p.first, p.is_rest()
        ok = lambda v: np.isfinite(v) & (v < kappa)
        saved = self.snapshot()
        nxt = [dict(x.next_of) for x in self.sols]
        prv = [{b: a for a, b in x.next_of.items()} for x in self.sols]
        robot_of = [{h: i for i, h in x.first_of.items()} for x in self.sols]  # chain head -> robot
        in_chain = [set(x.first_of.values()) | set(x.next_of.values()) for x in self.sols]
        changed = set()
        for _ in range(rounds):
            moved = False
            for j in self.by_time:
                c = self.cls_of[j]
                if j not in in_chain[c]:
                    continue  # rejected: the exact moves handle it
                Sc = self.S[c]
                a, b = prv[c].get(j), nxt[c].get(j)
                i = robot_of[c].get(j)
                enter = float(Sc[a, j]) if a is not None else float(first[i, j])
                if a is None and b is None:
                    gain = (-1, -int(rest[i]), -enter)
                else:
                    if b is None:
                        link = 0.0
                    else:
                        link = float(Sc[a, b]) if a is not None else float(first[i, b])
                        if not ok(link):
                            continue
                    gain = (0, 0, link - enter - (float(Sc[j, b]) if b is not None else 0.0))
                best = None
                for d in self.others(j, c):
                    cost, where = _cheapest_insertion(p, self.S[d], j, nxt[d], robot_of[d], in_chain[d])
                    if np.isfinite(cost) and (best is None or cost < best[0]):
                        best = (cost, d, where)
                if best is None:
                    continue
                delta = (gain[0], gain[1], gain[2] + best[0])
                if not delta < (0, 0, -1e-9):
                    continue
                # apply: out of c ...
                if a is not None:
                    del nxt[c][a]
                    del prv[c][j]
                else:
                    del robot_of[c][j]
                if b is not None:
                    del nxt[c][j]
                    del prv[c][b]
                    if a is not None:
                        nxt[c][a], prv[c][b] = b, a
                    else:
                        robot_of[c][b] = i
                in_chain[c].discard(j)
                # ... into d
                d, (kind, u, v) = best[1], best[2]
                if kind == "mid":
                    nxt[d][u], prv[d][j], nxt[d][j], prv[d][v] = j, u, v, j
                elif kind == "head":
                    del robot_of[d][v]
                    robot_of[d][j] = u
                    nxt[d][j], prv[d][v] = v, j
                else:
                    nxt[d][u], prv[d][j] = j, u
                in_chain[d].add(j)
                self.relabel({j: d})
                changed |= {c, d}
                moved = True
            if not moved:
                break
        return bool(changed) and self.commit_if_better(changed, saved)

    def exchange(self, rounds: int = EXCHANGE_ROUNDS) -> bool:
        """Tail exchange between chains of different classes (2-opt* across classes), priced from the
        matrices: chains A (class c, robot a) and B (class d, robot b) become A[:p] + B[q:] and
        B[:q] + A[p:], every cut pair (p, q) at once; the moved tails take the other class, which must be
        able to do them, with its own costs and feasibility. A chain left empty frees its robot, so this
        also merges two chains into one. Best exchange per pair of chains if it lowers (robots, woken,
        distance); then exact solves of the changed classes, kept if the score improves."""
        p, K, L = self.p, self.K, self.L
        if any(sp.issparse(x) for x in p.subsequent) or L < 2:
            return False
        kappa, first, rest, elig = p.kappa, p.first, p.is_rest(), self.elig
        ok = lambda v: np.isfinite(v) & (v < kappa)
        saved = self.snapshot()
        chains = [[(i, _chain(x, h)) for i, h in x.first_of.items()] for x in self.sols]

        def parts(i, X, own, other):
            """Prefix costs in `own` (with robot i's first task) and suffix costs/feasibility in `other`."""
            X = np.asarray(X, dtype=np.int64)
            n = len(X)
            arc_own = p.subsequent[own][X[:-1], X[1:]]
            pre = np.zeros(n + 1)
            pre[1:] = first[i, X[0]] + np.concatenate([[0.0], np.cumsum(arc_own)])
            arc = p.subsequent[other][X[:-1], X[1:]]
            good = ok(arc)
            suf = np.zeros(n + 1)
            suf[:n - 1] = np.cumsum(np.where(good, arc, 0.0)[::-1])[::-1]
            bad = np.zeros(n + 1, dtype=bool)  # X[q:] not doable by `other`
            bad_arc = np.concatenate([~good, [False, False]])
            bad_task = np.concatenate([~elig[other, X], [False]])
            bad[:] = np.logical_or.accumulate((bad_arc | bad_task)[::-1])[::-1]
            return X, pre, suf, bad

        changed = set()
        for _ in range(rounds):
            moved = False
            for c in range(L):
                for d in range(c + 1, L):
                    for ai in range(len(chains[c])):
                        for bi in range(len(chains[d])):
                            a, A = chains[c][ai]
                            b, B = chains[d][bi]
                            if not A or not B:
                                continue  # emptied by an earlier exchange: its robot is free
                            A_, preA, sufA_d, badA = parts(a, A, c, d)
                            B_, preB, sufB_c, badB = parts(b, B, d, c)
                            nA, nB = len(A_), len(B_)
                            # new A' = A[:p] + B[q:] in class c; B' = B[:q] + A[p:] in class d
                            Sc, Sd = p.subsequent[c], p.subsequent[d]
                            linkA = np.zeros((nA + 1, nB + 1))  # into B[q] after A[p-1] (or robot a)
                            linkA[1:, :nB] = Sc[np.ix_(A_, B_)]
                            linkA[0, :nB] = first[a, B_]
                            linkB = np.zeros((nB + 1, nA + 1))
                            linkB[1:, :nA] = Sd[np.ix_(B_, A_)]
                            linkB[0, :nA] = first[b, A_]
                            linkB = linkB.T  # [p, q]
                            costA = preA[:, None] + np.where(ok(linkA), linkA, np.inf) + sufB_c[None, :]
                            costA[:, nB] = preA  # nothing of B moves over
                            costA[badB[None, :].repeat(nA + 1, 0)] = np.inf
                            costA[:, nB] = preA
                            costB = preB[None, :] + np.where(ok(linkB), linkB, np.inf) + sufA_d[:, None]
                            costB[nA, :] = preB
                            costB[badA[:, None].repeat(nB + 1, 1)] = np.inf
                            costB[nA, :] = preB
                            emptyA = np.zeros((nA + 1, nB + 1), dtype=bool)
                            emptyA[0, nB] = True
                            emptyB = np.zeros((nA + 1, nB + 1), dtype=bool)
                            emptyB[nA, 0] = True
                            costA[emptyA] = 0.0
                            costB[emptyB] = 0.0
                            d_rob = -(emptyA.astype(int) + emptyB.astype(int))
                            d_wok = -(emptyA * int(rest[a]) + emptyB * int(rest[b]))
                            d_dist = costA + costB - preA[nA] - preB[nB]
                            key = d_rob * 1e15 + d_wok * 1e12 + d_dist
                            key[nA, nB] = np.inf  # no change
                            key[0, 0] = np.inf  # whole chains swap robots: not a change of labels
                            k = int(np.argmin(key))
                            pp, qq = divmod(k, nB + 1)
                            if not key[pp, qq] < -1e-9:
                                continue
                            newA = A[:pp] + B[qq:]
                            newB = B[:qq] + A[pp:]
                            self.relabel({j: c for j in B[qq:]} | {j: d for j in A[pp:]})
                            chains[c][ai] = (a, newA)
                            chains[d][bi] = (b, newB)
                            changed |= {c, d}
                            moved = True
                    chains[c] = [x for x in chains[c] if x[1]]
                    chains[d] = [x for x in chains[d] if x[1]]
            if not moved:
                break
        return bool(changed) and self.commit_if_better(changed, saved)

    def covers_drop(self, changes: dict[int, int]) -> bool:
        """Whether relabelling `changes` lowers the sum of class covers (a lower bound on robots); always
        True while tasks are rejected, where covers do not tell what a move is worth."""
        if _rejected_set(self.sols):
            return True
        new = {}
        for j, d in changes.items():
            for c in (self.cls_of[j], d):
                new.setdefault(c, set(self.sets[c]))
            new[self.cls_of[j]].discard(j)
            new[d].add(j)
        K = self.K
        return sum(K.cover(c, frozenset(ts)) for c, ts in new.items()) < sum(
            K.cover(c, frozenset(self.sets[c])) for c in new)

    def priced_moves(self) -> list[tuple[tuple, int, int]]:
        """Every single move (task j to class d) of a task in a chain, with its estimated change of
        (robots, woken, distance) by removal and cheapest insertion (an upper bound on what the exact
        solves give), best first."""
        p, first, rest = self.p, self.p.first, self.p.is_rest()
        ok = lambda v: np.isfinite(v) & (v < p.kappa)
        nxt = [x.next_of for x in self.sols]
        prv = [{b: a for a, b in x.next_of.items()} for x in self.sols]
        robot_of = [{h: i for i, h in x.first_of.items()} for x in self.sols]
        in_chain = [set(x.first_of.values()) | set(x.next_of.values()) for x in self.sols]
        out = []
        for j in self.by_time:
            c = self.cls_of[j]
            if j not in in_chain[c]:
                continue
            Sc = self.S[c]
            a, b, i = prv[c].get(j), nxt[c].get(j), robot_of[c].get(j)
            enter = float(Sc[a, j]) if a is not None else float(first[i, j])
            if a is None and b is None:
                gain = (-1, -int(rest[i]), -enter)
            else:
                link = 0.0 if b is None else float(Sc[a, b]) if a is not None else float(first[i, b])
                if not ok(link):
                    continue
                gain = (0, 0, link - enter - (float(Sc[j, b]) if b is not None else 0.0))
            for d in self.others(j, c):
                cost, _ = _cheapest_insertion(p, self.S[d], j, nxt[d], robot_of[d], in_chain[d])
                est = (gain[0], gain[1], gain[2] + cost) if np.isfinite(cost) else (gain[0] + 1, gain[1], gain[2])
                out.append((est, j, d))
        out.sort(key=lambda m: (m[0], m[1], m[2]))
        return out

    def polish(self, repeat: int = RELOCATE_REPEAT) -> bool:
        """Tail exchanges and relocations on the chains of the exact solves, again while they help."""
        improved = False
        for _ in range(repeat):
            if not (self.exchange() | self.relocate()):
                break
            improved = True
        return improved

    def perturb(self, rng: np.random.Generator, n: int) -> None:
        picks = rng.choice(len(self.flexible), size=n, replace=False)
        changes = {}
        for i in picks:
            j = self.flexible[int(i)]
            opts = self.others(j, self.cls_of[j])
            changes[j] = opts[int(rng.integers(len(opts)))]
        self.assign(changes, keep_if_better=False)

    def descend(self, budget: int) -> None:
        K, p, L = self.K, self.p, self.L
        improved = True
        while improved and K.solves < budget:  # ends: every kept move strictly improves the score
            improved = False
            # 1. Dissolve chains, shortest first: each movable task goes to the other class whose
            #    cheapest feasible predecessor for it is nearest (saves a robot when it works).
            for c in range(L):
                for head in sorted(self.sols[c].first_of.values(), key=lambda h: _chain_len(self.sols[c], h)):
                    if K.solves >= budget:
                        break
                    if self.cls_of.get(head) != c:
                        continue
                    chain = [j for j in _chain(self.sols[c], head) if self.others(j, c)]
                    move = {j: min(self.others(j, c), key=lambda d: _entry_cost(
                        p, d, j, self.sets[d], self.robot_ok, K.cls)) for j in chain}
                    if len(self.flexible) > COVER_SCREEN_MIN and not self.covers_drop(move):
                        continue  # the class covers say no robot is saved: not worth three solves
                    improved |= self.assign(move)
            # 2. Single tasks: rejected ones first, to every other class that can do them; then the
            #    others in the order of their priced change (removal + cheapest insertion), skipping
            #    moves priced to need a new robot while nothing is rejected.
            rejected = _rejected_set(self.sols)
            for j in sorted(j for j in self.flexible if j in rejected):
                if K.solves >= budget:
                    break
                if any(self.assign({j: d}) for d in self.others(j, self.cls_of[j])):
                    improved = True
            for est, j, d in self.priced_moves():
                if K.solves >= budget:
                    break
                if est[0] > 0 and not _rejected_set(self.sols):
                    break
                if self.cls_of[j] != d and self.assign({j: d}):
                    improved = True
            if improved:
                continue
            # 3. Pairs due close together in time: swap their classes, or move both into a class where
            #    one can follow the other (a new two-task chain, or two tasks joining one chain).
            for a_i, j in enumerate(self.by_time):
                if K.solves >= budget:
                    break
                for m in self.by_time[a_i + 1:a_i + 1 + SWAP_WINDOW]:
                    c, d = self.cls_of[j], self.cls_of[m]
                    if c != d and self.elig[d, j] and self.elig[c, m] and self.assign({j: d, m: c}):
                        improved = True
                        break
                    if any(self.elig[e, j] and self.elig[e, m]
                           and self.S[e][j, m] < p.kappa and self.assign({j: e, m: e})
                           for e in range(L)):
                        improved = True
                        break


def _cheapest_insertion(p: Problem, Sd: "_ArcCosts", j: int, nxt: dict, robot_of: dict, in_chain: set):
    """Cheapest place for task j in a class's chains (its subsequent costs `Sd`, next-task map `nxt`,
    chain head -> robot `robot_of`): before a chain's first task, between two tasks, or after the
    last; (cost, where)."""
    if not in_chain:
        return np.inf, None
    kappa, first = p.kappa, p.first
    ok = lambda v: np.isfinite(v) & (v < kappa)
    opts = []
    ks = np.fromiter(nxt.keys(), dtype=np.int64, count=len(nxt))
    if len(ks):
        vs = np.fromiter(nxt.values(), dtype=np.int64, count=len(ks))
        x, y = Sd[ks, j], Sd[j, vs]
        val = np.where(ok(x) & ok(y), x + y - Sd[ks, vs], np.inf)
        k = int(np.argmin(val))
        opts.append((float(val[k]), ("mid", int(ks[k]), int(vs[k]))))
    hs = np.fromiter(robot_of.keys(), dtype=np.int64, count=len(robot_of))
    rs = np.fromiter(robot_of.values(), dtype=np.int64, count=len(hs))
    x, y = first[rs, j], Sd[j, hs]
    val = np.where(ok(x) & ok(y), x + y - first[rs, hs], np.inf)
    k = int(np.argmin(val))
    opts.append((float(val[k]), ("head", int(rs[k]), int(hs[k]))))
    tails = np.fromiter(in_chain - nxt.keys(), dtype=np.int64)
    x = Sd[tails, j]
    val = np.where(ok(x), x, np.inf)
    k = int(np.argmin(val))
    opts.append((float(val[k]), ("tail", int(tails[k]), -1)))
    return min(opts, key=lambda o: o[0])


def _rejected_set(sols) -> set:
    return {j for s in sols for j in s.rejected}


def _entry_cost(problem: Problem, c: int, j: int, members, robot_ok, cls) -> float:
    """The cheapest feasible way into task j within class c: a class-c robot or a class-c task."""
    best = problem.first[(cls == c) & robot_ok, j]
    best = float(best[_valid(best, problem.kappa)].min(initial=np.inf))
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


def _chain(sol: ClassSolution, head: int) -> list[int]:
    out = [head]
    while out[-1] in sol.next_of:
        out.append(sol.next_of[out[-1]])
    return out


def _chain_len(sol: ClassSolution, head: int) -> int:
    return len(_chain(sol, head))


# --- explanations ----------------------------------------------------------------------------------

def explain(problem: Problem, j: int, robot_ok: np.ndarray | None = None) -> Rejection:
    """Why no robot can do task j even alone: missing skill, unreachable, or too late (by how much)."""
    task = problem.tasks[j]
    robots = [r for k, r in enumerate(problem.robots) if robot_ok is None or robot_ok[k]]
    able = [r for r in robots if r.can_do(task)]
    if not able:
        have = sorted({s for r in robots for s in r.skills})
        return Rejection(task.id, RejectCode.MISSING_SKILL,
                         f"needs skills {sorted(task.skills)}; no available robot has them "
                         f"(fleet skills: {have or 'none'})")
    if problem.first_distance is None:
        return Rejection(task.id, RejectCode.INFEASIBLE,
                         "every robot's entry in the given first-task cost matrix is infeasible (kappa)")
    idx = {r.id: k for k, r in enumerate(problem.robots)}
    dist = {r.id: problem.first_distance[idx[r.id], j] for r in able}
    reach = [r for r in able if np.isfinite(dist[r.id])]
    if not reach:
        return Rejection(task.id, RejectCode.UNREACHABLE,
                         f"pick-up {task.pickup} or delivery {task.delivery} cannot be reached by any robot "
                         f"with the skills ({len(able)} tried, footprints inflated by their radius)")
    late = {r.id: float(problem.first_late[idx[r.id], j]) for r in reach}
    best = min(late, key=late.get)
    robot = problem.robots[idx[best]]
    busy = (f" (it is busy until t = {robot.available_at:.1f} s)"
            if robot.available_at is not None and robot.available_at > problem.now + 1e-6 else "")
    return Rejection(task.id, RejectCode.TOO_LATE,
                     f"{best}, the best placed robot with the skills{busy}, would arrive {late[best]:.1f} s after "
                     f"the delivery time {task.delivery_time:g} s", robot=best, short_by=late[best])


def _busy(problem: Problem, j: int, robot_ok: np.ndarray) -> Rejection:
    task = problem.tasks[j]
    fv = _valid(problem.first[:, j], problem.kappa) & robot_ok
    names = [problem.robots[i].id for i in np.nonzero(fv)[0]]
    shown = ", ".join(names[:4]) + (" ..." if len(names) > 4 else "")
    return Rejection(task.id, RejectCode.FLEET_BUSY,
                     f"only {len(names)} robot(s) could reach it in time ({shown}) and each is needed for "
                     f"other tasks at that time", robot=names[0] if names else None)


# --- assembling a plan ------------------------------------------------------------------------------

def _plan_from(problem: Problem, sols: list[ClassSolution], robot_ok: np.ndarray, method: str,
               solves: int, t0: float, pre_rejected: list[Rejection]) -> Plan:
    tasks, robots = problem.tasks, problem.robots
    by_robot: dict[int, list[str]] = {}
    distance = 0.0
    rejected = list(pre_rejected)
    for s in sols:
        nxt = s.next_of
        for i, j in s.first_of.items():
            chain = [tasks[j].id]
            while (j := nxt.get(j)) is not None:
                chain.append(tasks[j].id)
            by_robot[i] = chain
        distance += s.distance
        rejected += [_busy(problem, j, robot_ok) for j in s.rejected]
    chains = {robots[i].id: by_robot[i] for i in sorted(by_robot)}  # in robot order
    activated = [r.id for i, r in enumerate(robots) if i in by_robot and r.mode == Mode.REST]
    rest = [r.id for i, r in enumerate(robots) if i not in by_robot]
    return Plan(chains, activated, rest, rejected, distance, solves, (time.perf_counter() - t0) * 1e3, method)


def solve(problem: Problem, method: str = "lexicographic", *, candidates: int | None = CANDIDATES,
          budget: int = SEARCH_BUDGET, check: bool = True, time_limit: float = 600.0) -> Plan:
    """Plan `problem` with `method`; the plan is verified (PlanRejected if it fails) unless check=False.

    `budget` bounds the heterogeneous label search in class solves (deterministic: the same problem
    always gives the same plan, whatever the machine's load); `time_limit` bounds each MILP stage."""
    if method not in METHODS:
        raise SolveError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    t0 = time.perf_counter()
    M = len(problem.tasks)
    N = len(problem.robots)
    usable = np.array([r.mode != Mode.FAILED for r in problem.robots], dtype=bool)
    fv = _valid(problem.first, problem.kappa)
    if not usable.all():
        fv &= usable[:, None]
    alone = fv.any(axis=0) if N else np.zeros(M, dtype=bool)
    pre = [explain(problem, j, usable) for j in np.nonzero(~alone)[0]]
    tasks = np.nonzero(alone)[0]

    if method == "milp":
        from coordinator.milp import solve_milp

        sols, solves, optimal = solve_milp(problem, usable, tasks, time_limit)
        plan = _plan_from(problem, sols, usable, method, solves, t0, pre)
        plan.notes.append("MILP optimal" if optimal else
                          f"MILP stopped at its {time_limit:g} s time limit: best plan found, not proven optimal")
    elif method == "lexicographic":
        rest = problem.is_rest()
        weights = np.where(rest, 1.0 + 1.0 / (N + 1), 1.0)  # a robot costs 1 bound; waking one a little more
        sols, solves = _solve_consistent(problem, usable, weights, tasks, candidates, budget)
        plan = _plan_from(problem, sols, usable, method, solves, t0, pre)
    else:
        plan = _dream(problem, usable, tasks, candidates, budget, t0, pre)
    if check:
        verdict = verify(plan, problem)
        if not verdict.ok:
            raise PlanRejected(verdict)
    return plan


def _dream(problem: Problem, usable: np.ndarray, tasks: np.ndarray, candidates, budget, t0, pre) -> Plan:
    """Paper Algorithm 1 with class-consistent inner solves: active robots, then q woken ones."""
    rest = problem.is_rest()
    active = usable & ~rest
    zero = np.zeros(len(problem.robots))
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


# --- the paper's literal formulation, to measure its flaw ---------------------------------------------

def literal_orphans(problem: Problem) -> int:
    """Tasks that one LSA over the paper's literal (class, task) rows leaves unreachable from any robot.

    A task is orphaned when following predecessors from it never reaches a robot row of the class that
    the chain claims, i.e. a class-c row follows a task done by another class, or a cycle.
    """
    cls = problem.robot_class_index()
    M, N = len(problem.tasks), len(problem.robots)
    if M == 0:
        return 0
    due = np.array([t.delivery_time for t in problem.tasks])
    pred, _ = solve_class(problem.first, np.vstack(problem.subsequent), problem.kappa, np.zeros(N),
                          CANDIDATES if M > SPARSE_ABOVE else None, due)
    orphans = 0
    for j in range(M):
        if pred[j] < 0:
            continue  # rejected (kappa), not orphaned
        seen, k, claimed = set(), j, None
        ok = False
        while True:
            p = pred[k]
            if p < 0 or k in seen:
                break
            seen.add(k)
            if p < N:
                ok = claimed is None or cls[p] == claimed
                break
            c, k_prev = divmod(p - N, M)
            if claimed is not None and c != claimed:
                break
            claimed = c
            k = k_prev
        orphans += 0 if ok else 1
    return orphans
