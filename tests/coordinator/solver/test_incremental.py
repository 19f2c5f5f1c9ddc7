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
