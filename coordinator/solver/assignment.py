"""One robot class solved exactly: the paper's linear sum assignment (dense LSA or sparse matching)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, TypeAlias, overload

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import min_weight_full_bipartite_matching

from coordinator.solver.params import SPARSE_ABOVE

FloatArray: TypeAlias = npt.NDArray[np.float64]
IntArray: TypeAlias = npt.NDArray[np.integer[Any]]  # indices (np.nonzero gives intp, most code int64)
BoolArray: TypeAlias = npt.NDArray[np.bool_]
Matrix: TypeAlias = Any  # a dense FloatArray or a scipy sparse array (scipy has no type stubs)
# (pred, distance) or, with col_costs=True, (pred, distance, per-column distance)
ClassSolve: TypeAlias = tuple[IntArray, float] | tuple[IntArray, float, FloatArray]


@dataclass(slots=True)
class ClassSolution:
    """One class's chains: each used robot's first task, each task's successor, the rejected tasks, and
    the distance of the used entries (cost-matrix units, metres on the demo maps)."""

    first_of: dict[int, int]  # robot row (problem index) -> first task (problem index)
    next_of: dict[int, int]  # task -> following task
    rejected: list[int]
    distance: float

    @property
    def robots(self) -> int:
        """Robots used (chains)."""
        return len(self.first_of)


def _valid(a: FloatArray, kappa: float) -> BoolArray:
    return np.isfinite(a) & (a < kappa)


def _dense(sub: Matrix) -> FloatArray:
    """A dense copy; a sparse matrix's absent entries (infeasible or pruned) become inf."""
    if not sp.issparse(sub):
        return np.array(sub, dtype=float)
    coo = sp.coo_array(sub)
    out = np.full(coo.shape, np.inf)
    out[coo.row, coo.col] = coo.data
    return out


def _pred_lists(sub: Matrix, M: int) -> tuple[IntArray, IntArray, IntArray, FloatArray, IntArray]:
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


def _task_graph(first: FloatArray, fv: BoolArray, w: FloatArray, reject: float, ptr: IntArray, ns: IntArray,
                k: IntArray, sd: FloatArray, js: IntArray, K: int) -> Matrix:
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
        before: IntArray = ns - np.bincount(js[after], minlength=M)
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


def _take(sub: Matrix, idx: IntArray) -> Matrix:
    """sub[idx][:, idx] for a dense matrix or a sparse one (whose stored entries are the feasible ones)."""
    if len(idx) == sub.shape[0] and np.array_equal(idx, np.arange(len(idx))):
        return sub  # every task: nothing to take
    if sp.issparse(sub):
        return sp.csr_array(sub)[idx][:, idx]
    return sub[np.ix_(idx, idx)]


@overload
def _solve_assignment(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                      candidates: int | None = None, order: FloatArray | None = None,
                      col_costs: Literal[False] = False) -> tuple[IntArray, float]: ...
@overload
def _solve_assignment(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                      candidates: int | None = None, order: FloatArray | None = None, *,
                      col_costs: Literal[True]) -> tuple[IntArray, float, FloatArray]: ...
@overload
def _solve_assignment(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                      candidates: int | None = None, order: FloatArray | None = None,
                      col_costs: bool = False) -> ClassSolve: ...
def _solve_assignment(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                      candidates: int | None = None, order: FloatArray | None = None,
                      col_costs: bool = False) -> ClassSolve:
    """`solve_class` without the rolling horizon: one exact assignment."""
    R, M = first.shape
    if M == 0:
        return np.zeros(0, dtype=np.int64), 0.0
    K = sub.shape[0]
    sparse_in = sp.issparse(sub)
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


def _prune(sub: FloatArray, valid: BoolArray, k: int, order: FloatArray | None = None) -> Matrix:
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
