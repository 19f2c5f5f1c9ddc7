"""Lagrangian relaxations that label tasks with classes: flow, coverage and distance."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import min_weight_full_bipartite_matching

from coordinator.solver.assignment import BoolArray, ClassSolution, FloatArray, IntArray, _dense, _prune, _take, _valid
from coordinator.solver.classsolve import Score, _Classes, _entry_cost, _rejected_set
from coordinator.solver.labelsearch import _LabelSearch
from shared.costs import Problem

LAGRANGE_ITERS = 12  # subgradient iterations of the Lagrangian labelling
COVER_WORK = 4000  # coverage Lagrangian: iterations = this / tasks, clipped to 10..20 (each is one LSA per class)
COVER_CANDIDATES = 8  # labellings with the fewest chains that the coverage Lagrangian solves exactly
DISTANCE_WORK = 8000  # subgradient steps of the distance Lagrangian (fleet held): this / tasks, clipped to 20..60;
#                       each step is one sparse matching per class
DISTANCE_RECOVER = 2  # it recovers labels every this many steps (from its 5th on) ...
DISTANCE_TRIALS = 2  # ... and solves exactly this many of them, those with the fewest chains
DISTANCE_PRED = 24  # predecessors kept per task in its matchings (cheapest and latest-due, as in _prune)
DISTANCE_ROBOTS = 6  # robots kept per task in its matchings (the nearest)
DISTANCE_EXTEND = 3  # with its default steps, it goes on to up to this many times them, and at most
#                      DISTANCE_STEPS_MAX steps, while it has found no better labels (measured on the bench's
#                      400-task stream: of 25 full solves that had stopped 1-4 % above the repaired plan, 22 end
#                      1-4 % lower, for ~0.3 s more each; at 110 tasks, 60 steps already, more changed no plan)
DISTANCE_STEPS_MAX = 60  # (the default steps' own upper clip)
DISTANCE_THETA = 1.0  # its first step, in Polyak units (deflected steps and 0.5 measured worse)


def _lagrangian_sets(problem: Problem, robot_ok: BoolArray, weights: FloatArray, elig: BoolArray,
                     tasks: IntArray, K: _Classes,
                     iters: int = LAGRANGE_ITERS) -> tuple[list[set[int]] | None, Score | None]:
    """Labels from a Lagrangian relaxation of the per-class flow constraints out_c(k) <= in_c(k).

    Each iteration solves the paper's literal stacked rows with costs shifted by multipliers mu[c, k]
    (+mu on edges leaving k as class c, -mu on edges entering k as class c), labels each task with its
    predecessor's class, scores those labels exactly with per-class solves, and moves mu along the
    violations with Polyak steps. Returns the best task sets per class and their score.
    """
    cls = K.cls
    L, M = len(problem.classes), len(tasks)
    rows = np.nonzero(robot_ok)[0]
    R = len(rows)
    first = problem.first[np.ix_(rows, tasks)]
    fv = _valid(first, problem.kappa)
    blocks = []
    for c in range(L):
        b = _dense(_take(problem.subsequent[c], tasks))
        bv = _valid(b, problem.kappa)
        np.fill_diagonal(bv, False)
        b[~bv] = np.inf
        blocks.append(b)
    col_max = np.zeros(M)
    for part in [np.where(fv, first, 0)] + [np.where(np.isfinite(b), b, 0) for b in blocks]:
        col_max = np.maximum(col_max, part.max(axis=0, initial=0))
    bound = float(col_max.sum()) + 1.0
    w = weights[rows] * bound
    reject = (float(w.max(initial=0.0)) + bound) * (R + 1)
    C0 = np.full((R + L * M, M), np.inf)
    C0[:R] = np.where(fv, first + w[:, None], np.inf)
    for c in range(L):
        C0[R + c * M:R + (c + 1) * M] = blocks[c]
    C0[R + np.arange(M), np.arange(M)] = reject  # rejecting k: its own row in block 0
    row_class = np.concatenate([cls[rows], np.repeat(np.arange(L), M)])
    row_task = np.concatenate([np.full(R, -1), np.tile(np.arange(M), L)])
    mu = np.zeros((L, M))
    best_sets: list[set[int]] | None = None
    best_score: Score | None = None
    best_value = np.inf
    theta = 1.0
    for _ in range(iters):
        C = C0 - mu[row_class]  # entering j as row_class
        blk = row_task >= 0
        C[blk] += mu[row_class[blk], row_task[blk]][:, None]  # leaving k as class c
        r, cidx = linear_sum_assignment(C)
        lag = float(C[r, cidx].sum())
        labels = row_class[r]
        is_reject = (r >= R) & (r < R + M) & (row_task[r] == cidx)
        sets: list[set[int]] = [set() for _ in range(L)]
        for jj, lab, rj in zip(cidx, labels, is_reject, strict=False):
            j = int(tasks[jj])
            if rj or not elig[lab, j]:
                cands = np.nonzero(elig[:, j])[0]
                lab = cands[0] if len(cands) == 1 else min(
                    cands, key=lambda c: _entry_cost(problem, int(c), j, (), robot_ok, cls))
            sets[int(lab)].add(j)
        sols = [K.solve(c, frozenset(sets[c])) for c in range(L)]
        score = K.score(sols)
        value = (score[0] * reject + sum(float(w[np.searchsorted(rows, i)]) for s_ in sols for i in s_.first_of)
                 + score[3])
        if best_score is None or score < best_score:
            best_sets, best_score = sets, score
        best_value = min(best_value, value)
        # Subgradient of the flow constraints.
        out = np.zeros((L, M))
        inn = np.zeros((L, M))
        used_block = blk[r] & ~is_reject
        np.add.at(out, (row_class[r][used_block], row_task[r][used_block]), 1.0)
        np.add.at(inn, (labels[~is_reject], cidx[~is_reject]), 1.0)
        g = out - inn
        g[(mu <= 0) & (g < 0)] = 0.0
        norm = float((g * g).sum())
        if norm == 0:
            break  # the relaxation is class-consistent: its labels are optimal for it
        gap = max(best_value - lag, 1e-6 * bound)
        mu = np.maximum(0.0, mu + theta * gap / norm * g)
        theta *= 0.9
    return best_sets, best_score


def _class_orders(L: int) -> list[tuple[int, ...]]:
    """Priority orders of the classes for label recovery: all of them up to 4 classes, else rotations."""
    return list(itertools.permutations(range(L))) if L <= 4 else [tuple(np.roll(np.arange(L), k)) for k in range(L)]


def _order_labels(z: BoolArray, E: BoolArray, order: tuple[int, ...]) -> IntArray:
    """Labels from a relaxation's cover z [classes, tasks]: a covered task goes to the first class in
    `order` that covers it, an uncovered one to the last class in `order` able to do it (E)."""
    lab = np.full(z.shape[1], -1)
    for c in order[::-1]:
        lab[z[c]] = c
    for jj in np.nonzero(lab < 0)[0]:
        lab[jj] = next(c for c in order[::-1] if E[c, jj])
    return lab


def _coverage_lagrangian(problem: Problem, robot_ok: BoolArray, weights: FloatArray, elig: BoolArray,
                         tasks: IntArray, K: _Classes, known: list[ClassSolution], iters: int | None = None,
                         stall: int | None = None) -> tuple[list[set[int]] | None, float, float]:
    """Labels and a lower bound from the Lagrangian relaxation of coverage (each flexible task done by
    exactly one class): with a price lam[t] per flexible task, the classes decouple, and each is one
    exact assignment over every task it can do, where leaving t out costs lam[t] (its self-assignment)
    and a task only it can do keeps the rejection cost. L(lam) = sum of the class optima - sum over
    flexible t of lam[t] * (classes able to do t - 1) is a lower bound on the weighted objective
    (rejections, robot weights, distance), and its best value equals the LP relaxation of the flow
    MILP's. Prices move along 1 - (classes covering t), deflected subgradient steps of Polyak size
    towards the weighted value of `known` (class solutions of a plan).

    Primal labels each iteration: every covered task to one of the classes that cover it, by each
    priority order of the classes (the class first in the order keeps what its own optimum took),
    uncovered ones to the last able class in the order; scored by class covers (`_Classes.cover`).
    Returns (the labels with the fewest chains, the best of up to COVER_CANDIDATES of them by exact
    score, the lower bound, its unit: the robot weight 1 in distance)."""
    cls = K.cls
    L, T = len(problem.classes), np.asarray(tasks, dtype=np.int64)
    M = len(T)
    iters = int(np.clip(COVER_WORK // max(M, 1), 10, 20)) if iters is None else iters
    E = elig[:, T]
    flex = E.sum(axis=0) > 1
    blocks, col_max = [], np.zeros(M)
    for c in range(L):
        cols = np.nonzero(E[c])[0]
        rows = np.nonzero((cls == c) & robot_ok)[0]
        f = problem.first[np.ix_(rows, T[cols])]
        fv = _valid(f, problem.kappa)
        b = _dense(_take(problem.subsequent[c], T[cols]))
        bv = _valid(b, problem.kappa)
        np.fill_diagonal(bv, False)
        np.maximum.at(col_max, cols, np.where(fv, f, 0).max(axis=0, initial=0))
        np.maximum.at(col_max, cols, np.where(bv, b, 0).max(axis=0, initial=0))
        blocks.append((cols, rows, f, fv, b, bv))
    bound = float(col_max.sum()) + 1.0
    w_all = np.asarray(weights, dtype=float) * bound
    reject = (float(w_all[robot_ok].max(initial=0.0)) + bound) * (int(robot_ok.sum()) + 1)
    mats = []
    for cols, rows, f, fv, b, bv in blocks:
        C = np.full((len(rows) + len(cols), len(cols)), np.inf)
        C[:len(rows)] = np.where(fv, f + w_all[rows][:, None], np.inf)
        C[len(rows):] = np.where(bv, b, np.inf)
        mats.append((cols, len(rows), C))
    n_able = E.sum(axis=0).astype(float)
    ub = sum(reject * len(x.rejected) + sum(w_all[i] for i in x.first_of) + x.distance for x in known)
    lam = np.where(flex, min(reject, bound * max(1.0, ub / bound) / max(M, 1)), 0.0)
    orders = _class_orders(L)
    best_lb, since = -np.inf, 0
    best_sets: list[list[frozenset[int]]] | None = None
    best_cover: int | None = None
    direction = np.zeros(M)
    theta = 1.0
    for _ in range(iters):
        z = np.zeros((L, M), dtype=bool)
        value = 0.0
        for c, (cols, R, C) in enumerate(mats):
            n = len(cols)
            C[R + np.arange(n), np.arange(n)] = np.where(flex[cols], lam[cols], reject)
            r, cc = linear_sum_assignment(C)
            value += float(C[r, cc].sum())
            took = r != R + cc
            z[c, cols[cc[took]]] = True
        lb = value - float((lam * (n_able - 1))[flex].sum())
        if lb > best_lb + 1e-9:
            best_lb, since = lb, 0
        else:
            since = since + 1 if best_lb > -np.inf else 0
        for order in (orders if stall is None else ()):  # the bound alone needs no labels
            lab = _order_labels(z, E, order)
            sets = [frozenset(T[lab == c].tolist()) for c in range(L)]
            cover = sum(K.cover(c, sets[c]) for c in range(L))
            if best_cover is None or cover < best_cover:
                best_cover, best_sets = cover, [sets]
            elif (cover == best_cover and best_sets is not None  # (set with best_cover)
                  and len(best_sets) < COVER_CANDIDATES and sets not in best_sets):
                best_sets.append(sets)
        g = np.where(flex, 1.0 - z.sum(axis=0), 0.0)
        direction = g + 0.5 * direction
        norm = float((direction * direction).sum())
        if not (g != 0).any() or norm == 0:
            break  # every flexible task covered exactly once: the relaxation's labels are optimal
        lam = np.clip(lam + theta * max(ub - lb, 1e-3 * bound) / norm * direction, 0.0, reject)
        if stall is None:
            theta *= 0.95
        elif since >= stall:  # for the bound: halve the step only when the bound stops rising
            theta, since = theta / 2, 0
    if best_sets is None:
        return None, best_lb, bound
    best = min(best_sets, key=K.score_sets)  # ties in cover: the exact solves decide (distance)
    return [set(x) for x in best], best_lb, bound


class _CoverMatchings:
    """The coverage relaxation with the fleet held, for `_distance_lagrangian`: one sparse matching
    per class over every task it can do (tasks as rows; each task's predecessors are class robots,
    pruned to the DISTANCE_ROBOTS nearest, other tasks, pruned as `_prune` does, or itself, which
    means "left out"). Only robot and self entries change between steps, so each class keeps its
    graph and rewrites those entries in place."""

    def __init__(self, problem: Problem, robot_ok: BoolArray, weights: FloatArray, elig: BoolArray,
                 T: IntArray, cls: IntArray, paid: IntArray | None = None) -> None:
        due = np.array([t.delivery_time for t in problem.tasks], dtype=float)[T]
        self.parts: list[dict[str, Any] | None] = []  # per class: its graph's arrays (None: no task)
        self.bound = 1.0
        for c in range(len(problem.classes)):
            cols = np.nonzero(elig[c, T])[0]
            rows = np.nonzero((cls == c) & robot_ok)[0]
            n, R = len(cols), len(rows)
            if n == 0:
                self.parts.append(None)
                continue
            f = problem.first[np.ix_(rows, T[cols])]
            fv = _valid(f, problem.kappa)
            if R:
                fm = np.where(fv, f, np.inf)
                kr = min(DISTANCE_ROBOTS, R)
                near = np.argpartition(fm, kr - 1, axis=0)[:kr]
                keep = np.zeros_like(fv)
                keep[near, np.broadcast_to(np.arange(n), near.shape)] = True
                fr, fc = np.nonzero(keep & fv)
            else:
                fr = fc = np.zeros(0, dtype=np.int64)
            sub = _take(problem.subsequent[c], T[cols])
            if sp.issparse(sub):
                coo = sp.coo_array(sub)
                ok = (coo.row != coo.col) & (coo.data < problem.kappa)
                sr, sc, sd = coo.row[ok], coo.col[ok], coo.data[ok]
            else:
                sv = _valid(sub, problem.kappa)
                np.fill_diagonal(sv, False)
                pruned = _prune(sub, sv, DISTANCE_PRED, due[cols]) if n > DISTANCE_PRED else None
                if pruned is None:
                    sr, sc = np.nonzero(sv)
                    sd = sub[sr, sc]
                else:
                    sr, sc, sd = pruned.row, pruned.col, pruned.data
            r = np.concatenate([fr, R + sr, R + np.arange(n)])
            j = np.concatenate([fc, sc, np.arange(n)])
            d = np.concatenate([f[fr, fc], sd, np.zeros(n)])
            kind = np.concatenate([np.zeros(len(fr), np.int8), np.ones(len(sr), np.int8), np.full(n, 2, np.int8)])
            order = np.lexsort((r, j))  # CSR order: by task (row), then predecessor
            r, j, d, kind = r[order], j[order], d[order], kind[order]
            self.bound += float(np.where(kind == 2, 0.0, d).max(initial=0.0)) * n
            rob = np.nonzero(kind == 0)[0]
            self.parts.append(dict(
                cols=cols, n=n, R=R, width=R + n, base=d, indices=r.astype(np.int32),
                indptr=np.concatenate([[0], np.cumsum(np.bincount(j, minlength=n))]).astype(np.int32),
                keys=j.astype(np.int64) * (R + n) + r, rob=rob, rob_w=weights[rows][r[rob]],
                paid=None if paid is None else paid[rows],
                diag=np.nonzero(kind == 2)[0]))

    def solve(self, lam: FloatArray, mu: float, leave: BoolArray) -> tuple[BoolArray, float, int]:
        """Each class's optimum where a robot costs its first task + mu * its weight and leaving task t
        out costs lam[t] (`leave`: whether it may be left out at all). Returns (z [classes, tasks]: who
        covers what, the summed optima, robots used)."""
        z = np.zeros((len(self.parts), len(lam)), dtype=bool)
        value, robots = 0.0, 0
        big = self.bound * 1e3
        for c, part in enumerate(self.parts):
            if part is None:
                continue
            cols, n, R = part["cols"], part["n"], part["R"]
            d = part["base"].copy()
            d[part["rob"]] += mu * part["rob_w"]
            d[part["diag"]] = np.where(leave[cols], lam[cols], big)
            shift = 1.0 - min(0.0, float(d.min()))  # one entry per task: a shift moves no optimum
            G = sp.csr_array((d + shift, part["indices"], part["indptr"]), shape=(n, part["width"]))
            t, pred = min_weight_full_bipartite_matching(G)
            value += float(d[np.searchsorted(part["keys"], t.astype(np.int64) * part["width"] + pred)].sum())
            took = pred != R + t
            z[c, cols[t[took]]] = True
            robots += int((pred < R).sum()) if part["paid"] is None else int(part["paid"][pred[pred < R]].sum())
        return z, value, robots


def _distance_lagrangian(problem: Problem, robot_ok: BoolArray, weights: FloatArray, elig: BoolArray,
                         K: _Classes, search: _LabelSearch, iters: int | None = None) -> list[set[int]] | None:
    """Labels for less distance at the incumbent's fleet: a Lagrangian relaxation of coverage (each
    flexible task done by exactly one class, price lam[t]) and of the fleet (at most F robots, price mu
    per robot, in distance units, so that no big-M weight blurs the distance). The classes decouple
    into sparse matchings (`_CoverMatchings`); Polyak steps aim at the best distance known at the
    incumbent's (rejections, robots, woken robots). Measured on the bench's 400-task seed 0: run on the
    unpruned matrices for 80 steps, its bound is 0.09 % below the MILP's optimum; the label search
    alone had stopped 3.15 % above it.

    Labels are recovered from the classes' cover z every DISTANCE_RECOVER steps: the incumbent's labels
    where z is ambiguous (no class or several cover a task, the incumbent's among them), or every
    priority order of the classes; the DISTANCE_TRIALS candidates with the fewest class chains (covers)
    within the incumbent's fleet are solved exactly. With the default `iters`, steps go on in as many
    again, up to DISTANCE_EXTEND times them and DISTANCE_STEPS_MAX steps, while no labels have beaten the
    incumbent. Returns the best labels if they beat the incumbent, else None. Rejected tasks keep their
    labels and stay out of the relaxation."""
    L = len(problem.classes)
    rejected = _rejected_set(search.sols)
    T = np.array(sorted(set(search.cls_of) - rejected), dtype=np.int64)
    if len(T) == 0:
        return None
    E = elig[:, T]
    n_able = E.sum(axis=0)
    flex = n_able > 1
    if not flex.any():
        return None
    extend = DISTANCE_EXTEND if iters is None else 1  # (the windows give their own steps, and keep them)
    iters = int(np.clip(DISTANCE_WORK // len(T), 20, DISTANCE_STEPS_MAX)) if iters is None else iters
    most = max(iters, min(extend * iters, DISTANCE_STEPS_MAX))
    kept = [frozenset(j for j in rejected if search.cls_of[j] == c) for c in range(L)]
    relax = _CoverMatchings(problem, robot_ok, weights, elig, T, K.cls, None if K.free is None else K.paid)
    fleet = search.score[1]
    target = search.score[3]
    lam = np.where(flex, target / len(T), 0.0)
    priced = bool(np.asarray(weights)[robot_ok].any())  # dream's inner solves give robots no weight
    mu = 0.3 * target / max(fleet, 1) if priced else 0.0
    orders = _class_orders(L)
    best_sets, best_score = None, search.score
    incumbent = np.array([search.cls_of[int(j)] for j in T])
    best_lb, since, theta = -np.inf, 0, DISTANCE_THETA
    limit, it = iters, -1
    while it + 1 < limit:
        it += 1
        z, value, robots = relax.solve(lam, mu, flex)
        lb = value - float((lam * (n_able - 1))[flex].sum()) - mu * fleet
        if lb > best_lb + 1e-9:
            best_lb, since = lb, 0
        else:
            since += 1
            if since >= 3:
                theta, since = theta / 2, 0
        cover = z.sum(axis=0)
        if it >= 4 and (it % DISTANCE_RECOVER == DISTANCE_RECOVER - 1 or it == limit - 1):
            sole = np.argmax(z, axis=0)
            lab = incumbent.copy()
            moved = (cover == 1) | ((cover > 1) & ~z[incumbent, np.arange(len(T))])
            lab[moved] = sole[moved]
            labs = [lab] + [_order_labels(z, E, order) for order in orders]
            trials: list[tuple[int, list[frozenset[int]], IntArray]] = []
            for lab in labs:
                sets = [frozenset(T[lab == c].tolist()) | kept[c] for c in range(L)]
                if all(sets != t[1] for t in trials):
                    trials.append((sum(K.cover(c, x) for c, x in enumerate(sets)), sets, lab))
            trials.sort(key=lambda t: t[0])
            for cov, sets, lab in trials[:DISTANCE_TRIALS]:
                if cov > fleet:
                    break
                score = K.score_sets(sets)
                if score < best_score:
                    best_sets, best_score, incumbent = sets, score, lab
                    if score[:3] == search.score[:3]:
                        target = min(target, score[3])
        if it == limit - 1 and best_sets is None and limit < most:
            limit = min(limit + iters, most)  # nothing better yet: the relaxation has not settled at this fleet
        if target - best_lb <= 1e-6 * max(target, 1.0):
            break  # the relaxation proves the best labels optimal for it
        g = np.where(flex, 1.0 - cover, 0.0)
        g_fleet = robots - fleet if priced else 0
        norm = float((g * g).sum()) + g_fleet * g_fleet
        if norm == 0:
            break  # every flexible task covered once at exactly the fleet: the relaxation is integral
        step = theta * (target - lb) / norm  # Polyak, halved when the bound stalls for 3 steps
        lam = lam + step * g
        mu = max(0.0, mu + step * g_fleet)
    return None if best_sets is None else [set(x) for x in best_sets]
