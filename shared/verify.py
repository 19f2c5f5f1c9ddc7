"""The independent plan verifier: every plan is checked here before anyone sees it.

It does not reuse the solver's matrices where distances can be measured: it walks each chain with the
robot's own speed (times the planning speed factor) and distances from the robot's own distance oracle
(its footprint on the map). Only for problems given as explicit cost matrices (the paper's worked
examples) does it read distances from the matrices, since there is nothing else to measure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from shared.errors import PlanRejected
from shared.model import Mode

if TYPE_CHECKING:  # annotations only: at run time the verifier needs neither numpy nor the cost builder
    from shared.costs import Problem
    from shared.plan import Plan

# PlanRejected lives in shared.errors; it is re-exported here for the callers that import it with verify.
__all__ = ["EPS_D", "EPS_T", "PlanRejected", "TaskTimes", "Verdict", "verify"]

EPS_T = 1e-6  # seconds
EPS_D = 1e-3  # relative distance tolerance for the reported total


@dataclass(frozen=True, slots=True)
class TaskTimes:
    """When the verifier's walk does each step of one task: world time in seconds, distance in metres."""

    robot: str
    depart: float  # leaves the previous delivery (or its availability point)
    arrive_pickup: float
    leave_pickup: float  # after loading
    arrive_delivery: float  # earliest arrival; it then waits
    deliver: float  # = delivery_time
    free: float  # delivery_time + unload_time
    distance: float  # to the pick-up and on to the delivery

    def to_dict(self) -> dict[str, Any]:
        """Every field, floats rounded to 3 decimals."""
        return {k: round(getattr(self, k), 3) if isinstance(getattr(self, k), float) else getattr(self, k)
                for k in self.__slots__}


@dataclass(slots=True)
class Verdict:
    """The verifier's findings: every error (empty = valid), each task's times, the walked distance (m)."""

    errors: list[str] = field(default_factory=list)
    times: dict[str, TaskTimes] = field(default_factory=dict)
    distance: float = 0.0

    @property
    def ok(self) -> bool:
        """True if the plan has no error."""
        return not self.errors


def verify(plan: Plan, problem: Problem) -> Verdict:
    """Check coverage, robots, skills, timing and the reported distance of `plan` for `problem`.

    Timing uses each robot's speed times `problem.speed_factor` (m/s) from its availability in world time;
    a delivery more than EPS_T late is an error. Never raises for a bad plan: the caller decides (e.g.
    raises `PlanRejected`).
    """
    v = Verdict()
    err = v.errors.append
    tasks = {t.id: t for t in problem.tasks}
    index = {t.id: j for j, t in enumerate(problem.tasks)}
    robots = {r.id: r for r in problem.robots}
    rindex = {r.id: i for i, r in enumerate(problem.robots)}

    # Coverage: every task exactly once, planned or rejected.
    seen: dict[str, str] = {}
    for rid, chain in plan.chains.items():
        for tid in chain:
            if tid not in tasks:
                err(f"{rid}: unknown task {tid!r}")
            elif tid in seen:
                err(f"task {tid} appears twice ({seen[tid]} and {rid})")
            seen[tid] = rid
    for rej in plan.rejected:
        if rej.task not in tasks:
            err(f"rejected unknown task {rej.task!r}")
        elif rej.task in seen:
            err(f"task {rej.task} is both planned ({seen[rej.task]}) and rejected")
        elif not rej.reason:
            err(f"task {rej.task} rejected without a reason")
        seen[rej.task] = "rejected"
    for tid in tasks:
        if tid not in seen:
            err(f"task {tid} is neither planned nor rejected")

    # Robots and modes.
    for rid, chain in plan.chains.items():
        r = robots.get(rid)
        if r is None:
            err(f"chain for unknown robot {rid!r}")
            continue
        if r.mode == Mode.FAILED:
            err(f"chain for failed robot {rid}")
        if not chain:
            err(f"empty chain for {rid}")
        if r.mode == Mode.REST and rid not in plan.activated:
            err(f"rest robot {rid} has work but is not listed as activated")
    for rid in plan.activated:
        if rid not in robots or robots[rid].mode != Mode.REST:
            err(f"activated {rid} is not a rest robot")
        elif rid not in plan.chains:
            err(f"activated {rid} has no work")
    for rid in plan.rest:
        if rid in plan.chains:
            err(f"{rid} is sent to rest but has work")

    # Timing, skills, distance: walk each chain with the robot's own speed and distances.
    classes = problem.fleet.class_of
    for rid, chain in plan.chains.items():
        r = robots.get(rid)
        if r is None:
            continue
        speed = r.speed * problem.speed_factor
        oracle = problem.oracles[classes[rid]] if problem.oracles else None
        here, t = r.pose, r.available(problem.now)
        prev = None
        for tid in chain:
            task = tasks.get(tid)
            if task is None:
                break
            if not task.skills <= r.skills:
                err(f"{rid} lacks skills {sorted(task.skills - r.skills)} for {tid}")
            if oracle is not None:
                d = oracle.distance(here, task.pickup) + oracle.distance(task.pickup, task.delivery)
            else:  # explicit matrices: the only distances there are
                j = index[tid]
                d = (problem.first[rindex[rid], j] if prev is None
                     else problem.subsequent[classes[rid]][index[prev], j])
                if d >= problem.kappa:
                    err(f"{rid}: {prev or 'start'} -> {tid} is infeasible in the given cost matrix")
            if not math.isfinite(d):
                err(f"{rid}: {tid} is unreachable from {prev or 'its position'}")
                break
            d_pick = oracle.distance(here, task.pickup) if oracle is not None else None
            travel = d / speed
            arrive_delivery = t + travel + task.load_time
            if d_pick is not None:
                arrive_pickup = t + d_pick / speed
            else:
                arrive_pickup = t  # unknown split for explicit matrices: the total is what is checked
            if arrive_delivery > task.delivery_time + EPS_T:
                err(f"{rid} reaches {tid}'s delivery {arrive_delivery - task.delivery_time:.3f} s late")
            v.times[tid] = TaskTimes(rid, t, arrive_pickup, arrive_pickup + task.load_time,
                                     arrive_delivery, task.delivery_time, task.finish_time, d)
            v.distance += d
            here, t, prev = task.delivery, task.finish_time, tid

    if plan.chains and abs(v.distance - plan.total_distance) > EPS_D * max(1.0, v.distance):
        err(f"reported total distance {plan.total_distance:.3f} differs from the walked {v.distance:.3f}")
    return v
