"""Incremental replans: a changed problem planned from the previous plan instead of from scratch.

`replan(problem, previous)` takes the previous plan's chains (by task and robot id) onto the new
problem, as far as the new matrices still allow each arc, and re-solves only the windows of tasks
(windows.py) around what changed: a new task, a task that left the plan (cancelled or started), a
chain cut where an arc no longer holds, a lost robot's chain (handed whole to the nearest unused
robot of its class that can start it, when there is one, else planned again task by task). Outside
those windows the chains are kept as they are; inside, the label search starts from the previous
labels and keeps only what scores better. When too much changed (more than REPLAN_MAX_SHARE of the
tasks to plan again, and more than REPLAN_MAX_CHANGES; or no previous plan) it solves from scratch:
a full `solve` is also what the caller runs as its periodic refresh. Below REPLAN_FULL_BELOW tasks a
full solve is cheap, so both run and the better plan is kept.
"""

from __future__ import annotations

import time

import numpy as np

from coordinator.solver.assignment import BoolArray, IntArray, _valid
from coordinator.solver.planner import _plan_from, _prepare, solve
from coordinator.solver.windows import NONE, WindowParams, _Chains
from shared.costs import Problem
from shared.plan import Plan
from shared.verify import PlanRejected, verify

REPLAN_BLOCK = 80  # tasks per repair window, centred on the change
REPLAN_MAX_SHARE = 0.25  # more changes than this share of the tasks (and than REPLAN_MAX_CHANGES): from scratch
REPLAN_MAX_CHANGES = 4
# a repair window's search: one window, so it may search harder than the rolling horizon's
REPLAN_PARAMS = WindowParams(block=REPLAN_BLOCK, overlap=0, descend=30, polish=2, peak_descend=60,
                             peak_fleet_covers=120)
REPLAN_FULL_BELOW = 120  # below this many tasks a full solve is cheap: both run, the better plan is kept


def replan(problem: Problem, previous: Plan | None, method: str = "lexicographic", *, check: bool = True,
           params: WindowParams = REPLAN_PARAMS) -> Plan:
    """Plan `problem` from `previous` (module docstring); verified unless check=False. Only the
    lexicographic method repairs; the others, and a problem that changed too much, solve anew."""
    if previous is None or method != "lexicographic":
        return solve(problem, method, check=check)
    t0 = time.perf_counter()
    usable, weights, tasks, pre = _prepare(problem)
    ch = _Chains(problem, usable, weights, tasks, params.fresh)
    changed = _load(ch, previous)
    if len(changed) > max(REPLAN_MAX_CHANGES, REPLAN_MAX_SHARE * len(tasks)) or len(problem.classes) == 0:
        plan = solve(problem, method, check=check)
        plan.notes.append(f"replan: {len(changed)} of {len(tasks)} tasks changed, solved from scratch")
        return plan
    for a, b in _windows(changed, params.block, len(ch.order)):
        ch.window(a, b, params)
    how = f"replan: {len(changed)} change(s) repaired from the previous plan"
    plan = _plan_from(problem, ch.solutions(), usable, method, ch.solves, t0, pre)
    if len(tasks) < REPLAN_FULL_BELOW:
        full = solve(problem, method, check=False)
        if _plan_score(full) < _plan_score(plan):
            full.notes.append(how + "; the full solve did better")
            plan = full
    plan.notes.append(how)
    if check:
        verdict = verify(plan, problem)
        if not verdict.ok:
            raise PlanRejected(verdict)
    return plan


def _plan_score(plan: Plan) -> tuple[int, int, int, float]:
    return len(plan.rejected), plan.robots_used, len(plan.activated), plan.total_distance


def grew(plan: Plan, problem: Problem, previous: Plan) -> bool:
    """Whether `plan` rejects more of the tasks still in `problem`, or uses more robots, than `previous`
    did for them: the caller's cue for a full refresh."""
    rejected, robots = _expected(problem, previous)
    ids = {t.id for t in problem.tasks}
    return (sum(1 for r in plan.rejected if r.task in ids), plan.robots_used) > (rejected, robots)


def _expected(problem: Problem, previous: Plan) -> tuple[int, int]:
    """What the previous plan did that is still there: its rejections of tasks still in the problem and
    its robots whose chains keep a task (a chain whose tasks all left frees its robot)."""
    ids = {t.id for t in problem.tasks}
    rejected = sum(1 for r in previous.rejected if r.task in ids)
    robots = sum(1 for chain in previous.chains.values() if any(t in ids for t in chain))
    return rejected, robots


def _windows(changed: list[int], block: int, M: int) -> list[tuple[int, int]]:
    """Windows of `block` positions centred on each change, overlapping ones merged."""
    out: list[tuple[int, int]] = []
    for x in sorted(set(changed)):
        a, b = max(0, x - block // 2), min(M, x + (block + 1) // 2)
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def _load(ch: _Chains, previous: Plan) -> list[int]:
    """Put `previous`'s chains onto the problem of `ch`; returns the delivery-order positions of what
    changed (tasks new or no longer in a chain, cuts, handed-over chains)."""
    p = ch.p
    index = {t.id: j for j, t in enumerate(p.tasks)}
    rindex = {r.id: i for i, r in enumerate(p.robots)}
    plannable = ch.pos >= 0
    changed: list[int] = []
    orphans: list[list[int]] = []  # chains of robots that are gone, in the new problem's indices
    for rid, chain in previous.chains.items():
        js = []
        gap = False
        for tid in chain:
            j = index.get(tid)
            if j is not None and plannable[j]:
                if gap:  # a task left before this one: its neighbours join up here
                    changed.append(int(ch.pos[j]))
                    gap = False
                js.append(j)
            else:
                gap = True
        if gap and js:
            changed.append(int(ch.pos[js[-1]]))
        if not js:
            continue
        i = rindex.get(rid)
        if i is None or not ch.robot_ok[i]:
            orphans.append(js)
            continue
        changed += _chain_onto(ch, i, js)
    for js in orphans:
        i = _heir(ch, js)
        if i is None:
            changed += [int(ch.pos[j]) for j in js]
        else:
            changed += _chain_onto(ch, i, js) + [int(ch.pos[js[0]])]
    unplanned = ch.order[ch.label[ch.order] == NONE]
    changed += ch.pos[unplanned].tolist()
    return changed


def _chain_onto(ch: _Chains, i: int, js: list[int]) -> list[int]:
    """Link robot i's chain `js` as far as its class and the matrices allow; the rest stays unplanned.
    Returns the position of the cut, if any."""
    c = int(ch.cls[i])
    J = np.asarray(js, dtype=np.int64)
    good = (ch.label[J] == NONE) & ch.elig[c, J]  # (a task twice in the plan: the second is cut)
    good[0] &= bool(ch.fv[i, J[0]])
    if len(J) > 1:
        good[1:] &= _valid(np.asarray(ch.S[c][J[:-1], J[1:]], dtype=float), ch.p.kappa)
    n = int(np.argmin(good)) if not good.all() else len(J)
    if n:
        ch.head[i], ch.prev[J[0]] = J[0], -(i + 2)
        ch.nxt[J[:n - 1]], ch.prev[J[1:n]] = J[1:n], J[:n - 1]
        ch.label[J[:n]] = c
    return [] if n == len(J) else [int(ch.pos[J[n]])]


def _heir(ch: _Chains, js: list[int]) -> int | None:
    """The unused robot that can take the whole chain `js` over at the least cost to its first task:
    of a class able to do every task and arc of it, or None."""
    unused = ch.robot_ok & (ch.head < 0)
    best, best_cost = None, np.inf
    J = np.asarray(js, dtype=np.int64)
    for c in range(ch.L):
        if not ch.elig[c, J].all():
            continue
        if len(J) > 1 and not _valid(np.asarray(ch.S[c][J[:-1], J[1:]]), ch.p.kappa).all():
            continue
        cand: IntArray = np.nonzero(unused & (ch.cls == c) & ch.fv[:, J[0]])[0]
        if len(cand) == 0:
            continue
        cost = ch.p.first[cand, J[0]] + _wake(ch, cand)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best, best_cost = int(cand[k]), float(cost[k])
    return best


def _wake(ch: _Chains, cand: IntArray) -> BoolArray:
    """A large cost for rest robots, so an active one is preferred."""
    return np.where(ch.rest[cand], 1e9, 0.0)
