"""The paper's literal formulation (one assignment over (class, task) rows), to measure its flaw."""

from __future__ import annotations

import numpy as np

from coordinator.solver.classsolve import solve_class
from coordinator.solver.params import CANDIDATES, SPARSE_ABOVE
from shared.costs import Problem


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
