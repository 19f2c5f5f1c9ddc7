"""Rolling horizon: large sparse time-sorted class solves as a sequence of exact windows."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from coordinator.solver.assignment import FloatArray, IntArray, Matrix, _solve_assignment

HORIZON_ABOVE = 1500  # sparse class solves above this many tasks use the rolling horizon
HORIZON_BLOCK = 1000  # tasks per window of the rolling horizon (sparse, time-sorted problems)
HORIZON_OVERLAP = 0  # tasks at the end of a window re-solved by the next one


def solve_class_horizon(first: FloatArray, sub: Matrix, kappa: float, robot_weight: FloatArray,
                        block: int = HORIZON_BLOCK, overlap: int = HORIZON_OVERLAP) -> tuple[IntArray, float]:
    """Rolling horizon for large sparse problems whose tasks are sorted by delivery time.

    Windows of `block` tasks are solved in time order; only the first `block - overlap` tasks of a
    window are committed (the overlap lets them see what comes next). Robots not used yet and the
    chain ends of committed tasks (without a successor, not rejected) stay rows for later windows, so
    chains grow across windows; each window is an exact assignment of its own columns. Arguments and
    result as `solve_class`'s (`sub` sparse, one class).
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
        bp, _, bcost = _solve_assignment(f, inner, kappa, w, col_costs=True)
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
