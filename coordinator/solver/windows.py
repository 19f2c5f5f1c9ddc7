"""Time windows for the heterogeneous label search: large instances, and repairs of a plan.

The plan is held as chains over the whole problem (`_Chains`). A window is a range of tasks in
delivery-time order, re-solved as a small heterogeneous problem of its own (`_Chains.window`) with
everything outside it fixed:
- rows: every chain's last task before the window (a free row: its first-task costs are its class's
  subsequent costs from that task, and using it costs no robot, since the chain has one already),
  the robots whose chains start inside the window or after it, and robots without a chain, pruned
  to the WINDOW_FRESH nearest per task and class (active and rest ones apart);
- columns: the window's tasks, and the first task after the window of every chain that reaches
  past it (its head), held to its chain's class, so the window may hand a chain's tail to another
  robot of that class but never drops it.
The current chains are a solution of that problem, and the label search starts from their labels
and keeps only what scores better (rejections, robots, woken robots, distance), so a window never
makes the plan worse.

Large instances (`_solve_windows`) are built forward, window by window (WINDOW_BLOCK tasks, the
last WINDOW_OVERLAP of each solved again by the next one, like the one-class horizon in
horizon.py), then improved by sweeps of windows over the whole plan. A change to a plan (a new
task, a cancelled one, a lost robot) is repaired by the windows around it (incremental.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from coordinator.solver.assignment import BoolArray, ClassSolution, FloatArray, IntArray, Matrix, _dense, _valid
from coordinator.solver.classsolve import _Classes
from coordinator.solver.eligibility import _eligible, _packings
from coordinator.solver.labelsearch import _ArcCosts, _LabelSearch
from coordinator.solver.lagrangians import _coverage_lagrangian, _distance_lagrangian
from shared.costs import Problem

WINDOWS_ABOVE = 1000  # heterogeneous searches over more tasks than this go window by window (build_problem's
#                      matrices are sparse there; at or below it the one search is better at the fleet)
WINDOW_BLOCK = 120  # tasks per window
WINDOW_OVERLAP = 20  # tasks at the end of a window solved again by the next one
WINDOW_FRESH = 1  # unused robots kept per task and class (the nearest active ones, and rest ones)
NONE = -1  # no task (prev, nxt, head) / not labelled yet


@dataclass(slots=True)
class WindowParams:
    """A window's search schedule (budgets in exact class solves and class covers) and the sweeps.
    Defaults measured on the bench's 2000- and 3000-task instances (tests/bench/README.md)."""

    block: int = WINDOW_BLOCK
    overlap: int = WINDOW_OVERLAP
    fresh: int = WINDOW_FRESH
    fresh_rejected: int = 3  # ... per task the chains cannot do, when a window needs robots of its own
    hybrids: int = 3  # starts: the current labels, each with one packing's labels for tasks without one
    packings: bool = False  # the packings on their own too (they lose to the hybrids)
    prepay: bool = True  # the robots each class needs for the tasks only it can do cost nothing
    cover_iters: int = 0  # coverage Lagrangian steps (0: skip it)
    fleet_covers: int = 60  # covers the fleet phase may spend
    polish: int = 1  # rounds of tail exchanges and relocations
    distance_iters: int = 0  # distance Lagrangian steps (0: skip it)
    descend: int = 15  # exact class solves the descent may spend
    # windows that need robots of their own (their best start uses some) may search harder for fewer:
    peak_cover_iters: int = 0
    peak_fleet_covers: int = 60
    peak_descend: int = 30
    peak_distance_iters: int = 0
    sweeps: int = 0  # improvement sweeps over the whole plan after the forward pass
    sweep_block: int = 0  # their windows (0: block)


def _rows(S: Matrix, ks: IntArray, cols: IntArray) -> FloatArray:
    """S[ks][:, cols] as a dense array (absent sparse entries are inf)."""
    if not sp.issparse(S):
        return np.asarray(S[np.ix_(ks, cols)], dtype=float)
    return _dense(sp.csr_array(S)[ks][:, cols])


class _Chains:
    """Class-consistent chains over a whole problem, changed window by window.

    prev[j]: the task before j, or -(i + 2) when robot i does j first, or NONE; nxt[j]: the task after
    j or NONE; head[i]: robot i's first task or NONE; label[j]: the class of j's chain (or of its
    rejection), NONE while j is not planned; rejected[j]."""

    def __init__(self, problem: Problem, robot_ok: BoolArray, weights: FloatArray, tasks: IntArray,
                 fresh: int = WINDOW_FRESH) -> None:
        p = self.p = problem
        M, N = len(p.tasks), len(p.robots)
        self.robot_ok, self.weights, self.fresh = robot_ok, np.asarray(weights, dtype=float), fresh
        self.prepaid: list[int] | None = None  # per class: robots any plan needs (their use is free)
        self.cls = p.robot_class_index()
        self.rest = p.is_rest()
        self.L = len(p.classes)
        self.due = np.array([t.delivery_time for t in p.tasks], dtype=float)
        tasks = np.asarray(tasks, dtype=np.int64)
        self.order = tasks[np.argsort(self.due[tasks], kind="stable")]  # the tasks to plan, by delivery time
        self.pos = np.full(M, -1, dtype=np.int64)
        self.pos[self.order] = np.arange(len(self.order))
        self.prev = np.full(M, NONE, dtype=np.int64)
        self.nxt = np.full(M, NONE, dtype=np.int64)
        self.head = np.full(N, NONE, dtype=np.int64)
        self.label = np.full(M, NONE, dtype=np.int64)
        self.rejected = np.zeros(M, dtype=bool)
        self.fv = _valid(p.first, p.kappa) & robot_ok[:, None]
        self.elig = _eligible(p, robot_ok)  # which classes can do each task at all
        self._S: list[_ArcCosts] | None = None
        self.solves = 0
        # a robot of each class: what a window's free rows are, as Problem robots (only the class counts)
        self.representative = [int(np.nonzero(self.cls == c)[0][0]) for c in range(self.L)]

    @property
    def S(self) -> list[_ArcCosts]:
        """Per class, its subsequent costs by index (built on first use)."""
        if self._S is None:
            self._S = [_ArcCosts(x) for x in self.p.subsequent]
        return self._S

    # --- the plan -----------------------------------------------------------------------------
    def solutions(self) -> list[ClassSolution]:
        """The chains as class solutions of the whole problem (distances from its matrices)."""
        out = []
        for c in range(self.L):
            robots = np.nonzero((self.head >= 0) & (self.cls == c))[0]
            first_of = dict(zip(robots.tolist(), self.head[robots].tolist(), strict=True))
            ks = np.nonzero((self.nxt >= 0) & (self.label == c))[0]
            next_of = dict(zip(ks.tolist(), self.nxt[ks].tolist(), strict=True))
            rej = np.nonzero(self.rejected & (self.label == c))[0].tolist()
            out.append(ClassSolution(first_of, next_of, rej, _chain_distance(self.p, c, first_of, next_of)))
        return out

    def load(self, sols: list[ClassSolution]) -> None:
        """Take chains from class solutions over this problem (e.g. a previous plan's)."""
        for c, s in enumerate(sols):
            for i, j in s.first_of.items():
                self.head[i], self.prev[j], self.label[j] = j, -(i + 2), c
            for k, j in s.next_of.items():
                self.nxt[k], self.prev[j], self.label[j], self.label[k] = j, k, c, c
            for j in s.rejected:
                self.rejected[j], self.label[j] = True, c

    def unplan(self, j: int) -> None:
        """Take task j out of the plan: its neighbours join up when the matrices allow it, else the
        tasks after it are unplanned too (the windows plan them again)."""
        if self.label[j] == NONE:
            return
        if self.rejected[j]:
            self.rejected[j], self.label[j] = False, NONE
            return
        a, b, c = int(self.prev[j]), int(self.nxt[j]), int(self.label[j])
        self.prev[j] = self.nxt[j] = self.label[j] = NONE
        if a >= 0:
            self.nxt[a] = NONE
        elif a <= -2:
            self.head[-a - 2] = NONE
        if b < 0:
            return
        self.prev[b] = NONE
        if a >= 0:
            ok = bool(_valid(np.asarray(self.S[c][a, b]), self.p.kappa))
        elif a <= -2:
            ok = bool(self.fv[-a - 2, b])
        else:
            ok = False
        if ok:
            self._link(a, b)
            return
        while b >= 0:  # no arc: the rest of the chain is planned again
            nb = int(self.nxt[b])
            self.prev[b] = self.nxt[b] = self.label[b] = NONE
            b = nb

    def _link(self, a: int, b: int) -> None:
        if a >= 0:
            self.nxt[a] = b
        else:
            self.head[-a - 2] = b
        self.prev[b] = a

    def drop_robot(self, i: int) -> None:
        """Robot i can no longer be used: its chain is unplanned (the windows plan it again)."""
        j = int(self.head[i])
        self.head[i] = NONE
        while j >= 0:
            nb = int(self.nxt[j])
            self.prev[j] = self.nxt[j] = self.label[j] = NONE
            j = nb

    # --- one window ---------------------------------------------------------------------------
    def window(self, a: int, b: int, prm: WindowParams) -> bool:
        """Re-solve the tasks at positions [a, b) of the delivery order, everything else fixed (module
        docstring); unplanned tasks there are planned. Returns whether the window's plan changed.

        The window is first solved without the unused robots (but those that prepaid robots give,
        see `prepaid`): when its chains can do its tasks, a robot of its own would only cost one.
        Only if its best start rejects a task are they added."""
        order, pos = self.order, self.pos
        a, b = max(0, a), min(len(order), b)
        if a >= b:
            return False
        inside = order[a:b]
        # chain ends before the window: planned, not rejected, the next task (if any) at or after a
        planned = (self.label >= 0) & ~self.rejected
        before = order[:a]
        nx = self.nxt[before]
        ends = before[planned[before] & ((nx < 0) | (pos[np.maximum(nx, 0)] >= a))]
        # heads after the window: the first task at or after b of a chain that comes from before b
        after = order[b:]
        pv = self.prev[after]
        tail = after[planned[after] & ((pv <= -2) | ((pv >= 0) & (pos[np.maximum(pv, 0)] < b)))]
        heads = tail[pos[tail] >= b]
        cols = np.concatenate([inside, heads])
        n_in = len(inside)
        # robots whose chain starts at or after a (their rows are paid, but for prepaid ones)
        chained = np.nonzero(self.head >= 0)[0]
        late = chained[pos[self.head[chained]] >= a]
        ecls = self.label[ends]
        gifts = np.zeros(0, dtype=np.int64)  # (free rows of prepaid robots)
        prepaid = self.prepaid
        if prepaid is not None and any(prepaid[c] > int((ecls == c).sum()) for c in range(self.L)):
            fresh, votes = self._fresh(inside)
            rank = np.full(len(late), np.inf)  # late chains first, then unused robots nearest to most tasks
            pool, score = np.concatenate([late, fresh]), np.concatenate([rank, votes.astype(float)])
            picks = []
            for c in range(self.L):
                n = prepaid[c] - int((ecls == c).sum())
                mine = np.nonzero((self.cls[pool] == c) & self.robot_ok[pool])[0]
                if n > 0 and len(mine):
                    picks.append(pool[mine[np.argsort(-score[mine], kind="stable")[:n]]])
            if picks:
                gifts = np.concatenate(picks)
        elig = self.elig[:, cols].copy()
        elig[:, n_in:] = np.arange(self.L)[:, None] == self.label[cols[n_in:]][None, :]  # heads: their class
        rows = np.union1d(late, gifts)
        sub, ok, w, free, missing = self._problem(ends, rows, gifts, cols, n_in)
        count = [0]
        sols, need = _window_search(sub, ok, w, free, self.label[cols], elig, prm, count, probe=True)
        if sols is None:  # tasks the chains cannot do: add the unused robots nearest to them
            near, _ = self._fresh(cols[need], max(prm.fresh, prm.fresh_rejected))
            rows = np.union1d(rows, near)
            sub, ok, w, free, missing = self._problem(ends, rows, gifts, cols, n_in)
            sols, _ = _window_search(sub, ok, w, free, self.label[cols], elig, prm, count)
        self.solves += count[0]
        assert sols is not None
        if any(j >= n_in for s in sols for j in s.rejected):
            return False  # a head would be dropped (it never is unless rejections tie): keep the plan
        # write the window back: unlink it, then link as solved
        for e in ends:
            nb = int(self.nxt[e])
            if nb >= 0 and pos[nb] >= a:
                self.nxt[e] = NONE
        self.head[late] = NONE
        self.nxt[inside] = NONE
        self.prev[cols] = NONE
        self.rejected[inside] = False
        self.label[inside] = NONE
        owner = np.concatenate([ends, -(rows + 2), np.full(len(missing), NONE)])
        for c, s in enumerate(sols):
            for r, jj in s.first_of.items():
                self._link(int(owner[r]), int(cols[jj]))
            for kk, jj in s.next_of.items():
                self._link(int(cols[kk]), int(cols[jj]))
            for jj in s.rejected:
                self.rejected[cols[jj]] = True
            for jj in list(s.first_of.values()) + list(s.next_of.values()) + s.rejected:
                self.label[cols[jj]] = c
        return True

    def _problem(self, ends: IntArray, rows: IntArray, gifts: IntArray, cols: IntArray,
                 n_in: int) -> tuple[Problem, BoolArray, FloatArray, BoolArray, IntArray]:
        """The window's Problem: rows [chain ends, robots `rows`, a dead row per class without any],
        columns `cols` (the window's tasks, then the heads after it). Returns it, the usable rows,
        their weights, the free rows (chain ends and `gifts`) and the classes given dead rows."""
        p, L = self.p, self.L
        ecls = self.label[ends]
        hcls = self.label[cols[n_in:]]
        missing = np.setdiff1d(np.arange(L), np.concatenate([ecls, self.cls[rows]]))
        ne, nr = len(ends), len(rows)
        R = ne + nr + len(missing)
        first = np.full((R, len(cols)), p.kappa)
        for c in range(L):
            at = np.nonzero(ecls == c)[0]
            if len(at):
                first[at] = _rows(p.subsequent[c], ends[at], cols)
        first[ne:ne + nr] = p.first[np.ix_(rows, cols)]
        rcls = np.concatenate([ecls, self.cls[rows], missing])
        first[:, n_in:][rcls[:, None] != hcls[None, :]] = p.kappa  # a head stays in its class
        subs = []
        for c in range(L):
            S = _rows(p.subsequent[c], cols, cols)
            S[n_in:, :] = np.inf  # heads are last: what follows them is fixed
            S[:, n_in:][:, hcls != c] = np.inf
            subs.append(S)
        rep = self.representative
        robots = [p.robots[rep[c]] for c in ecls] + [p.robots[i] for i in rows] + [p.robots[rep[c]] for c in missing]
        sub = Problem(robots, [p.tasks[j] for j in cols], first, subs, p.kappa, p.now, p.speed_factor)
        free = np.concatenate([np.ones(ne, dtype=bool), np.isin(rows, gifts), np.zeros(len(missing), dtype=bool)])
        ok = np.concatenate([np.ones(ne, dtype=bool), self.robot_ok[rows], np.zeros(len(missing), dtype=bool)])
        w = np.where(free, 0.0, np.concatenate([np.zeros(ne), self.weights[rows], np.zeros(len(missing))]))
        return sub, ok, w, free, missing

    def _fresh(self, inside: IntArray, fresh: int | None = None) -> tuple[IntArray, IntArray]:
        """Robots without a chain: per class, the `fresh` nearest active ones and rest ones of each task
        in `inside` (sorted), and for each the tasks it is nearest to."""
        fresh = self.fresh if fresh is None else fresh
        unused = self.robot_ok & (self.head < 0)
        keep = np.zeros(len(unused), dtype=bool)
        count = np.zeros(len(unused), dtype=np.int64)
        f_all = self.fv[:, inside]
        for c in range(self.L):
            for group in (~self.rest, self.rest):
                cand = np.nonzero(unused & (self.cls == c) & group)[0]
                if len(cand) <= fresh:
                    keep[cand] = True
                    count[cand] += len(inside)
                    continue
                f = np.where(f_all[cand], self.p.first[np.ix_(cand, inside)], np.inf)
                near = np.argpartition(f, fresh - 1, axis=0)[:fresh]
                hit = np.isfinite(np.take_along_axis(f, near, axis=0))
                votes = np.bincount(near[hit], minlength=len(cand))
                pick = np.nonzero(votes)[0]
                keep[cand[pick]] = True
                count[cand[pick]] += votes[pick]
        out = np.nonzero(keep)[0]
        return out, count[out]


def _solve_windows(problem: Problem, robot_ok: BoolArray, weights: FloatArray, tasks: IntArray,
                   params: WindowParams | None = None) -> tuple[list[ClassSolution], int]:
    """Class-consistent chains for `tasks` by windows (module docstring): built forward, then
    improved by `params.sweeps` sweeps. Returns the class solutions and the exact class solves spent."""
    prm = params or WindowParams()
    ch = _Chains(problem, robot_ok, weights, tasks, prm.fresh)
    if prm.prepay:
        ch.prepaid = _forced_covers(problem, robot_ok, weights, tasks)
    M = len(ch.order)
    step = max(1, prm.block - prm.overlap)
    for s in range(0, M, step):
        ch.window(s, s + prm.block, prm)
        if s + prm.block >= M:
            break
    sb = prm.sweep_block or prm.block
    for sweep in range(prm.sweeps):
        off = (sb // 2) * (sweep % 2)  # alternate sweeps shift the cuts by half a window
        for s in range(-off, M, sb):
            ch.window(s, s + sb, prm)
    return ch.solutions(), ch.solves


def _forced_covers(problem: Problem, robot_ok: BoolArray, weights: FloatArray, tasks: IntArray) -> list[int]:
    """Per class, the fewest chains that cover the tasks only that class can do: a lower bound on the
    robots of that class in any plan that rejects none of them."""

    e = _eligible(problem, robot_ok)[:, tasks]
    K = _Classes(problem, robot_ok, weights, None)
    T = np.asarray(tasks, dtype=np.int64)
    only = e.sum(axis=0) == 1
    return [K.cover(c, frozenset(T[only & e[c]].tolist())) for c in range(len(problem.classes))]


def _chain_distance(p: Problem, c: int, first_of: dict[int, int], next_of: dict[int, int]) -> float:
    """The distance of chains (first tasks and successors) by the problem's matrices, summed in task order."""
    S = _ArcCosts(p.subsequent[c])
    cost: dict[int, float] = {}
    if first_of:
        r = np.fromiter(first_of.keys(), dtype=np.int64, count=len(first_of))
        j = np.fromiter(first_of.values(), dtype=np.int64, count=len(first_of))
        cost.update(zip(j.tolist(), p.first[r, j].tolist(), strict=True))
    if next_of:
        k = np.fromiter(next_of.keys(), dtype=np.int64, count=len(next_of))
        j = np.fromiter(next_of.values(), dtype=np.int64, count=len(next_of))
        cost.update(zip(j.tolist(), np.asarray(S[k, j], dtype=float).tolist(), strict=True))
    dist = 0.0
    for t in sorted(cost):
        dist += cost[t]
    return dist


def _window_search(sub: Problem, ok: BoolArray, w: FloatArray, free: BoolArray, labels: IntArray,
                   e: BoolArray, prm: WindowParams, solves: list[int],
                   probe: bool = False) -> tuple[list[ClassSolution] | None, IntArray]:
    """The label search on one window (`e`: which classes may do each task): the best of the packings
    and the current labels (`labels`, NONE for tasks not planned yet, which take packings'), then the
    fleet phase, tail
    exchanges and relocations, optionally the Lagrangians, and a bounded descent."""

    L = len(sub.classes)
    K = _Classes(sub, ok, w, None, free)
    able = e.any(axis=0)
    tasks = np.nonzero(able)[0]
    none = np.zeros(0, dtype=np.int64)
    if probe and not able.all():
        return None, np.nonzero(~able)[0]
    if not len(tasks):
        return [ClassSolution({}, {}, np.nonzero(~able)[0].tolist() if c == 0 else [], 0.0) for c in range(L)], none
    if L == 1:  # one class: its exact solve is the window's optimum
        sol = K.solve(0, frozenset(tasks.tolist()))
        solves[0] += K.solves
        if probe and sol.rejected:
            return None, np.asarray(sol.rejected, dtype=np.int64)
        return [ClassSolution(sol.first_of, sol.next_of, sol.rejected + np.nonzero(~able)[0].tolist(),
                              sol.distance)], none
    starts = _packings(sub, e, tasks, ok)
    if (labels >= 0).any():
        hybrid = []  # the current labels, and a packing's for tasks without one
        for pack in starts[:prm.hybrids]:
            base = {j: c for c, x in enumerate(pack) for j in x}
            sets: list[set[int]] = [set() for _ in range(L)]
            for j in tasks.tolist():
                c = int(labels[j])
                sets[c if c >= 0 and e[c, j] else base[j]].add(j)
            hybrid.append(sets)
        starts = hybrid + (starts if prm.packings else [])
    best = min(starts, key=K.score_sets)
    if probe and K.score_sets(best)[0]:
        solves[0] += K.solves  # it rejects tasks: the caller adds unused robots near them
        sols = [K.solve(c, frozenset(x)) for c, x in enumerate(best)]
        return None, np.array(sorted(j for x in sols for j in x.rejected), dtype=np.int64)
    peak = K.score_sets(best)[1] > 0  # robots to save (a window whose chains all come from before has none)
    cover_iters = prm.peak_cover_iters if peak else prm.cover_iters
    if cover_iters:
        known = [K.solve(c, frozenset(x)) for c, x in enumerate(best)]
        lab, _, _ = _coverage_lagrangian(sub, ok, w, e, tasks, K, known, iters=cover_iters)
        if lab is not None:
            starts.append(lab)
            best = min(starts, key=K.score_sets)
    search = _LabelSearch(sub, K, e, tasks, ok, best)
    if search.score[1]:
        search.reduce_fleet(prm.peak_fleet_covers if peak else prm.fleet_covers)
    search.polish(prm.polish)
    distance_iters = prm.peak_distance_iters if peak else prm.distance_iters
    if distance_iters:
        better = _distance_lagrangian(sub, ok, w, e, K, search, iters=distance_iters)
        if better is not None:
            search = _LabelSearch(sub, K, e, tasks, ok, better)
            search.polish(prm.polish)
    search.descend(K.solves + (prm.peak_descend if peak else prm.descend))
    sols = search.sols
    if not able.all():  # no row of the window can do these: rejected (as the whole problem would)
        s0 = sols[0]
        sols = [ClassSolution(s0.first_of, s0.next_of, s0.rejected + np.nonzero(~able)[0].tolist(), s0.distance)
                ] + sols[1:]
    solves[0] += K.solves
    return sols, none
