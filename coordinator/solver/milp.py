"""The exact PJITD integer program with per-class flow conservation (scipy.optimize.milp, HiGHS).

Variables: x[i, j] (robot i starts with task j), y[c, k, j] (a class-c robot does j right after k),
r[j] (task j rejected); only feasible entries get a variable. Constraints:
  every task has exactly one predecessor or is rejected:   sum_i x_ij + sum_ck y_ckj + r_j = 1
  every robot starts at most one chain:                     sum_j x_ij <= 1
  class flow: a class-c edge may leave k only if a class-c robot does k:
      sum_j y_ckj <= sum_{i in c} x_ik + sum_k' y_ck'k
Two stages, so that no big-M weight spoils the tolerances: first the fewest rejections, robots and
woken robots (integer weights), then, with that held, the least distance.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.optimize import Bounds, LinearConstraint, milp

from coordinator.solver.assignment import BoolArray, ClassSolution, IntArray, _valid
from shared.costs import Problem


def solve_milp(problem: Problem, robot_ok: BoolArray, tasks: IntArray,
               time_limit: float = 600.0) -> tuple[list[ClassSolution], int, bool]:
    """The optimum for `tasks` (problem indices) with the robots in `robot_ok`, each stage limited to
    `time_limit` seconds: (class solutions, solves = 2, whether both stages were proven optimal)."""
    cls = problem.robot_class_index()
    L, N = len(problem.classes), len(problem.robots)
    T = [int(j) for j in tasks]
    M = len(T)
    if M == 0:
        return [ClassSolution({}, {}, [], 0.0) for _ in range(L)], 0, True
    rest = problem.is_rest()
    # Variables: x edges, y edges, r.
    xi_: list[int] = []
    xj_: list[int] = []
    xd: list[float] = []
    for i in np.nonzero(robot_ok)[0]:
        row = problem.first[i, T]
        for a in np.nonzero(_valid(row, problem.kappa))[0]:
            xi_.append(int(i))
            xj_.append(int(a))
            xd.append(float(row[a]))
    yc_: list[int] = []
    yk_: list[int] = []
    yj_: list[int] = []
    yd: list[float] = []
    for c in range(L):
        sub = problem.subsequent[c][np.ix_(T, T)]
        ks, js = np.nonzero(_valid(sub, problem.kappa))
        yc_ += [c] * len(ks)
        yk_ += ks.tolist()
        yj_ += js.tolist()
        yd += sub[ks, js].tolist()
    nx, ny = len(xi_), len(yk_)
    nv = nx + ny + M
    xi, xj, yc, yk, yj = (np.asarray(a, dtype=np.int64) for a in (xi_, xj_, yc_, yk_, yj_))
    dist = np.concatenate([np.asarray(xd), np.asarray(yd), np.zeros(M)])
    w_active, w_rest, w_reject = N + 1, N + 2, (N + 1) ** 2 + N + 2
    stage1 = np.concatenate([np.where(rest[xi], w_rest, w_active),
                             np.zeros(ny), np.full(M, w_reject)]).astype(float)

    rows: list[npt.NDArray[np.int64]] = []
    cols: list[npt.NDArray[np.int64]] = []
    vals: list[npt.NDArray[np.float64]] = []

    def add(r: npt.ArrayLike, c: npt.ArrayLike, v: npt.ArrayLike) -> None:
        rows.append(np.asarray(r))
        cols.append(np.asarray(c))
        vals.append(np.asarray(v, dtype=float))

    # (1) coverage, rows 0..M-1
    add(xj, np.arange(nx), np.ones(nx))
    add(yj, nx + np.arange(ny), np.ones(ny))
    add(np.arange(M), nx + ny + np.arange(M), np.ones(M))
    n1 = M
    # (2) one chain per robot
    robot_rows = {int(i): n1 + a for a, i in enumerate(np.nonzero(robot_ok)[0])}
    add([robot_rows[int(i)] for i in xi], np.arange(nx), np.ones(nx))
    n2 = n1 + len(robot_rows)
    # (3) class flow, row n2 + c*M + k
    add(n2 + yc * M + yk, nx + np.arange(ny), np.ones(ny))  # out of k
    add(n2 + yc * M + yj, nx + np.arange(ny), -np.ones(ny))  # into j (as a class-c successor)
    add(n2 + cls[xi] * M + xj, np.arange(nx), -np.ones(nx))  # into j as a class-c robot's first task
    n3 = n2 + L * M
    A = sp.csr_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n3, nv))
    lo = np.concatenate([np.ones(n1), np.full(n3 - n1, -np.inf)])
    hi = np.concatenate([np.ones(n1), np.ones(n2 - n1), np.zeros(n3 - n2)])
    cons = [LinearConstraint(A, lo, hi)]
    integrality = np.ones(nv)
    bounds = Bounds(0, 1)
    opts = {"time_limit": time_limit, "mip_rel_gap": 0.0}
    r1 = milp(stage1, constraints=cons, integrality=integrality, bounds=bounds, options=opts)
    if r1.x is None:
        raise RuntimeError(f"MILP stage 1 failed: {r1.message}")
    best1 = float(np.round(stage1 @ np.round(r1.x)))
    cons.append(LinearConstraint(sp.csr_array(stage1[None, :]), -np.inf, best1 + 0.5))
    r2 = milp(dist, constraints=cons, integrality=integrality, bounds=bounds,
              options={"time_limit": time_limit, "mip_rel_gap": 1e-9})
    x = np.round(r2.x if r2.x is not None else r1.x).astype(bool)
    optimal = r1.status == 0 and r2.status == 0  # 0: optimal; 1: time or iteration limit
    sols = [ClassSolution({}, {}, [], 0.0) for _ in range(L)]
    for a in np.nonzero(x[:nx])[0]:
        s = sols[cls[xi[a]]]
        s.first_of[int(xi[a])] = T[xj[a]]
        s.distance += dist[a]
    for b in np.nonzero(x[nx:nx + ny])[0]:
        s = sols[yc[b]]
        s.next_of[T[yk[b]]] = T[yj[b]]
        s.distance += dist[nx + b]
    rejected = [T[a] for a in np.nonzero(x[nx + ny:])[0]]
    sols[0].rejected.extend(rejected)
    return sols, 2, optimal
