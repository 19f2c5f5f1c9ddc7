"""Incremental replans and the windowed heterogeneous search, against full solves; every plan verified.

Hypothesis runs derandomised (tests/conftest.py: one fixed seed, printed in the header)."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coordinator.solver import incremental, replan, solve
from coordinator.solver.windows import WindowParams, _solve_windows
from shared.costs import build_problem
from shared.generate import heterogeneous, random_robots, random_tasks
from shared.verify import verify
from tests.props import examples

SETTINGS = settings(max_examples=examples(30), deadline=None, suppress_health_check=[HealthCheck.too_slow])
KINDS = ("arrive", "cancel", "lost")


def _score(plan):
    return len(plan.rejected), plan.robots_used


def _event(kind, robots, tasks, previous, pick):
    """The instance after one event on (robots, tasks[:-1]): tasks[-1] arrives, task `pick` is cancelled,
    or the robot of the `pick`-th chain of `previous` is lost."""
    base = tasks[:-1]
    if kind == "arrive":
        return robots, tasks
    if kind == "cancel":
        k = pick % len(base)
        return robots, base[:k] + base[k + 1:]
    busy = sorted(previous.chains)
    if not busy:
        return robots, base
    gone = busy[pick % len(busy)]
    return [r for r in robots if r.id != gone], base


def _task_ids(plan):
    return sorted([t for c in plan.chains.values() for t in c] + [r.task for r in plan.rejected])


@SETTINGS
@given(st.integers(0, 10_000), st.integers(8, 40), st.integers(3, 14), st.sampled_from(KINDS), st.integers(0, 99))
def test_replan_is_feasible_loses_no_task_and_is_never_worse_than_a_full_solve(seed, n_tasks, n_robots, kind, pick):
    robots, tasks = heterogeneous(n_tasks + 1, n_robots, seed, rate=0.3)
    previous = solve(build_problem(robots, tasks[:-1], 0.0))
    robots2, tasks2 = _event(kind, robots, tasks, previous, pick)
    problem = build_problem(robots2, tasks2, 0.0)
    inc = replan(problem, previous)  # verified (check=True); and once more here
    full = solve(problem)
    assert verify(inc, problem).ok
    assert _task_ids(inc) == sorted(t.id for t in tasks2)  # every task planned or rejected, once
    assert _score(inc) <= _score(full), (seed, n_tasks, n_robots, kind, pick)


@settings(max_examples=examples(8), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10_000), st.sampled_from(KINDS), st.integers(0, 99))
def test_repair_windows_alone_keep_the_previous_fleet(monkeypatch_seed, kind, pick):
    """The repair on its own (no full solve beside it), on instances larger than its windows: feasible,
    no task lost, no more robots or rejections than the previous plan (one more for an arrival)."""
    robots, tasks = heterogeneous(181, 50, monkeypatch_seed, rate=0.25)
    previous = solve(build_problem(robots, tasks[:-1], 0.0))
    robots2, tasks2 = _event(kind, robots, tasks, previous, pick)
    problem = build_problem(robots2, tasks2, 0.0)
    full_below, incremental.REPLAN_FULL_BELOW = incremental.REPLAN_FULL_BELOW, 0
    try:
        inc = replan(problem, previous)
    finally:
        incremental.REPLAN_FULL_BELOW = full_below
    assert verify(inc, problem).ok
    assert _task_ids(inc) == sorted(t.id for t in tasks2)
    assert "repaired" in inc.notes[-1]
    extra = 1 if kind == "arrive" else 0
    assert len(inc.rejected) <= len(previous.rejected) + extra
    assert inc.robots_used <= previous.robots_used + extra


def test_replan_without_a_previous_plan_is_a_full_solve():
    robots, tasks = heterogeneous(30, 8, 3, rate=0.3)
    problem = build_problem(robots, tasks, 0.0)
    assert replan(problem, None).chains == solve(problem).chains


def test_a_lost_robots_chain_goes_whole_to_an_unused_robot_of_its_class():
    robots, tasks = heterogeneous(160, 60, 5, rate=0.25)
    previous = solve(build_problem(robots, tasks, 0.0))
    gone, chain = max(previous.chains.items(), key=lambda kv: len(kv[1]))
    problem = build_problem([r for r in robots if r.id != gone], tasks, 0.0)
    from coordinator.solver.planner import _prepare
    from coordinator.solver.windows import _Chains
    ch = _Chains(problem, *_prepare(problem)[:3])
    incremental._load(ch, previous)
    index = {t.id: j for j, t in enumerate(problem.tasks)}
    head = ch.prev[index[chain[0]]]
    assert head <= -2  # its first task has a robot of its own, ...
    heir = problem.robots[-head - 2].id
    assert heir not in previous.chains  # ... one that had no chain, ...
    j, kept = index[chain[0]], [chain[0]]
    while ch.nxt[j] >= 0:
        j = int(ch.nxt[j])
        kept.append(problem.tasks[j].id)
    assert kept == chain  # ... and the whole chain
    inc = replan(problem, previous)
    assert verify(inc, problem).ok
    assert inc.robots_used <= previous.robots_used


def test_one_class_replan_of_an_arrival_matches_the_full_solve_on_a_large_sparse_problem():
    rng = np.random.default_rng(11)
    robots = random_robots(40, rng)
    tasks = random_tasks(1201, rng, rate=0.5)
    previous = solve(build_problem(robots, tasks[:-1], 0.0))
    problem = build_problem(robots, tasks, 0.0)  # sparse candidates: 1201 tasks, one class
    inc = replan(problem, previous)
    full = solve(problem)
    assert verify(inc, problem).ok
    assert _score(inc) <= _score(full)
    assert inc.total_distance <= full.total_distance * 1.005


def test_windows_plan_a_sparse_heterogeneous_problem_no_worse_than_the_one_search():
    robots, tasks = heterogeneous(1100, 200, 2, rate=0.25)
    problem = build_problem(robots, tasks, 0.0)  # above WINDOWS_ABOVE: solve goes by windows
    fast = solve(problem)
    assert verify(fast, problem).ok
    assert _task_ids(fast) == sorted(t.id for t in tasks)
    one = solve(problem, windows=False)
    assert _score(fast) <= _score(one)


@pytest.mark.parametrize("sweeps", [0, 1])
def test_windows_on_a_small_dense_problem_verify(sweeps):
    """Windows much smaller than the problem (and the sweeps over it): chains across many windows."""
    robots, tasks = heterogeneous(200, 60, 4, rate=0.25)
    problem = build_problem(robots, tasks, 0.0)
    n = len(problem.robots)
    ok = np.ones(n, dtype=bool)
    weights = np.ones(n)
    sols, solves = _solve_windows(problem, ok, weights, np.arange(len(tasks)),
                                  WindowParams(block=40, overlap=10, sweeps=sweeps))
    from coordinator.solver.planner import _plan_from
    plan = _plan_from(problem, sols, ok, "lexicographic", solves, 0.0, [])
    assert verify(plan, problem).ok
    assert _task_ids(plan) == sorted(t.id for t in tasks)
    assert plan.robots_used <= solve(problem).robots_used + 2


# --- the improvement step after the repair (incremental._improve) ------------------------------------------
#
# What it guarantees, and what these tests hold it to:
# 1. never worse: its plan scores (rejections, robots) no worse than the windows' repair alone, hence no worse
#    than the previous plan plus what the change needs (one robot or rejection for an arrival, none else);
# 2. fleet reduction: a chain of the repaired plan (among the ImproveBudget.dissolve shortest, of at most
#    DISSOLVE_MAX_LEN tasks) whose tasks all fit, one by one, into the other chains of classes able to do them
#    has its robot saved: the plan uses at least one robot fewer than the repair left.


def _split(problem, plan, latest=np.inf):
    """`plan` with a stretch of one chain (up to 6 tasks, the last due before `latest`, the earliest such)
    handed to an unused robot of another class that can do it, the chain's robot going on from the task
    before it to the task after it: a feasible plan with one robot more than it needs, the spare chain far
    (in delivery time) from the latest tasks. Returns (the plan, the robot it was cut from, the stretch)."""
    from coordinator.solver.assignment import _valid
    from coordinator.solver.heterogeneous import _eligible
    from shared.model import Mode
    from shared.plan import Plan

    idx = {t.id: j for j, t in enumerate(problem.tasks)}
    rid = {r.id: i for i, r in enumerate(problem.robots)}
    cls = problem.robot_class_index()
    elig = _eligible(problem, np.ones(len(problem.robots), dtype=bool))
    unused = [i for i, r in enumerate(problem.robots) if r.id not in plan.chains]
    due = [t.delivery_time for t in problem.tasks]

    def ok(c, arcs):
        return all(_valid(np.asarray(problem.subsequent[c][a, b]), problem.kappa) for a, b in arcs)
    best = None  # (the stretch's last delivery time, robot, start, end, taker)
    for r, chain in plan.chains.items():
        J = [idx[t] for t in chain]
        c = cls[rid[r]]
        for q in range(1, len(J) - 1):
            for e in range(q + 1, min(q + 7, len(J))):  # J[q:e], J[e] stays with r
                B = J[q:e]
                if due[B[-1]] >= min(latest, best[0] if best else np.inf) or not ok(c, [(J[q - 1], J[e])]):
                    continue
                for u in unused:
                    d = cls[u]
                    if d != c and elig[d, B].all() and _valid(problem.first[u, B[0]], problem.kappa) \
                            and ok(d, zip(B[:-1], B[1:], strict=True)):
                        best = (due[B[-1]], r, q, e, u)
                        break
    if best is None:
        raise AssertionError("no stretch of a chain another class can take over")
    _, r, q, e, u = best
    chain = plan.chains[r]
    new = problem.robots[u].id
    chains = dict(plan.chains) | {r: chain[:q] + chain[e:], new: chain[q:e]}
    chains = {k: chains[k] for k in sorted(chains, key=rid.__getitem__)}
    woken = [new] if problem.robots[u].mode == Mode.REST else []
    out = Plan(chains, plan.activated + woken, [x for x in plan.rest if x != new], plan.rejected,
               0.0, 0, 0.0, "lexicographic")
    out.total_distance = verify(out, problem).distance  # (the walk's: the only error it had)
    return out, r, chain[q:e]


@pytest.mark.parametrize("seed", [3, 4])
@pytest.mark.parametrize("kind", ["arrive", "cancel"])
def test_the_improvement_step_saves_the_robot_of_a_chain_whose_tasks_fit_elsewhere(seed, kind):
    robots, tasks = heterogeneous(301, 100, seed, rate=0.25)
    tasks = sorted(tasks, key=lambda t: t.delivery_time)  # the event at the end, the spare chain early
    before = build_problem(robots, tasks[:-1], 0.0)
    split, _, _ = _split(before, solve(before), tasks[-120].delivery_time)
    assert verify(split, before).ok
    robots2, tasks2 = robots, (tasks if kind == "arrive" else tasks[:-2])
    problem = build_problem(robots2, tasks2, 0.0)
    repair = replan(problem, split, improve=None)
    inc = replan(problem, split)
    assert verify(inc, problem).ok
    assert _task_ids(inc) == sorted(t.id for t in tasks2)
    assert len(repair.rejected) == len(inc.rejected) == 0
    assert repair.robots_used >= split.robots_used  # the repair alone did not find it (the test's premise)
    assert inc.robots_used <= repair.robots_used - 1


def test_dissolve_empties_a_chain_whose_tasks_fit_into_other_classes_chains():
    """The insertion dissolve on its own, on a whole problem's label search: the spare chain's robot is
    saved, the changed classes are solved exactly, and the result is a valid plan."""
    from coordinator.solver.classsolve import _Classes
    from coordinator.solver.labelsearch import _LabelSearch
    from coordinator.solver.planner import _plan_from, _prepare

    robots, tasks = heterogeneous(300, 100, 3, rate=0.25)
    problem = build_problem(robots, tasks, 0.0)
    split, _, tail = _split(problem, solve(problem))
    usable, weights, todo, pre = _prepare(problem)
    index = {t.id: j for j, t in enumerate(problem.tasks)}
    cls = problem.robot_class_index()
    rindex = {r.id: i for i, r in enumerate(problem.robots)}
    sets = [set() for _ in problem.classes]
    for r, chain in split.chains.items():
        sets[cls[rindex[r]]].update(index[t] for t in chain)
    from coordinator.solver.heterogeneous import _eligible
    K = _Classes(problem, usable, weights, None)
    search = _LabelSearch(problem, K, _eligible(problem, usable), todo, usable, sets)
    robots_before = search.score[1]
    assert robots_before == split.robots_used  # the exact class solves keep the spare chain ...
    assert search.dissolve(6)  # ... the dissolve empties it
    assert search.score[1] <= robots_before - 1
    plan = _plan_from(problem, search.sols, usable, "lexicographic", K.solves, 0.0, pre)
    assert verify(plan, problem).ok
    assert _task_ids(plan) == sorted(t.id for t in tasks)


@settings(max_examples=examples(8), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10_000), st.sampled_from(KINDS), st.integers(0, 99), st.integers(130, 220))
def test_the_improvement_step_is_never_worse_than_the_repair_alone(seed, kind, pick, n_tasks):
    """Above REPLAN_FULL_BELOW (no full solve beside the replan): with the improvement step the plan is
    verified, loses no task, and scores no worse than the windows' repair alone, which is no worse than
    the previous plan plus what the change needs."""
    robots, tasks = heterogeneous(n_tasks + 1, n_tasks // 3, seed, rate=0.25)
    previous = solve(build_problem(robots, tasks[:-1], 0.0))
    robots2, tasks2 = _event(kind, robots, tasks, previous, pick)
    problem = build_problem(robots2, tasks2, 0.0)
    repair = replan(problem, previous, improve=None)
    inc = replan(problem, previous)
    assert verify(inc, problem).ok
    assert _task_ids(inc) == sorted(t.id for t in tasks2)
    # the lexicographic score: rejections, robots, woken robots, distance
    assert (len(inc.rejected), inc.robots_used, len(inc.activated), inc.total_distance) <= (
        len(repair.rejected), repair.robots_used, len(repair.activated), repair.total_distance * (1 + 1e-9))
    # what the change needs: an arrival one robot or one rejection; a lost robot at most its chain's
    # rejections (when no robot left can reach them in time), never a robot more
    extra = 1 if kind == "arrive" else 0
    ids = {r.id for r in robots2}
    lost = sum(len(chain) for rid, chain in previous.chains.items() if rid not in ids)
    assert len(inc.rejected) <= len(previous.rejected) + extra + lost
    assert inc.robots_used <= previous.robots_used + extra


@pytest.mark.parametrize("heterogeneous_fleet", [False, True])
def test_the_plan_built_straight_from_the_chains_is_the_class_solutions_plan(heterogeneous_fleet):
    """incremental._plan_of (the one-class replan's fast path) against planner._plan_from of the same
    chains as class solutions: the same chains in the same order, rejections, woken and rested robots and
    distance (to the last bit: both sum in task order)."""
    from coordinator.solver.planner import _plan_from, _prepare
    from coordinator.solver.windows import _Chains

    rng = np.random.default_rng(5)
    if heterogeneous_fleet:
        robots, tasks = heterogeneous(261, 60, 5, rate=0.4)  # three classes
    else:
        robots, tasks = random_robots(12, rng), random_tasks(301, rng, rate=1.0)  # too few robots: rejections
    previous = solve(build_problem(robots, tasks[:-1], 0.0))
    problem = build_problem(robots, tasks[1:], 0.0)
    usable, weights, todo, pre = _prepare(problem)
    ch = _Chains(problem, usable, weights, todo, incremental.REPLAN_PARAMS.fresh)
    for a, b in incremental._windows(incremental._load(ch, previous), 80, len(ch.order)):
        ch.window(a, b, incremental.REPLAN_PARAMS)
    fast = incremental._plan_of(ch, usable, "lexicographic", 0.0, pre)
    slow = _plan_from(problem, ch.solutions(), usable, "lexicographic", ch.solves, 0.0, pre)
    assert list(fast.chains.items()) == list(slow.chains.items())
    assert (fast.rejected, fast.activated, fast.rest) == (slow.rejected, slow.activated, slow.rest)
    assert fast.total_distance == slow.total_distance
    assert verify(fast, problem).ok


def test_the_fleet_probe_finds_the_robot_a_full_solve_frees_after_a_cancellation_and_claims_none_of_its_own():
    # 150 heterogeneous tasks, seed 0: after task 89 is cancelled the repair keeps 16 robots, a full solve 15
    robots, pool = heterogeneous(150, 50, 0, rate=0.25)
    plan = solve(build_problem(robots, pool, 0.0), check=False)
    after = build_problem(robots, pool[:89] + pool[90:], 0.0)
    repair, full = replan(after, plan, check=False), solve(after, check=False)
    assert full.robots_used < repair.robots_used  # the instance still is what the probe is for
    assert incremental.saves_robot(repair, after)
    assert not incremental.saves_robot(full, after)  # the full solve's own fleet: nothing to save
    one = build_problem(random_robots(8, np.random.default_rng(1)), random_tasks(40, np.random.default_rng(1)), 0.0)
    assert not incremental.saves_robot(solve(one, check=False), one)  # one class: its repair is exact
