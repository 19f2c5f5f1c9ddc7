"""From agents' cost rows to the assignment Problem (DESIGN §1): what a round's solver works on."""

from __future__ import annotations

from typing import cast

import numpy as np

from coordinator.records import Round
from shared.costs import KAPPA, Problem, subsequent_rows
from shared.maps import OccupancyMap
from shared.model import Fleet
from shared.paths import oracle_for

__all__ = ["assemble", "row_length", "subproblem"]


def row_length(v: object) -> int:
    """len() of a row: `Floats` fields hold a numpy array or a list (the annotation is only a marker)."""
    return len(cast("list[float]", v))


def assemble(rnd: Round, omap: OccupancyMap | None, speed_factor: float) -> tuple[Problem, list[str], int]:
    """The Problem from the received rows; agents without rows are left out, missing shard rows local.

    Returns (problem, agents missing, number of rows computed here).
    """
    included = [rid for rid in rnd.robots if rid in rnd.rows and rid not in rnd.lost]
    missing = sorted(rid for rid in rnd.robots if rid not in rnd.rows and rid not in rnd.lost)
    robots = [rnd.robots[rid] for rid in included]
    tasks = rnd.tasks
    m = len(tasks)
    first = np.empty((len(robots), m))
    dist = np.empty((len(robots), m))
    late = np.empty((len(robots), m))
    for i, rid in enumerate(included):
        cr = rnd.rows[rid]
        f = np.asarray(cr.first, dtype=float).reshape(m)
        first[i] = np.where(f >= cr.kappa, KAPPA, f)
        dist[i] = np.asarray(cr.first_distance, dtype=float).reshape(m)
        late[i] = np.asarray(cr.first_late, dtype=float).reshape(m)
    fleet = Fleet(robots)
    oracles = [oracle_for(omap, c.radius) for c in fleet.classes]
    local = 0
    subs = []
    for ci, c in enumerate(fleet.classes):
        sub = np.full((m, m), np.nan)
        for rid, cr in rnd.rows.items():
            r = rnd.robots.get(rid)
            if r is None or r.robot_class != c:
                continue
            for k, row in cr.rows.items():
                v = np.asarray(row, dtype=float)
                sub[k] = np.where(np.isfinite(v) & (v >= cr.kappa), KAPPA, v)
        todo = [k for k in range(m) if np.isnan(sub[k, 0])] if m else []
        if todo:
            sub[todo] = subsequent_rows(c, tasks, todo, oracles[ci], speed_factor, KAPPA)
            local += len(todo)
        subs.append(sub)
    problem = Problem(robots, tasks, first, subs, KAPPA, rnd.request.t_ref, speed_factor, dist, late,
                      oracles)
    return problem, missing, local


def subproblem(p: Problem, cols: list[int]) -> Problem:
    """The same robots with a subset of the tasks (columns)."""
    ix = np.asarray(cols, dtype=np.int64)
    sub = [s[np.ix_(ix, ix)] for s in p.subsequent]
    return Problem(p.robots, [p.tasks[j] for j in cols], p.first[:, ix], sub, p.kappa, p.now, p.speed_factor,
                   None if p.first_distance is None else p.first_distance[:, ix],
                   None if p.first_late is None else p.first_late[:, ix], p.oracles)
