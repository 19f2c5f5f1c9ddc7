"""Which robot classes can do which tasks, and the simple starting labellings built from that: shared by the
single heterogeneous search (heterogeneous.py) and the windowed one (windows.py), which it imports."""

from __future__ import annotations

import numpy as np

from coordinator.solver.assignment import BoolArray, IntArray, _valid
from shared.costs import Problem

__all__ = ["_eligible", "_packings"]


def _eligible(problem: Problem, robot_ok: BoolArray) -> BoolArray:
    """[L, M]: class c can do task j as someone's first task (hence at all)."""
    cls = problem.robot_class_index()
    L, M = len(problem.classes), len(problem.tasks)
    fv = _valid(problem.first, problem.kappa) & robot_ok[:, None]
    out = np.zeros((L, M), dtype=bool)
    for c in range(L):
        out[c] = fv[cls == c].any(axis=0)
    return out


def _packings(problem: Problem, elig: BoolArray, tasks: IntArray, robot_ok: BoolArray) -> list[list[set[int]]]:
    """Simple starting labellings: every flexible task to the class with the most tasks it must do
    anyway (pack into few classes), to the fastest class, and to the class with the most robots."""
    L = len(problem.classes)
    cls = problem.robot_class_index()
    T = np.asarray(tasks, dtype=np.int64)
    E = elig[:, T]
    only = E.sum(axis=0) == 1
    forced = E[:, only].sum(axis=1).astype(float)
    robots = np.array([((cls == c) & robot_ok).sum() for c in range(L)], dtype=float)
    speed = np.array([c.speed for c in problem.classes])
    out = []
    for key in (forced + 1e-3 * robots, speed, robots + 1e-3 * speed):
        lab = np.argmax(np.where(E, key[:, None], -np.inf), axis=0)  # the first able class of largest key
        out.append([set(T[lab == c].tolist()) for c in range(L)])
    return out
