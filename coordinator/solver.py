"""PJITD solvers: pure functions over a `Problem`'s matrices (no transport, physics or storage).

Methods
- `lexicographic` (default): one assignment per robot class with an activation weight on every robot
  row (and a larger one on rest robots): fewest rejections, then fewest robots, then fewest woken
  robots, then least distance.
- `dream`: the paper's Algorithm 1: solve with the active robots, count the kappa assignments, wake that
  many rest robots nearest to those pick-ups, solve again, rest the robots left without work.
- `milp`: the exact integer program with per-class flow conservation (scipy.optimize.milp / HiGHS), in
  two stages (robots, then distance): the certificate for heterogeneous fleets.

Heterogeneous fleets. The paper's literal rows, one subsequent row per (class, task) in one assignment,
let a class-B row follow a task that a class-A robot executes, which orphans tasks
(`literal_orphans` measures it). Here every chain is built inside one class: tasks are labelled with a
class, each class is solved exactly on its own tasks, and labels are improved by moving tasks and whole
chains between classes while the lexicographic objective improves. Labels start from the literal
relaxation (the class of each task's predecessor row), which is a lower bound and usually close.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import min_weight_full_bipartite_matching

from shared.costs import Problem
from shared.model import Mode
from shared.plan import Plan, RejectCode, Rejection
from shared.verify import PlanRejected, verify

METHODS = ("lexicographic", "dream", "milp")
SPARSE_ABOVE = 300  # tasks in one class solve above which candidate edges are pruned
CANDIDATES = 12  # cheapest feasible predecessors kept per task in a sparse solve


class SolveError(ValueError):
    """Bad solver input (unknown method, inconsistent problem)."""


# --- one class: the paper's linear sum assignment ------------------------------------------------

@dataclass(slots=True)
class ClassSolution:
    first_of: dict[int, int]  # robot row (problem index) -> first task (problem index)
    next_of: dict[int, int]  # task -> following task
    rejected: list[int]
    distance: float

    @property
    def robots(self) -> int:
        return len(self.first_of)


def _valid(a: np.ndarray, kappa: float) -> np.ndarray:
    return np.isfinite(a) & (a < kappa)


def solve_class(first: np.ndarray, sub, kappa: float, robot_weight: np.ndarray,
                candidates: int | None = None) -> tuple[np.ndarray, float]:
    """Assign each column (task) one predecessor row: a robot (rows 0..R-1) or a task (rows R..R+M-1).

    `first` is [R, M], `sub` is [M, M] dense or a sparse matrix of feasible entries only. Returns
    pred[M] (row index, or -1 = rejected) and the distance of the used feasible entries. Infeasible
    entries cost more than any set of feasible ones, robot rows carry `robot_weight`, so the optimum
    minimises rejections, then the weighted robot count, then distance.
    """
    R, M = first.shape
    if M == 0:
        return np.zeros(0, dtype=np.int64), 0.0
    fv = _valid(first, kappa)
    dense_sub = not sp.issparse(sub)
    if dense_sub:
        sv = _valid(sub, kappa)
        col_max = np.maximum(np.where(fv, first, 0).max(axis=0, initial=0),
                             np.where(sv, sub, 0).max(axis=0, initial=0))
    else:
        sub = sp.csr_array(sub)
        col_max = np.where(fv, first, 0).max(axis=0, initial=0)
        if sub.nnz:
            col_max = np.maximum(col_max, sub.max(axis=0).toarray().ravel())
    bound = float(col_max.sum()) + 1.0
    w = np.asarray(robot_weight, dtype=float) * bound
    reject = (float(w.max(initial=0.0)) + bound) * (R + 1)

    use_sparse = (not dense_sub) or (candidates is not None and M > candidates * 4)
    if not use_sparse:
        C = np.full((R + M, M), reject)
        C[:R][fv] = (first + w[:, None])[fv]
        C[R:][sv] = sub[sv]
        rows, cols = linear_sum_assignment(C)
        used = C[rows, cols]
        pred = np.full(M, -1, dtype=np.int64)
        pred[cols] = rows
        pred[used >= reject] = -1
        ok = used < reject
        dist = float(used[ok].sum() - w[rows[ok & (rows < R)]].sum())
    else:
        if dense_sub:
            sub = _prune(sub, sv, candidates or CANDIDATES)
        fr, fc = np.nonzero(fv)
        sub = sub.tocoo()
        # Every column also gets a private reject row, so a full matching always exists.
        r = np.concatenate([fr, R + sub.row, R + M + np.arange(M)])
        c = np.concatenate([fc, sub.col, np.arange(M)])
        d = np.concatenate([first[fr, fc] + w[fr], sub.data, np.full(M, reject)]) + 1.0  # no zero weights
        G = sp.csr_matrix((d, (r, c)), shape=(R + 2 * M, M))
        rows, cols = min_weight_full_bipartite_matching(G)
        pred = np.full(M, -1, dtype=np.int64)
        keep = rows < R + M
        pred[cols[keep]] = rows[keep]
        used = np.asarray(G[rows[keep], cols[keep]]).ravel() - 1.0
        dist = float(used.sum() - w[rows[keep][rows[keep] < R]].sum())
    return pred, dist


def _prune(sub: np.ndarray, valid: np.ndarray, k: int):
    """Keep the k cheapest feasible predecessors of every task."""
    M = sub.shape[1]
    masked = np.where(valid, sub, np.inf)
    k = min(k, M)
    idx = np.argpartition(masked, k - 1, axis=0)[:k]
    cols = np.broadcast_to(np.arange(M), idx.shape)
    vals = masked[idx, cols]
    ok = np.isfinite(vals)
    return sp.coo_array((vals[ok], (idx[ok], cols[ok])), shape=sub.shape)


def _class_solution(pred: np.ndarray, robot_rows: np.ndarray, task_cols: np.ndarray, dist: float) -> ClassSolution:
    R = len(robot_rows)
    first_of, next_of, rejected = {}, {}, []
    for jj, p in enumerate(pred):
        j = int(task_cols[jj])
        if p < 0:
            rejected.append(j)
        elif p < R:
            first_of[int(robot_rows[p])] = j
        else:
            next_of[int(task_cols[p - R])] = j
    return ClassSolution(first_of, next_of, rejected, dist)


# --- the lexicographic objective over classes -----------------------------------------------------

class _Classes:
    """Per-class sub-problems of one Problem, solved on demand and memoised by task set."""

    def __init__(self, problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, candidates):
        self.p = problem
        self.cls = problem.robot_class_index()
        self.robot_ok = robot_ok  # robots that may be used
        self.weights = weights  # per robot: activation weight in units of the distance bound
        self.candidates = candidates
        self.memo: dict[tuple[int, frozenset], ClassSolution] = {}
        self.solves = 0

    def solve(self, c: int, tasks: frozenset) -> ClassSolution:
        key = (c, tasks)
        s = self.memo.get(key)
        if s is None:
            rows = np.nonzero((self.cls == c) & self.robot_ok)[0]
            cols = np.array(sorted(tasks), dtype=np.int64)
            first = self.p.first[np.ix_(rows, cols)] if len(cols) else np.zeros((len(rows), 0))
            sub = self.p.subsequent[c][np.ix_(cols, cols)] if len(cols) else np.zeros((0, 0))
            pred, dist = solve_class(first, sub, self.p.kappa, self.weights[rows],
                                     self.candidates if len(cols) > SPARSE_ABOVE else None)
            s = _class_solution(pred, rows, cols, dist)
            self.memo[key] = s
            self.solves += 1
        return s

    def score(self, sols: list[ClassSolution]) -> tuple:
        rest = self.p.is_rest()
        woken = sum(1 for s in sols for i in s.first_of if rest[i])
        return (sum(len(s.rejected) for s in sols), sum(s.robots for s in sols), woken,
                round(sum(s.distance for s in sols), 9))


def _eligible(problem: Problem, robot_ok: np.ndarray) -> np.ndarray:
    """[L, M]: class c can do task j as someone's first task (hence at all)."""
    cls = problem.robot_class_index()
    L, M = len(problem.classes), len(problem.tasks)
    fv = _valid(problem.first, problem.kappa) & robot_ok[:, None]
    out = np.zeros((L, M), dtype=bool)
    for c in range(L):
        out[c] = fv[cls == c].any(axis=0)
    return out


def _relaxation_labels(problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, elig: np.ndarray,
                       tasks: np.ndarray) -> np.ndarray:
    """The paper's literal rows in one solve; label each task with its predecessor row's class."""
    cls = problem.robot_class_index()
    L = len(problem.classes)
    rows = np.nonzero(robot_ok)[0]
    first = problem.first[np.ix_(rows, tasks)]
    subs = [problem.subsequent[c][np.ix_(tasks, tasks)] for c in range(L)]
    M = len(tasks)
    # Stack class rows: row R + c*M + k is "class c has just done task k".
    big = np.vstack(subs)
    pred, _ = solve_class_stacked(first, big, problem.kappa, weights[rows])
    labels = np.full(M, -1, dtype=np.int64)
    R = len(rows)
    for jj, p in enumerate(pred):
        if p < 0:
            continue
        labels[jj] = cls[rows[p]] if p < R else (p - R) // M
    # Tasks without a usable label take the eligible class whose best first entry is cheapest.
    for jj, j in enumerate(tasks):
        if labels[jj] < 0 or not elig[labels[jj], j]:
            cands = np.nonzero(elig[:, j])[0]
            best = min(cands, key=lambda c: problem.first[(cls == c) & robot_ok, j].min(initial=np.inf))
            labels[jj] = best
    return labels


def solve_class_stacked(first: np.ndarray, stacked: np.ndarray, kappa: float, robot_weight: np.ndarray):
    """Like solve_class, but with L*M task rows (the literal relaxation); sparse above SPARSE_ABOVE."""
    R, M = first.shape
    if M == 0:
        return np.zeros(0, dtype=np.int64), 0.0
    sv = _valid(stacked, kappa)
    if M > SPARSE_ABOVE:
        stacked = _prune(stacked, sv, CANDIDATES)
        return solve_class(first, stacked, kappa, robot_weight)
    fv = _valid(first, kappa)
    col_max = np.maximum(np.where(fv, first, 0).max(axis=0, initial=0),
                         np.where(sv, stacked, 0).max(axis=0, initial=0))
    bound = float(col_max.sum()) + 1.0
    w = robot_weight * bound
    reject = (float(w.max(initial=0.0)) + bound) * (R + 1)
    C = np.full((R + stacked.shape[0], M), reject)
    C[:R][fv] = (first + w[:, None])[fv]
    C[R:][sv] = stacked[sv]
    rows, cols = linear_sum_assignment(C)
    pred = np.full(M, -1, dtype=np.int64)
    pred[cols] = rows
    pred[C[rows, cols] >= reject] = -1
    return pred, 0.0


def _solve_consistent(problem: Problem, robot_ok: np.ndarray, weights: np.ndarray, tasks: np.ndarray,
                      candidates: int | None, budget_s: float) -> tuple[list[ClassSolution], int]:
    """Class-consistent chains for `tasks` (problem indices) with the robots in `robot_ok`."""
    L = len(problem.classes)
    K = _Classes(problem, robot_ok, weights, candidates)
    if L == 1 or len(tasks) == 0:
        return [K.solve(0, frozenset(int(j) for j in tasks))] + [
            ClassSolution({}, {}, [], 0.0) for _ in range(L - 1)], K.solves
    elig = _eligible(problem, robot_ok)
    labels = _relaxation_labels(problem, robot_ok, weights, elig, tasks)
    K.solves += 1
    sets = [set() for _ in range(L)]
    for jj, j in enumerate(tasks):
        sets[labels[jj]].add(int(j))
    sols = [K.solve(c, frozenset(sets[c])) for c in range(L)]
    best = K.score(sols)
    deadline = time.perf_counter() + budget_s

    def try_move(moving: set, src: int, dst: int) -> bool:
        nonlocal sols, best
        a = frozenset(sets[src] - moving)
        b = frozenset(sets[dst] | moving)
        trial = list(sols)
        trial[src], trial[dst] = K.solve(src, a), K.solve(dst, b)
        score = K.score(trial)
        if score < best:
            sets[src], sets[dst] = set(a), set(b)
            sols, best = trial, score
            return True
        return False

    improved = True
    while improved and time.perf_counter() < deadline:
        improved = False
        # 1. Rejected tasks that another class could do.
        for c in range(L):
            for j in list(sols[c].rejected):
                for d in np.nonzero(elig[:, j])[0]:
                    if d != c and j in sets[c] and try_move({j}, c, int(d)):
                        improved = True
                        break
        # 2. Dissolve whole chains into another class (saves a robot when it works).
        for c in range(L):
            if time.perf_counter() >= deadline:
                break
            for robot, head in sorted(sols[c].first_of.items(), key=lambda kv: _chain_len(sols[c], kv[1])):
                chain = set(_chain(sols[c], head))
                if not chain <= sets[c]:
                    continue
                for d in range(L):
                    if d != c and elig[d, list(chain)].all() and try_move(chain, c, d):
                        improved = True
                        break
                if time.perf_counter() >= deadline:
                    break
        # 3. Single chain heads (each one costs a robot or a long first leg).
        for c in range(L):
            if time.perf_counter() >= deadline:
                break
            for head in list(sols[c].first_of.values()):
                for d in np.nonzero(elig[:, head])[0]:
                    if d != c and head in sets[c] and try_move({head}, c, int(d)):
                        improved = True
                        break
    return sols, K.solves


def _chain(sol: ClassSolution, head: int) -> list[int]:
    out = [head]
    while out[-1] in sol.next_of:
        out.append(sol.next_of[out[-1]])
    return out


def _chain_len(sol: ClassSolution, head: int) -> int:
    return len(_chain(sol, head))


# --- explanations ----------------------------------------------------------------------------------

def explain(problem: Problem, j: int, robot_ok: np.ndarray | None = None) -> Rejection:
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
    late = {r.id: float(problem.first_late[idx[r.id], j]) for r in reach}
    best = min(late, key=late.get)
    return Rejection(task.id, RejectCode.TOO_LATE,
                     f"{best}, the best placed robot with the skills, would arrive {late[best]:.1f} s after the "
                     f"delivery time {task.delivery_time:g} s", robot=best, short_by=late[best])


def _busy(problem: Problem, j: int, robot_ok: np.ndarray) -> Rejection:
    task = problem.tasks[j]
    fv = _valid(problem.first[:, j], problem.kappa) & robot_ok
    names = [problem.robots[i].id for i in np.nonzero(fv)[0]]
    shown = ", ".join(names[:4]) + (" ..." if len(names) > 4 else "")
    return Rejection(task.id, RejectCode.FLEET_BUSY,
                     f"only {len(names)} robot(s) could reach it in time ({shown}) and each is needed for "
                     f"other tasks at that time", robot=names[0] if names else None)


# --- assembling a plan ------------------------------------------------------------------------------

def _plan_from(problem: Problem, sols: list[ClassSolution], robot_ok: np.ndarray, method: str,
               solves: int, t0: float, pre_rejected: list[Rejection]) -> Plan:
    chains: dict[str, list[str]] = {}
    distance = 0.0
    rejected = list(pre_rejected)
    for s in sols:
        for i, head in s.first_of.items():
            chains[problem.robots[i].id] = [problem.tasks[j].id for j in _chain(s, head)]
        distance += s.distance
        rejected += [_busy(problem, j, robot_ok) for j in s.rejected]
    order = {r.id: k for k, r in enumerate(problem.robots)}
    chains = dict(sorted(chains.items(), key=lambda kv: order[kv[0]]))
    activated = [r.id for r in problem.robots if r.mode == Mode.REST and r.id in chains]
    rest = [r.id for r in problem.robots if r.id not in chains]
    return Plan(chains, activated, rest, rejected, distance, solves, (time.perf_counter() - t0) * 1e3, method)


def solve(problem: Problem, method: str = "lexicographic", *, candidates: int | None = CANDIDATES,
          budget_s: float = 0.05, check: bool = True) -> Plan:
    """Plan `problem` with `method`; the plan is verified (PlanRejected if it fails) unless check=False."""
    if method not in METHODS:
        raise SolveError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    t0 = time.perf_counter()
    M = len(problem.tasks)
    N = len(problem.robots)
    usable = np.array([r.mode != Mode.FAILED for r in problem.robots], dtype=bool)
    fv = _valid(problem.first, problem.kappa) & usable[:, None]
    alone = fv.any(axis=0) if N else np.zeros(M, dtype=bool)
    pre = [explain(problem, j, usable) for j in np.nonzero(~alone)[0]]
    tasks = np.nonzero(alone)[0]

    if method == "milp":
        from coordinator.milp import solve_milp

        sols, solves = solve_milp(problem, usable, tasks)
        plan = _plan_from(problem, sols, usable, method, solves, t0, pre)
    elif method == "lexicographic":
        rest = problem.is_rest()
        weights = np.where(rest, 1.0 + 1.0 / (N + 1), 1.0)  # a robot costs 1 bound; waking one a little more
        sols, solves = _solve_consistent(problem, usable, weights, tasks, candidates, budget_s)
        plan = _plan_from(problem, sols, usable, method, solves, t0, pre)
    else:
        plan = _dream(problem, usable, tasks, candidates, budget_s, t0, pre)
    if check:
        verdict = verify(plan, problem)
        if not verdict.ok:
            raise PlanRejected(verdict)
    return plan


def _dream(problem: Problem, usable: np.ndarray, tasks: np.ndarray, candidates, budget_s, t0, pre) -> Plan:
    """Paper Algorithm 1 with class-consistent inner solves: active robots, then q woken ones."""
    rest = problem.is_rest()
    active = usable & ~rest
    zero = np.zeros(len(problem.robots))
    sols, solves = _solve_consistent(problem, active, zero, tasks, candidates, budget_s)
    infeasible = [j for s in sols for j in s.rejected]
    if infeasible:
        woken = np.zeros(len(problem.robots), dtype=bool)
        pool = usable & rest
        for j in infeasible:  # the nearest rest robot that can do it, one per infeasible task
            d = np.where(pool & ~woken & _valid(problem.first[:, j], problem.kappa), problem.first[:, j], np.inf)
            if np.isfinite(d.min(initial=np.inf)):
                woken[int(np.argmin(d))] = True
        if woken.any():
            sols, more = _solve_consistent(problem, active | woken, zero, tasks, candidates, budget_s)
            solves += more
            return _plan_from(problem, sols, active | woken, "dream", solves, t0, pre)
    return _plan_from(problem, sols, active, "dream", solves, t0, pre)


# --- the paper's literal formulation, to measure its flaw ---------------------------------------------

def literal_orphans(problem: Problem) -> int:
    """Tasks that one LSA over the paper's literal (class, task) rows leaves unreachable from any robot.

    A task is orphaned when following predecessors from it never reaches a robot row of the class that
    the chain claims, i.e. a class-c row follows a task done by another class, or a cycle.
    """
    cls = problem.robot_class_index()
    L, M, N = len(problem.classes), len(problem.tasks), len(problem.robots)
    if M == 0:
        return 0
    pred, _ = solve_class_stacked(problem.first, np.vstack(problem.subsequent), problem.kappa, np.zeros(N))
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
