"""The heterogeneous label search: task-to-class labels improved by priced moves and exact class solves."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, TypeAlias, cast

import numpy as np
import scipy.sparse as sp

from coordinator.solver.assignment import BoolArray, ClassSolution, FloatArray, IntArray, Matrix
from coordinator.solver.classsolve import Score, _Classes, _entry_cost, _rejected_set
from shared.costs import Problem

SWAP_WINDOW = 6  # swap partners tried per task, nearest in delivery time
EXCHANGE_ROUNDS = 3  # passes of the tail exchange over all pairs of chains of different classes
RELOCATE_REPEAT = 30  # relocations, each followed by exact solves of the changed classes
RELOCATE_ROUNDS = 2  # passes of the cheap relocation over the flexible tasks
COVER_SCREEN_MIN = 100  # flexible tasks above which chain dissolves are screened by covers (below, a solve is cheaper)
DISSOLVE_MAX_LEN = 12  # longest chain the insertion dissolve tries to empty
FLEET_WINDOW = 8  # ejection partners tried per task in the fleet phase, each side in delivery time

# labels per class, class of each task, class solutions, score: what a move may have to put back
Snapshot: TypeAlias = tuple[list[set[int]], dict[int, int], list[ClassSolution], Score]
# an insertion: ("mid", k, next) | ("head", robot, head) | ("tail", k, -1) | ("new", free robot, -1)
Where: TypeAlias = tuple[str, int, int]


class _ArcCosts:
    """Subsequent costs S[rows, cols] by index (arrays broadcast), for the label search's move pricing,
    of a dense matrix or a sparse one, whose absent entries (infeasible or pruned) read as inf."""

    def __init__(self, S: Matrix) -> None:
        self.dense = None if sp.issparse(S) else S
        if self.dense is None:
            G = sp.csr_array(S)
            G.sort_indices()
            self.n = G.shape[1]
            self.keys = np.repeat(np.arange(G.shape[0], dtype=np.int64), np.diff(G.indptr)) * self.n + G.indices
            self.data = G.data

    def __getitem__(self, idx: tuple[IntArray | int, IntArray | int]) -> FloatArray | float:
        rows, cols = idx
        if self.dense is not None:
            dense: FloatArray | float = self.dense[rows, cols]
            return dense
        rows, cols = np.broadcast_arrays(np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))
        want = rows * self.n + cols
        if len(self.keys) == 0:
            out = np.full(want.shape, np.inf)
        else:
            pos = np.minimum(np.searchsorted(self.keys, want), len(self.keys) - 1)
            out = np.where(self.keys[pos] == want, self.data[pos], np.inf)
        return out if out.ndim else float(out)


class _LabelSearch:
    """Task-to-class labels and their exact per-class solutions, improved by moves that keep only
    changes that improve the lexicographic score (rejections, robots, woken robots, distance)."""

    def __init__(self, problem: Problem, K: _Classes, elig: BoolArray, tasks: IntArray,
                 robot_ok: BoolArray, sets: Iterable[Iterable[int]]) -> None:
        self.p, self.K, self.elig, self.robot_ok = problem, K, elig, robot_ok
        self.L = len(problem.classes)
        self.sets = [set(x) for x in sets]
        self.cls_of = {j: c for c in range(self.L) for j in self.sets[c]}
        self.sols = [K.solve(c, frozenset(self.sets[c])) for c in range(self.L)]
        self.score = K.score(self.sols)
        self.flexible = [int(j) for j in tasks if elig[:, j].sum() > 1]
        self.S = [_ArcCosts(x) for x in problem.subsequent]
        self.by_time = sorted(self.flexible, key=lambda j: problem.tasks[j].delivery_time)
        self._able: dict[int, list[int]] = {}  # classes able to do each task, filled on first use
        self.paid = K.paid  # per robot: 1 if it counts in the score (0: a free row, see _Classes)
        # per class: its free rows (None without any), which start a chain at no robot's cost
        self.free_rows: list[IntArray] | None = None if K.free is None else [
            np.nonzero(K.free & robot_ok & (K.cls == c))[0] for c in range(self.L)]

    def spare(self, d: int, robot_of: dict[int, int]) -> IntArray | None:
        """Class d's free rows that start no chain in `robot_of` (chain head -> robot), or None."""
        if self.free_rows is None or not len(self.free_rows[d]):
            return None
        busy = np.fromiter(robot_of.values(), dtype=np.int64, count=len(robot_of))
        rows = self.free_rows[d]
        return rows[~np.isin(rows, busy)]

    def snapshot(self) -> Snapshot:
        """A copy of the labels and solutions, for `restore`."""
        return ([set(x) for x in self.sets], dict(self.cls_of), list(self.sols), self.score)

    def restore(self, saved: Snapshot) -> None:
        """Put a snapshot back."""
        self.sets, self.cls_of, self.sols, self.score = saved[0], saved[1], saved[2], saved[3]

    def commit_if_better(self, classes: Iterable[int], saved: Snapshot) -> bool:
        """Solve `classes` exactly on the current labels; keep them if the score beats the snapshot
        `saved`, else restore it. Returns whether they were kept."""
        for c in classes:
            self.sols[c] = self.K.solve(c, frozenset(self.sets[c]))
        self.score = self.K.score(self.sols)
        if self.score < saved[3]:
            return True
        self.restore(saved)
        return False

    def others(self, j: int, c: int) -> list[int]:
        """The classes other than c that can do task j."""
        able = self._able.get(j)
        if able is None:
            able = self._able[j] = np.nonzero(self.elig[:, j])[0].tolist()
        return [d for d in able if d != c]

    def assign(self, changes: dict[int, int], keep_if_better: bool = True) -> bool:
        """Give each task in `changes` its new class; keep the change if the score improves (always,
        with keep_if_better=False)."""
        changes = {j: d for j, d in changes.items() if self.cls_of[j] != d}
        if not changes:
            return False
        new_sets: dict[int, set[int]] = {}
        for j, d in changes.items():
            for c in (self.cls_of[j], d):
                new_sets.setdefault(c, set(self.sets[c]))
            new_sets[self.cls_of[j]].discard(j)
            new_sets[d].add(j)
        trial = list(self.sols)
        for c, ts in new_sets.items():
            trial[c] = self.K.solve(c, frozenset(ts))
        score = self.K.score(trial)
        if keep_if_better and not score < self.score:
            return False
        for c, ts in new_sets.items():
            self.sets[c] = ts
        self.cls_of.update(changes)
        self.sols, self.score = trial, score
        return True

    def relabel(self, changes: dict[int, int]) -> None:
        """Give tasks new classes without solving (the fleet phase works on covers only)."""
        for j, d in changes.items():
            self.sets[self.cls_of[j]].discard(j)
            self.sets[d].add(j)
            self.cls_of[j] = d

    def reduce_fleet(self, max_covers: int, window: int = FLEET_WINDOW) -> bool:
        """Fleet-reducing moves on the class covers (cheap maximum matchings, no assignment solves): a task
        whose removal frees a chain of its class moves to another class that absorbs it without a new
        chain; if none does, a task of that class due close to it in time is ejected to a third class
        that absorbs it (or back to the first one, keeping the freed chain). Then the classes are solved
        exactly and the labels are kept only if the exact score improves. Returns whether it did."""
        K, L = self.K, self.L
        saved = self.snapshot()
        cv = [K.cover(c, frozenset(self.sets[c])) for c in range(L)]
        start = K.cover_solves
        pos = {j: i for i, j in enumerate(self.by_time)}
        changed, improved = False, True
        while improved and K.cover_solves - start < max_covers:
            improved = False
            for j in self.by_time:
                if K.cover_solves - start >= max_covers:
                    break
                c = self.cls_of[j]
                minus = frozenset(self.sets[c]) - {j}
                if K.cover(c, minus) >= cv[c]:
                    continue  # j shares a chain in every minimum cover of its class: moving it frees nothing
                move = None
                for d in self.others(j, c):
                    if K.cover(d, frozenset(self.sets[d] | {j})) <= cv[d]:
                        move = {j: d}
                        break
                if move is None:
                    i = pos[j]
                    near = [m for m in self.by_time[max(0, i - window):i + window + 1] if m != j]
                    for d in self.others(j, c):
                        plus = frozenset(self.sets[d] | {j})
                        for m in near:
                            if self.cls_of[m] != d:
                                continue
                            for e in self.others(m, d):
                                base = minus if e == c else frozenset(self.sets[e])
                                want = cv[c] - 1 if e == c else cv[e]
                                if K.cover(d, plus - {m}) <= cv[d] and K.cover(e, base | {m}) <= want:
                                    move = {j: d, m: e}
                                    break
                            if move:
                                break
                        if move:
                            break
                if move:
                    self.relabel(move)
                    cv = [K.cover(c2, frozenset(self.sets[c2])) for c2 in range(L)]
                    improved = changed = True
        return changed and self.commit_if_better(range(L), saved)

    def relocate(self, rounds: int = RELOCATE_ROUNDS) -> bool:
        """Move single tasks between classes by cheapest insertion, priced from the matrices (no solve):
        take task j out of its chain (its neighbours join up, or its robot is freed when j was alone),
        put it where it costs least in another class's chains (before a chain's first task, between two
        tasks, or after the last), if that lowers (robots, woken robots, distance). Each such move is a
        feasible plan, so the exact class solves afterwards are at least as good; kept if they improve
        the score. Dense subsequent matrices only. Returns whether the score improved."""
        p = self.p
        if any(sp.issparse(x) for x in p.subsequent) or not self.flexible:
            return False
        kappa, first, rest = p.kappa, p.first, p.is_rest()

        def ok(v: FloatArray | float) -> BoolArray | np.bool_:
            return np.isfinite(v) & (v < kappa)
        saved = self.snapshot()
        nxt = [dict(x.next_of) for x in self.sols]
        prv = [{b: a for a, b in x.next_of.items()} for x in self.sols]
        robot_of = [{h: i for i, h in x.first_of.items()} for x in self.sols]  # chain head -> robot
        in_chain = [set(x.first_of.values()) | set(x.next_of.values()) for x in self.sols]
        slots: list[_Slots | None] = [None] * self.L  # per class, rebuilt after a move changes it
        changed = set()
        for _ in range(rounds):
            moved = False
            for j in self.by_time:
                c = self.cls_of[j]
                if j not in in_chain[c]:
                    continue  # rejected: the exact moves handle it
                Sc = self.S[c]
                a, b = prv[c].get(j), nxt[c].get(j)
                i = robot_of[c].get(j)
                enter = float(Sc[a, j]) if a is not None else float(first[i, j])
                if a is None and b is None:
                    gain = (-int(self.paid[i]), -int(rest[i] and self.paid[i]), -enter)
                else:
                    if b is None:
                        link = 0.0
                    else:
                        link = float(Sc[a, b]) if a is not None else float(first[i, b])
                        if not ok(link):
                            continue
                    gain = (0, 0, link - enter - (float(Sc[j, b]) if b is not None else 0.0))
                best = None
                for d in self.others(j, c):
                    sd = slots[d]
                    if sd is None:
                        sd = slots[d] = _Slots(nxt[d], robot_of[d], in_chain[d], self.spare(d, robot_of[d]))
                    cost, where = _cheapest_insertion(p, self.S[d], j, sd)
                    if np.isfinite(cost) and (best is None or cost < best[0]):
                        best = (cost, d, where)
                if best is None:
                    continue
                delta = (gain[0], gain[1], gain[2] + best[0])
                if not delta < (0, 0, -1e-9):
                    continue
                # apply: out of c ...
                if a is not None:
                    del nxt[c][a]
                    del prv[c][j]
                else:
                    del robot_of[c][j]
                if b is not None:
                    del nxt[c][j]
                    del prv[c][b]
                    if a is not None:
                        nxt[c][a], prv[c][b] = b, a
                    else:
                        robot_of[c][b] = cast(int, i)  # a is None: j heads its chain, so it has a robot
                in_chain[c].discard(j)
                # ... into d
                d, (kind, u, v) = best[1], cast(Where, best[2])  # a finite cost: a place was found
                if kind == "mid":
                    nxt[d][u], prv[d][j], nxt[d][j], prv[d][v] = j, u, v, j
                elif kind == "head":
                    del robot_of[d][v]
                    robot_of[d][j] = u
                    nxt[d][j], prv[d][v] = v, j
                elif kind == "new":
                    robot_of[d][j] = u
                else:
                    nxt[d][u], prv[d][j] = j, u
                in_chain[d].add(j)
                self.relabel({j: d})
                slots[c] = slots[d] = None
                changed |= {c, d}
                moved = True
            if not moved:
                break
        return bool(changed) and self.commit_if_better(changed, saved)

    def exchange(self, rounds: int = EXCHANGE_ROUNDS) -> bool:
        """Tail exchange between chains of different classes (2-opt* across classes), priced from the
        matrices: chains A (class c, robot a) and B (class d, robot b) become A[:p] + B[q:] and
        B[:q] + A[p:], every cut pair (p, q) at once; the moved tails take the other class, which must be
        able to do them, with its own costs and feasibility. A chain left empty frees its robot, so this
        also merges two chains into one. Best exchange per pair of chains if it lowers (robots, woken,
        distance), pairs in turn (`_exchange_prices` prices all of a class pair's at once); then exact
        solves of the changed classes, kept if the score improves."""
        p, L = self.p, self.L
        if any(sp.issparse(x) for x in p.subsequent) or L < 2:
            return False
        saved = self.snapshot()
        chains = [[(i, _chain(x, h)) for i, h in x.first_of.items()] for x in self.sols]
        changed = set()
        for _ in range(rounds):
            moved = False
            for c in range(L):
                for d in range(c + 1, L):
                    after = (0, -1)  # pairs (ai, bi) after this one are still to price in this round
                    while True:
                        hit = self._exchange_prices(chains[c], chains[d], c, d, after)
                        if hit is None:
                            break
                        ai, bi, pp, qq = hit
                        (a, A), (b, B) = chains[c][ai], chains[d][bi]
                        newA = A[:pp] + B[qq:]
                        newB = B[:qq] + A[pp:]
                        self.relabel({j: c for j in B[qq:]} | {j: d for j in A[pp:]})
                        chains[c][ai] = (a, newA)
                        chains[d][bi] = (b, newB)
                        changed |= {c, d}
                        moved = True
                        after = (ai, bi)
                    chains[c] = [x for x in chains[c] if x[1]]
                    chains[d] = [x for x in chains[d] if x[1]]
            if not moved:
                break
        return bool(changed) and self.commit_if_better(changed, saved)

    def _exchange_prices(self, CA: list[tuple[int, list[int]]], CB: list[tuple[int, list[int]]], c: int, d: int,
                         after: tuple[int, int]) -> tuple[int, int, int, int] | None:
        """The first pair of chains (A in CA of class c, B in CB of class d) after `after` in (A, B) order
        whose best tail exchange improves, and its cuts: (index of A, of B, p, q), or None. Every cut
        pair of every chain pair is priced in one matrix: row (A, p) = "A keeps A[:p]", column (B, q) =
        "B keeps B[:q]"; each block (A, B) holds exactly the prices a pairwise loop computes."""
        p = self.p
        kappa, first, rest, elig = p.kappa, p.first, p.is_rest(), self.elig
        if not CA or not CB:
            return None

        def ok(v: FloatArray) -> BoolArray:
            return np.isfinite(v) & (v < kappa)

        def cuts(C: list[tuple[int, list[int]]], own: int, other: int) -> dict[str, Any]:
            """Per cut point (chain, p), p = 0..n: the chain's prefix cost in `own`, its suffix cost and
            feasibility in `other`, the task before the cut and at it, and the chain's robot and length."""
            pre, suf, bad, before, at, robot, chain, is_end, is_start, total = ([] for _ in range(10))
            S_own, S_other = p.subsequent[own], p.subsequent[other]
            for k, (i, X) in enumerate(C):
                Xa = np.asarray(X, dtype=np.int64)
                n = len(Xa)
                pr = np.zeros(n + 1)
                sf = np.zeros(n + 1)
                bd = np.zeros(n + 1, dtype=bool)
                if n:
                    pr[1:] = first[i, Xa[0]] + np.concatenate([[0.0], np.cumsum(S_own[Xa[:-1], Xa[1:]])])
                    arc = S_other[Xa[:-1], Xa[1:]]
                    good = ok(arc)
                    sf[:n - 1] = np.cumsum(np.where(good, arc, 0.0)[::-1])[::-1]
                    bad_arc = np.concatenate([~good, [False, False]])
                    bad_task = np.concatenate([~elig[other, Xa], [False]])
                    bd[:] = np.logical_or.accumulate((bad_arc | bad_task)[::-1])[::-1]
                pre.append(pr)
                suf.append(sf)
                bad.append(bd)
                before.append(np.concatenate([[-1], Xa]))
                at.append(np.concatenate([Xa, [-1]]))
                robot.append(np.full(n + 1, i))
                chain.append(np.full(n + 1, k))
                is_end.append(np.arange(n + 1) == n)
                is_start.append(np.arange(n + 1) == 0)
                total.append(np.full(n + 1, pr[n]))
            return {"pre": np.concatenate(pre), "suf": np.concatenate(suf), "bad": np.concatenate(bad),
                    "before": np.concatenate(before), "at": np.concatenate(at), "robot": np.concatenate(robot),
                    "chain": np.concatenate(chain), "end": np.concatenate(is_end),
                    "start": np.concatenate(is_start), "total": np.concatenate(total)}

        A = cuts(CA, c, d)
        B = cuts(CB, d, c)
        Sc, Sd = p.subsequent[c], p.subsequent[d]
        # linkA[r, s]: into B[q] after A[p-1] (or robot a); linkB[r, s]: into A[p] after B[q-1] (or robot b)
        bA, aB = np.maximum(A["before"], 0), np.maximum(B["at"], 0)
        linkA = np.where(A["start"][:, None], first[np.ix_(A["robot"], aB)], Sc[np.ix_(bA, aB)])
        linkA[:, B["end"]] = 0.0
        bB, aA = np.maximum(B["before"], 0), np.maximum(A["at"], 0)
        linkB = np.where(B["start"][None, :], first[np.ix_(B["robot"], aA)].T, Sd[np.ix_(bB, aA)].T)
        linkB[A["end"], :] = 0.0
        costA = A["pre"][:, None] + np.where(ok(linkA), linkA, np.inf) + B["suf"][None, :]
        costA[:, B["bad"]] = np.inf
        costA[:, B["end"]] = A["pre"][:, None]
        costB = B["pre"][None, :] + np.where(ok(linkB), linkB, np.inf) + A["suf"][:, None]
        costB[A["bad"], :] = np.inf
        costB[A["end"], :] = B["pre"][None, :]
        emptyA = A["start"][:, None] & B["end"][None, :]
        emptyB = A["end"][:, None] & B["start"][None, :]
        costA[emptyA] = 0.0
        costB[emptyB] = 0.0
        pa, pb = self.paid[A["robot"]][:, None], self.paid[B["robot"]][None, :]
        d_rob = -(emptyA * pa + emptyB * pb)
        d_wok = -(emptyA * rest[A["robot"]][:, None] * pa + emptyB * rest[B["robot"]][None, :] * pb)
        d_dist = costA + costB - A["total"][:, None] - B["total"][None, :]
        key = d_rob * 1e15 + d_wok * 1e12 + d_dist
        key[A["end"][:, None] & B["end"][None, :]] = np.inf  # no change
        key[A["start"][:, None] & B["start"][None, :]] = np.inf  # whole chains swap robots: not a change of labels
        lenA = np.array([len(x) for _, x in CA])
        lenB = np.array([len(x) for _, x in CB])
        key[(lenA == 0)[A["chain"]], :] = np.inf  # emptied by an earlier exchange: its robot is free
        key[:, (lenB == 0)[B["chain"]]] = np.inf
        offA = np.concatenate([[0], np.cumsum(lenA + 1)])
        offB = np.concatenate([[0], np.cumsum(lenB + 1)])
        best = np.minimum.reduceat(np.minimum.reduceat(key, offA[:-1], axis=0), offB[:-1], axis=1)
        for ai, bi in zip(*np.nonzero(best < -1e-9), strict=True):
            if (ai, bi) <= after:
                continue
            block = key[offA[ai]:offA[ai + 1], offB[bi]:offB[bi + 1]]
            pp, qq = divmod(int(np.argmin(block)), lenB[bi] + 1)
            return int(ai), int(bi), pp, qq
        return None

    def covers_drop(self, changes: dict[int, int]) -> bool:
        """Whether relabelling `changes` lowers the sum of class covers (a lower bound on robots); always
        True while tasks are rejected, where covers do not tell what a move is worth."""
        if _rejected_set(self.sols):
            return True
        new: dict[int, set[int]] = {}
        for j, d in changes.items():
            for c in (self.cls_of[j], d):
                new.setdefault(c, set(self.sets[c]))
            new[self.cls_of[j]].discard(j)
            new[d].add(j)
        K = self.K
        return bool(sum(K.cover(c, frozenset(ts)) for c, ts in new.items()) < sum(
            K.cover(c, frozenset(self.sets[c])) for c in new))

    def priced_moves(self) -> list[tuple[tuple[int, int, float], int, int]]:
        """Every single move (task j to class d) of a task in a chain, with its estimated change of
        (robots, woken, distance) by removal and cheapest insertion (an upper bound on what the exact
        solves give), best first."""
        p, first, rest = self.p, self.p.first, self.p.is_rest()

        def ok(v: FloatArray | float) -> BoolArray | np.bool_:
            return np.isfinite(v) & (v < p.kappa)
        nxt = [x.next_of for x in self.sols]
        prv = [{b: a for a, b in x.next_of.items()} for x in self.sols]
        robot_of = [{h: i for i, h in x.first_of.items()} for x in self.sols]
        in_chain = [set(x.first_of.values()) | set(x.next_of.values()) for x in self.sols]
        gains: list[tuple[int, tuple[int, int, float]]] = []
        wanted: list[list[int]] = [[] for _ in range(self.L)]  # tasks to price into each class
        for j in self.by_time:
            c = self.cls_of[j]
            if j not in in_chain[c]:
                continue
            Sc = self.S[c]
            a, b, i = prv[c].get(j), nxt[c].get(j), robot_of[c].get(j)
            enter = float(Sc[a, j]) if a is not None else float(first[i, j])
            if a is None and b is None:
                gain = (-int(self.paid[i]), -int(rest[i] and self.paid[i]), -enter)
            else:
                link = 0.0 if b is None else float(Sc[a, b]) if a is not None else float(first[i, b])
                if not ok(link):
                    continue
                gain = (0, 0, link - enter - (float(Sc[j, b]) if b is not None else 0.0))
            gains.append((j, gain))
            for d in self.others(j, c):
                wanted[d].append(j)
        price: list[dict[int, float]] = []
        for d in range(self.L):
            sd = _Slots(nxt[d], robot_of[d], in_chain[d], self.spare(d, robot_of[d])) if wanted[d] else None
            J = np.asarray(wanted[d], dtype=np.int64)
            price.append({} if sd is None else dict(zip(wanted[d], _insertion_costs(p, self.S[d], J, sd).tolist(),
                                                         strict=True)))
        out = []
        for j, gain in gains:
            for d in self.others(j, self.cls_of[j]):
                cost = price[d][j]
                est = (gain[0], gain[1], gain[2] + cost) if np.isfinite(cost) else (gain[0] + 1, gain[1], gain[2])
                out.append((est, j, d))
        out.sort(key=lambda m: (m[0], m[1], m[2]))
        return out

    def polish(self, repeat: int = RELOCATE_REPEAT) -> bool:
        """Tail exchanges and relocations on the chains of the exact solves, again while they help."""
        improved = False
        for _ in range(repeat):
            if not (self.exchange() | self.relocate()):
                break
            improved = True
        return improved

    def perturb(self, rng: np.random.Generator, n: int) -> None:
        """Give `n` flexible tasks, drawn by `rng`, a random other class (kept whatever the score)."""
        picks = rng.choice(len(self.flexible), size=n, replace=False)
        changes = {}
        for i in picks:
            j = self.flexible[int(i)]
            opts = self.others(j, self.cls_of[j])
            changes[j] = opts[int(rng.integers(len(opts)))]
        self.assign(changes, keep_if_better=False)

    def descend(self, budget: int) -> None:
        """Exact moves (chain dissolves, single tasks, pairs) kept while they improve the score, until
        `budget` class solves have been spent in all."""
        K, p, L = self.K, self.p, self.L
        improved = True
        while improved and K.solves < budget:  # ends: every kept move strictly improves the score
            improved = False
            # 1. Dissolve chains, shortest first: each movable task goes to the other class whose
            #    cheapest feasible predecessor for it is nearest (saves a robot when it works).
            for c in range(L):
                paid = [h for i, h in self.sols[c].first_of.items() if self.paid[i]]  # a free row's saves nothing
                for head in sorted(paid, key=lambda h: _chain_len(self.sols[c], h)):
                    if K.solves >= budget:
                        break
                    if self.cls_of.get(head) != c:
                        continue
                    chain = [j for j in _chain(self.sols[c], head) if self.others(j, c)]
                    move = {j: min(self.others(j, c), key=lambda d: _entry_cost(
                        p, d, j, self.sets[d], self.robot_ok, K.cls)) for j in chain}
                    if len(self.flexible) > COVER_SCREEN_MIN and not self.covers_drop(move):
                        continue  # the class covers say no robot is saved: not worth three solves
                    improved |= self.assign(move)
            # 2. Single tasks: rejected ones first, to every other class that can do them; then the
            #    others in the order of their priced change (removal + cheapest insertion), skipping
            #    moves priced to need a new robot while nothing is rejected.
            rejected = _rejected_set(self.sols)
            for j in sorted(j for j in self.flexible if j in rejected):
                if K.solves >= budget:
                    break
                if any(self.assign({j: d}) for d in self.others(j, self.cls_of[j])):
                    improved = True
            for est, j, d in self.priced_moves():
                if K.solves >= budget:
                    break
                if est[0] > 0 and not _rejected_set(self.sols):
                    break
                if self.cls_of[j] != d and self.assign({j: d}):
                    improved = True
            if improved:
                continue
            # 3. Pairs due close together in time: swap their classes, or move both into a class where
            #    one can follow the other (a new two-task chain, or two tasks joining one chain).
            for a_i, j in enumerate(self.by_time):
                if K.solves >= budget:
                    break
                for m in self.by_time[a_i + 1:a_i + 1 + SWAP_WINDOW]:
                    c, d = self.cls_of[j], self.cls_of[m]
                    if c != d and self.elig[d, j] and self.elig[c, m] and self.assign({j: d, m: c}):
                        improved = True
                        break
                    if any(self.elig[e, j] and self.elig[e, m]
                           and self.S[e][j, m] < p.kappa and self.assign({j: e, m: e})
                           for e in range(L)):
                        improved = True
                        break


    def dissolve(self, attempts: int, max_len: int = DISSOLVE_MAX_LEN) -> bool:
        """Fleet reduction by insertion, priced from the matrices (no solve until a chain is gone): take
        a chain of a paid robot out, shortest first, and put each of its tasks, in delivery order, where
        it costs least in the other chains of any class able to do it (its own class too: before a
        chain's first task, between two tasks, or after the last; never a new chain). Feasibility is the
        matrices' (each new arc valid, as the verifier's time windows are pairwise), so a chain whose
        every task finds a place is a plan with one robot fewer; the changed classes are then solved
        exactly (never worse than that plan) and kept if the score improves. At most `attempts`
        chains of at most `max_len` tasks are tried. Returns whether a robot was saved."""
        saved_any = False
        tried: set[tuple[int, int]] = set()  # (robot, head) of chains that did not dissolve
        while attempts > 0:
            nxt = [dict(x.next_of) for x in self.sols]
            robot_of = [{h: i for i, h in x.first_of.items()} for x in self.sols]
            cands = sorted(((len(ch), c, i, h) for c in range(self.L) for i, h in self.sols[c].first_of.items()
                            if self.paid[i] and (i, h) not in tried
                            for ch in [_chain(self.sols[c], h)] if len(ch) <= max_len),
                           key=lambda t: (t[0], self.p.tasks[t[3]].delivery_time))
            if not cands:
                break
            _, c, i, h = cands[0]
            attempts -= 1
            chain = _chain(self.sols[c], h)
            del robot_of[c][h]
            for j in chain:
                nxt[c].pop(j, None)
            in_chain = [set(robot_of[d]) | set(nxt[d].values()) for d in range(self.L)]
            moves: dict[int, int] = {}
            for j in chain:
                best: tuple[float, int, Where] | None = None
                for d in np.nonzero(self.elig[:, j])[0].tolist():
                    if not in_chain[d]:
                        continue
                    cost, where = _cheapest_insertion(self.p, self.S[d], j, _Slots(nxt[d], robot_of[d],
                                                                                       in_chain[d], None))
                    if where is not None and np.isfinite(cost) and (best is None or cost < best[0]):
                        best = (cost, d, where)
                if best is None:
                    break
                _, d, (kind, u, v) = best
                if kind == "mid":
                    nxt[d][u], nxt[d][j] = j, v
                elif kind == "head":
                    del robot_of[d][v]
                    robot_of[d][j] = u
                    nxt[d][j] = v
                else:  # "tail" (no spare rows were offered, so never "new")
                    nxt[d][u] = j
                in_chain[d].add(j)
                moves[j] = d
            if len(moves) < len(chain):
                tried.add((i, h))
                continue
            saved = self.snapshot()
            self.relabel(moves)
            if self.commit_if_better({c} | set(moves.values()), saved):
                saved_any = True
                tried.clear()  # the chains changed: what failed before may work now
            else:
                tried.add((i, h))
        return saved_any


class _Slots:
    """Where a task may go in one class's chains, as arrays (next-task map `nxt`, chain head -> robot
    `robot_of`, the tasks in chains, and `spare`: free rows that start no chain)."""

    __slots__ = ("empty", "ks", "vs", "hs", "rs", "tails", "spare")

    def __init__(self, nxt: dict[int, int], robot_of: dict[int, int], in_chain: set[int],
                 spare: IntArray | None) -> None:
        self.empty = not in_chain
        self.spare = spare if spare is not None and len(spare) else None
        self.ks = np.fromiter(nxt.keys(), dtype=np.int64, count=len(nxt))
        self.vs = np.fromiter(nxt.values(), dtype=np.int64, count=len(nxt))
        self.hs = np.fromiter(robot_of.keys(), dtype=np.int64, count=len(robot_of))
        self.rs = np.fromiter(robot_of.values(), dtype=np.int64, count=len(robot_of))
        self.tails = np.fromiter(in_chain - nxt.keys(), dtype=np.int64) if in_chain else self.ks


def _insertion_costs(p: Problem, Sd: _ArcCosts, J: IntArray, slots: _Slots) -> FloatArray:
    """`_cheapest_insertion`'s costs for every task in J at once (the same values, entry by entry)."""
    kappa, first = p.kappa, p.first

    def ok(v: FloatArray) -> BoolArray:
        return np.isfinite(v) & (v < kappa)
    best = np.full(len(J), np.inf)
    if slots.spare is not None:
        x = first[np.ix_(slots.spare, J)]
        best = np.minimum(best, np.where(ok(x), x, np.inf).min(axis=0))
    if slots.empty:
        return best
    ks = slots.ks
    if len(ks):
        x = np.asarray(Sd[ks[:, None], J[None, :]])
        y = np.asarray(Sd[J[None, :], slots.vs[:, None]])
        z = np.asarray(Sd[ks, slots.vs])
        best = np.minimum(best, np.where(ok(x) & ok(y), x + y - z[:, None], np.inf).min(axis=0))
    hs, rs = slots.hs, slots.rs
    x = first[np.ix_(rs, J)]
    y = np.asarray(Sd[J[None, :], hs[:, None]])
    best = np.minimum(best, np.where(ok(x) & ok(y), x + y - first[rs, hs][:, None], np.inf).min(axis=0))
    x = np.asarray(Sd[slots.tails[:, None], J[None, :]])
    out: FloatArray = np.minimum(best, np.where(ok(x), x, np.inf).min(axis=0))
    return out


def _cheapest_insertion(p: Problem, Sd: _ArcCosts, j: int, slots: _Slots) -> tuple[float, Where | None]:
    """Cheapest place for task j in a class's chains (its subsequent costs `Sd`, its `slots`): before
    a chain's first task, between two tasks, or after the last, or as a new chain of a spare free
    row; (cost, where)."""
    kappa, first = p.kappa, p.first

    def ok(v: FloatArray | float) -> BoolArray | np.bool_:
        return np.isfinite(v) & (v < kappa)
    opts: list[tuple[float, Where]] = []
    spare = slots.spare
    if spare is not None:
        x = first[spare, j]
        val = np.where(ok(x), x, np.inf)
        k = int(np.argmin(val))
        opts.append((float(val[k]), ("new", int(spare[k]), -1)))
    if slots.empty:
        return min(opts, key=lambda o: o[0]) if opts else (np.inf, None)
    ks = slots.ks
    if len(ks):
        vs = slots.vs
        x, y = Sd[ks, j], Sd[j, vs]
        val = np.where(ok(x) & ok(y), x + y - Sd[ks, vs], np.inf)
        k = int(np.argmin(val))
        opts.append((float(val[k]), ("mid", int(ks[k]), int(vs[k]))))
    hs, rs = slots.hs, slots.rs
    x, y = first[rs, j], Sd[j, hs]
    val = np.where(ok(x) & ok(y), x + y - first[rs, hs], np.inf)
    k = int(np.argmin(val))
    opts.append((float(val[k]), ("head", int(rs[k]), int(hs[k]))))
    tails = slots.tails
    x = Sd[tails, j]
    val = np.where(ok(x), x, np.inf)
    k = int(np.argmin(val))
    opts.append((float(val[k]), ("tail", int(tails[k]), -1)))
    return min(opts, key=lambda o: o[0])


def _chain(sol: ClassSolution, head: int) -> list[int]:
    """The tasks of the chain that starts at `head`, in order."""
    out = [head]
    while out[-1] in sol.next_of:
        out.append(sol.next_of[out[-1]])
    return out


def _chain_len(sol: ClassSolution, head: int) -> int:
    return len(_chain(sol, head))
