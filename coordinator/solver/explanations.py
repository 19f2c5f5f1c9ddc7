"""Why a task is rejected: the reasons a plan gives for the tasks it leaves out."""

from __future__ import annotations

from typing import cast

import numpy as np

from coordinator.solver.assignment import BoolArray, FloatArray, _valid
from shared.costs import Problem
from shared.plan import RejectCode, Rejection


def explain(problem: Problem, j: int, robot_ok: BoolArray | None = None) -> Rejection:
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
    first_late = cast(FloatArray, problem.first_late)  # set whenever first_distance is
    late = {r.id: float(first_late[idx[r.id], j]) for r in reach}
    best = min(late, key=lambda r: late[r])
    robot = problem.robots[idx[best]]
    busy = (f" (it is busy until t = {robot.available_at:.1f} s)"
            if robot.available_at is not None and robot.available_at > problem.now + 1e-6 else "")
    return Rejection(task.id, RejectCode.TOO_LATE,
                     f"{best}, the best placed robot with the skills{busy}, would arrive {late[best]:.1f} s after "
                     f"the delivery time {task.delivery_time:g} s", robot=best, short_by=late[best])


def _busy(problem: Problem, j: int, robot_ok: BoolArray) -> Rejection:
    """Task j is feasible alone but lost to the fleet's other work (FLEET_BUSY)."""
    task = problem.tasks[j]
    fv = _valid(problem.first[:, j], problem.kappa) & robot_ok
    able = np.nonzero(fv)[0]
    names = [problem.robots[i].id for i in able]
    shown = ", ".join(names[:4]) + (" ..." if len(names) > 4 else "")
    # The robot named is the best placed of them, as for TOO_LATE: the earliest arrival (the cheapest
    # entry when only cost matrices were given).
    score = problem.first[able, j] if problem.first_late is None else problem.first_late[able, j]
    best = problem.robots[int(able[int(np.argmin(score))])].id if len(able) else None
    return Rejection(task.id, RejectCode.FLEET_BUSY,
                     f"only {len(names)} robot(s) could reach it in time ({shown}) and each is needed for "
                     f"other tasks at that time", robot=best)
