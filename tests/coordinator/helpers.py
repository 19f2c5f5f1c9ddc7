"""Test helpers: registers, and cost rows computed exactly as an agent does (shared.costs)."""

from __future__ import annotations

import numpy as np

from shared.costs import KAPPA, first_row, subsequent_rows
from shared.model import Mode, Robot
from shared.msgs_fleet import CostRows, PlanRequest, Register, SubmitTask
from shared.paths import oracle_for
from shared.spec import RobotSpec


def register(rid, pose=(0.0, 0.0), speed=1.0, radius=0.3, skills=(), mode="active"):
    return Register(RobotSpec(rid, tuple(pose), speed, 1.0, radius, tuple(skills), mode, tuple(pose)))


def agent_rows(req: PlanRequest, reg: Register, omap=None) -> CostRows:
    """What an agent answers: its own first row at its availability, and its shard of class rows."""
    a = req.robots[reg.robot]
    spec = reg.spec
    robot = Robot(spec.id, (a.pose[0], a.pose[1]), spec.speed, spec.radius, frozenset(spec.skills), Mode(a.mode),
                  a.time)
    tasks = req.tasks.tasks()
    oracle = oracle_for(omap, spec.radius)
    fr = first_row(robot, tasks, oracle, req.t_ref, req.speed_factor)
    shard = req.shards.get(reg.robot, [])
    rows = subsequent_rows(robot.robot_class, tasks, shard, oracle, req.speed_factor) if shard else np.zeros((0, 0))
    return CostRows(req.plan_id, reg.robot, req.map_version, fr.cost.tolist(), fr.distance.tolist(),
                    fr.late.tolist(), {k: rows[i].tolist() for i, k in enumerate(shard)}, KAPPA, 0.1)


def submit(pickup, delivery, t, skills=(), tid=None, relative=False, load=0.0, unload=0.0):
    return SubmitTask(tuple(pickup), tuple(delivery), t, relative, load, unload, list(skills), tid)
