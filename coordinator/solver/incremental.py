"""Incremental replans: a changed problem planned from the previous plan instead of from scratch.

`replan(problem, previous)` takes the previous plan's chains (by task and robot id) onto the new
problem, as far as the new matrices still allow each arc, and re-solves only the windows of tasks
(windows.py) around what changed: a new task, a task that left the plan (cancelled or started), a
chain cut where an arc no longer holds, a lost robot's chain (handed whole to the nearest unused
robot of its class that can start it, when there is one, else planned again task by task). Outside
those windows the chains are kept as they are; inside, the label search starts from the previous
labels and keeps only what scores better.

A heterogeneous repair (up to REPLAN_IMPROVE_MAX tasks) is then improved within a fixed work budget
(`ImproveBudget`, deterministic): every class is solved exactly on the repaired labels (one assignment
per class: the fewest robots, then the least distance, for the tasks each class holds; never worse than
the repaired chains, which are one of its solutions), then the shortest chains are dissolved by
insertion (`_LabelSearch.dissolve`: a chain whose every task fits into other chains of classes able to
do it saves its robot). Each step keeps only a better score, so the plan is never worse than the
repair, which is never worse than the previous plan plus what the change needs. One class skips it:
its windows are solved exactly already, and a whole-class solve is the full solve.

A repair keeps its fleet where a full solve may find a robot fewer by relabelling many tasks at once (after
a cancellation, most often). `saves_robot` is the caller's cue for that: FLEET_PROBE_ITERS iterations of
the full solve's coverage Lagrangian, started from the repair's labels (~0.13 s at 400 open tasks of three
classes); rounds.py then solves from scratch at once and keeps the better plan, as for a repair that grew.

When too much changed (more than REPLAN_MAX_SHARE of the
tasks to plan again, and more than REPLAN_MAX_CHANGES; or no previous plan) it solves from scratch:
a full `solve` is also what the caller runs as its periodic refresh. Below REPLAN_FULL_BELOW tasks a
full solve is cheap, so both run and the better plan is kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from coordinator.solver.assignment import BoolArray, ClassSolution, FloatArray, IntArray, _valid
from coordinator.solver.classsolve import _Classes
from coordinator.solver.eligibility import _eligible
from coordinator.solver.explanations import _busy
from coordinator.solver.labelsearch import _LabelSearch
from coordinator.solver.lagrangians import _coverage_lagrangian
from coordinator.solver.params import CANDIDATES
from coordinator.solver.planner import _plan_from, _prepare, solve
from coordinator.solver.windows import NONE, WindowParams, _Chains
from shared.costs import Problem
from shared.plan import Plan, Rejection
from shared.verify import PlanRejected, verify

REPLAN_BLOCK = 80  # tasks per repair window, centred on the change
REPLAN_MAX_SHARE = 0.25  # more changes than this share of the tasks (and than REPLAN_MAX_CHANGES): from scratch
REPLAN_MAX_CHANGES = 4
# a repair window's search: one window, so it may search harder than the rolling horizon's
REPLAN_PARAMS = WindowParams(block=REPLAN_BLOCK, overlap=0, descend=30, polish=2, peak_descend=60,
                             peak_fleet_covers=120)


@dataclass(frozen=True, slots=True)
class ImproveBudget:
    """The improvement step's work (deterministic, so the same replan gives the same plan whatever the
    machine's load): chains tried by the insertion dissolve, rounds of tail exchanges and relocations."""

    dissolve: int = 6
    fleet_covers: int = 0  # (0: no cover-based fleet phase; measured: no robot saved on the bench's stream)
    polish: int = 0  # (0: none; measured: 2 of 200 events within 0.5 % more, for twice the CPU time)
    descend: int = 0  # (0: none; measured: 10 exact solves cost 60 ms and saved no robot)


REPLAN_IMPROVE = ImproveBudget()
FLEET_PROBE_ITERS = 4  # coverage-Lagrangian iterations of `saves_robot` (measured on the bench's 400-task stream,
#                        seeds 7 and 1, 120 cancellations: 2 iterations found none of the 4 robots a full solve
#                        saved, 4 and 10 found all 4 and claimed none that it did not; 150 tasks: 4 of 6)
REPLAN_IMPROVE_MAX = 1000  # tasks up to which the improvement step runs (above, class solves are sparse)
REPLAN_FULL_BELOW = 120  # below this many tasks a full solve is cheap: both run, the better plan is kept


def replan(problem: Problem, previous: Plan | None, method: str = "lexicographic", *, check: bool = True,
           params: WindowParams = REPLAN_PARAMS, improve: ImproveBudget | None = REPLAN_IMPROVE) -> Plan:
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
    if improve and len(tasks) <= REPLAN_IMPROVE_MAX and ch.L > 1:
        sols, solves = _improve(problem, ch, ch.solutions(), usable, weights, tasks, improve)
        plan = _plan_from(problem, sols, usable, method, solves, t0, pre)
    else:
        plan = _plan_of(ch, usable, method, t0, pre)
    if len(tasks) < REPLAN_FULL_BELOW:
        full = solve(problem, method, check=False)
        if plan_score(full) < plan_score(plan):
            full.notes.append(how + "; the full solve did better")
            plan = full
    plan.notes.append(how)
    if check:
        verdict = verify(plan, problem)
        if not verdict.ok:
            raise PlanRejected(verdict)
    return plan


def _improve(problem: Problem, ch: _Chains, sols: list[ClassSolution], usable: BoolArray, weights: FloatArray,
             tasks: IntArray, budget: ImproveBudget) -> tuple[list[ClassSolution], int]:
    """The bounded improvement after the windows' repair (module docstring): every class solved
    exactly on the repaired labels, chains dissolved by insertion, then tail exchanges and relocations
    across classes. Each step keeps only what scores better, so the result is never worse than `sols`."""
    K = _Classes(problem, usable, weights, CANDIDATES)
    sets: list[set[int]] = [set() for _ in range(ch.L)]
    for j in np.nonzero(ch.label >= 0)[0].tolist():
        sets[int(ch.label[j])].add(j)
    search = _LabelSearch(problem, K, ch.elig, tasks, usable, sets)
    if not search.score <= K.score(sols):  # (never, but for ties broken by rounding: keep the repair)
        return sols, ch.solves + K.solves
    if budget.dissolve:
        search.dissolve(budget.dissolve)
    if budget.fleet_covers and search.score[1]:
        search.reduce_fleet(budget.fleet_covers)
    if budget.polish:
        search.polish(budget.polish)
    if budget.descend:
        search.descend(K.solves + budget.descend)
    return search.sols, ch.solves + K.solves


def _plan_of(ch: _Chains, robot_ok: BoolArray, method: str, t0: float, pre: list[Rejection]) -> Plan:
    """The Plan of the chains in `ch`: what `_plan_from(problem, ch.solutions(), ...)` gives (the same
    chains, rejections and distance, summed in the same order), without the class solutions' dicts."""
    p = ch.p
    ids = [t.id for t in p.tasks]
    nxt = ch.nxt.tolist()
    chains: dict[str, list[str]] = {}
    used = np.nonzero(ch.head >= 0)[0]
    for i, h in zip(used.tolist(), ch.head[used].tolist(), strict=True):  # in robot order
        chain, j = [], h
        while j >= 0:
            chain.append(ids[j])
            j = nxt[j]
        chains[p.robots[i].id] = chain
    distance = 0.0
    rejected = list(pre)
    planned = (ch.label >= 0) & ~ch.rejected
    for c in range(ch.L):
        js = np.nonzero(planned & (ch.label == c))[0]  # by task index, as _chain_distance sums
        pv = ch.prev[js]
        cost = np.empty(len(js))
        by_robot = pv <= -2
        cost[by_robot] = p.first[-pv[by_robot] - 2, js[by_robot]]
        if (~by_robot).any():
            cost[~by_robot] = np.asarray(ch.S[c][pv[~by_robot], js[~by_robot]], dtype=float)
        d = 0.0
        for x in cost.tolist():
            d += x
        distance += d
        rejected += [_busy(p, j, robot_ok) for j in np.nonzero(ch.rejected & (ch.label == c))[0].tolist()]
    mask = ch.head >= 0
    rest_mode = p.is_rest()
    activated = [p.robots[i].id for i in np.nonzero(mask & rest_mode)[0].tolist()]
    rest = [p.robots[i].id for i in np.nonzero(~mask)[0].tolist()]
    return Plan(chains, activated, rest, rejected, distance, ch.solves, (time.perf_counter() - t0) * 1e3, method)


def plan_score(plan: Plan) -> tuple[int, int, int, float]:
    """A plan's lexicographic score, lower is better: rejections, robots, woken robots, distance."""
    return len(plan.rejected), plan.robots_used, len(plan.activated), plan.total_distance


def grew(plan: Plan, problem: Problem, previous: Plan) -> bool:
    """Whether `plan` rejects more of the tasks still in `problem`, or uses more robots, than `previous`
    did for them: the caller's cue for a full refresh."""
    rejected, robots = _expected(problem, previous)
    ids = {t.id for t in problem.tasks}
    return (sum(1 for r in plan.rejected if r.task in ids), plan.robots_used) > (rejected, robots)


def saves_robot(plan: Plan, problem: Problem, iters: int = FLEET_PROBE_ITERS) -> bool:
    """Whether a full solve is likely to do with fewer robots than `plan` (a repair of `problem`, with as
    many rejections): `iters` iterations of the coverage Lagrangian (lagrangians.py: the full solve's
    own relabelling, which the repair's moves do not reach), its prices aimed at the plan's own score,
    and its labels covered by fewer robots. The caller's cue, after a task left the plan, for a full solve
    at once (~0.13 s of CPU at 400 open tasks of three classes). One class: False (its repair is exact)."""
    if len(problem.classes) < 2 or not plan.chains:
        return False
    usable, weights, tasks, _ = _prepare(problem)
    K = _Classes(problem, usable, weights, CANDIDATES)
    rindex = {r.id: i for i, r in enumerate(problem.robots)}
    tindex = {t.id: j for j, t in enumerate(problem.tasks)}
    sets: list[set[int]] = [set() for _ in problem.classes]
    for rid, chain in plan.chains.items():
        i = rindex.get(rid)
        if i is None:
            return False  # not a plan of this problem
        sets[int(K.cls[i])].update(tindex[t] for t in chain if t in tindex)
    known = [K.solve(c, frozenset(x)) for c, x in enumerate(sets)]
    labels, _, _ = _coverage_lagrangian(problem, usable, weights, _eligible(problem, usable), tasks, K, known, iters)
    if labels is None:
        return False
    score = K.score_sets(labels)
    return (score[0], score[1]) < (len(plan.rejected), plan.robots_used)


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
    plannable = (ch.pos >= 0).tolist()
    changed: list[int] = []
    orphans: list[list[int]] = []  # chains of robots that are gone, in the new problem's indices
    kept: list[tuple[int, list[int]]] = []  # chains of robots still there: (robot, tasks)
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
        kept.append((i, js))
    changed += _chains_onto(ch, kept)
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
    return _chains_onto(ch, [(i, js)])


def _chains_onto(ch: _Chains, chains: list[tuple[int, list[int]]]) -> list[int]:
    """`_chain_onto` for many chains (robot, tasks) at once: each class's arcs are looked up in one go.
    Chains are linked in the order given (a task in two chains: the later one is cut there)."""
    if not chains:
        return []
    kappa = ch.p.kappa
    arc_ok: list[BoolArray | None] = [None] * len(chains)
    for c in range(ch.L):
        at = [k for k, (i, js) in enumerate(chains) if int(ch.cls[i]) == c and len(js) > 1]
        if not at:
            continue
        a = np.concatenate([np.asarray(chains[k][1][:-1], dtype=np.int64) for k in at])
        b = np.concatenate([np.asarray(chains[k][1][1:], dtype=np.int64) for k in at])
        ok = _valid(np.asarray(ch.S[c][a, b], dtype=float), kappa)
        off = 0
        for k in at:
            n = len(chains[k][1]) - 1
            arc_ok[k] = ok[off:off + n]
            off += n
    cuts: list[int] = []
    for k, (i, js) in enumerate(chains):
        c = int(ch.cls[i])
        J = np.asarray(js, dtype=np.int64)
        good = (ch.label[J] == NONE) & ch.elig[c, J]  # (a task twice in the plan: the second is cut)
        good[0] &= bool(ch.fv[i, J[0]])
        arcs = arc_ok[k]
        if arcs is not None:
            good[1:] &= arcs
        n = int(np.argmin(good)) if not good.all() else len(J)
        if n:
            ch.head[i], ch.prev[J[0]] = J[0], -(i + 2)
            ch.nxt[J[:n - 1]], ch.prev[J[1:n]] = J[1:n], J[:n - 1]
            ch.label[J[:n]] = c
        if n < len(J):
            cuts.append(int(ch.pos[J[n]]))
    return cuts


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
