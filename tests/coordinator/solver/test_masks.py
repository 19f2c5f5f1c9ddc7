"""The solver's feasibility masks (shared.costs first-row and subsequent-row costs) against a brute force.

The brute force below walks each (robot, task) and (task, task) pair in plain Python on the open plane,
from the paper's definitions (DESIGN §1), without numpy and without the verifier. A final test checks
solver plans with an independent walker too, so that the solver is tested on its own and not only
through shared.verify.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coordinator.solver import solve
from shared.costs import KAPPA, build_problem, first_row, subsequent_rows
from shared.model import Robot, Task
from shared.paths import Euclidean
from tests.props import examples

SKILLS = ("cold", "heavy")
MARGIN = 1e-6  # entries this close to a boundary are checked by the explicit boundary tests instead
PROPS = settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow])


def dist(a, b):
    return math.hypot(a[0] - b[0], a[1] - b[1])


def brute_first(robot: Robot, task: Task, now: float, speed_factor: float):
    """(cost, raw distance, lateness) of robot doing task first; None for the cost when the lateness is
    within MARGIN of the boundary (not decided here)."""
    d1 = dist(robot.pose, task.pickup) + dist(task.pickup, task.delivery)
    start = now if robot.available_at is None else max(now, robot.available_at)
    late = start + d1 / (robot.speed * speed_factor) + task.load_time - task.delivery_time
    if not task.skills <= robot.skills:
        return KAPPA, d1, late
    if abs(late) < MARGIN:
        return None, d1, late
    return (d1 if late <= 0 else KAPPA), d1, late


def brute_subsequent(speed, skills, k: Task, j: Task, speed_factor: float):
    """C^s[k, j] from the definition; None within MARGIN of the time boundary."""
    if not k.skills <= skills:
        return math.inf  # the class can never be doing k: the row is never used
    slack = j.delivery_time - (k.delivery_time + k.unload_time + j.load_time)
    if abs(slack) < MARGIN:
        return None
    if slack <= 0:
        return math.inf
    d2 = dist(k.delivery, j.pickup) + dist(j.pickup, j.delivery)
    if not j.skills <= skills:
        return KAPPA
    if abs(d2 / (speed * speed_factor) - slack) < MARGIN:
        return None
    return d2 if d2 / (speed * speed_factor) <= slack else KAPPA


coord = st.floats(0, 30, allow_nan=False)
point = st.tuples(coord, coord)
skillset = st.frozensets(st.sampled_from(SKILLS), max_size=2)
task_raw = st.tuples(point, point, st.floats(1, 80), st.floats(0, 3), st.floats(0, 3), skillset)
robot_raw = st.tuples(point, st.floats(0.3, 2.0), skillset, st.one_of(st.none(), st.floats(0, 40)))


def make_tasks(raw):
    return [Task(f"T{j}", p, d, t, load, unload, s) for j, (p, d, t, load, unload, s) in enumerate(raw)]


def make_robots(raw):
    return [Robot(f"R{i}", p, v, 0.3, s, available_at=a) for i, (p, v, s, a) in enumerate(raw)]


@PROPS
@given(st.lists(task_raw, min_size=1, max_size=8), st.lists(robot_raw, min_size=1, max_size=4),
       st.floats(0, 20), st.sampled_from([1.0, 0.8]))
def test_first_row_matches_the_brute_force(traw, rraw, now, sf):
    tasks, robots = make_tasks(traw), make_robots(rraw)
    for r in robots:
        row = first_row(r, tasks, Euclidean(), now, sf)
        for j, t in enumerate(tasks):
            cost, d1, late = brute_first(r, t, now, sf)
            assert row.distance[j] == pytest.approx(d1, abs=1e-9)
            assert row.late[j] == pytest.approx(late, abs=1e-9)
            if cost is not None:
                assert row.cost[j] == pytest.approx(cost), (r, t, late)


@PROPS
@given(st.lists(task_raw, min_size=1, max_size=8), st.floats(0.3, 2.0), skillset, st.sampled_from([1.0, 0.8]))
def test_subsequent_rows_match_the_brute_force(traw, speed, skills, sf):
    tasks = make_tasks(traw)
    cls = Robot("R", (0.0, 0.0), speed, 0.3, skills).robot_class
    rows = subsequent_rows(cls, tasks, range(len(tasks)), Euclidean(), sf)
    assert rows.shape == (len(tasks), len(tasks))
    for k, tk in enumerate(tasks):
        for j, tj in enumerate(tasks):
            want = brute_subsequent(speed, skills, tk, tj, sf)
            if want is not None:
                assert rows[k, j] == pytest.approx(want), (k, j, tk, tj)


def test_subsequent_rows_for_a_shard_are_the_same_rows():
    tasks = make_tasks([((0, 0), (1, 0), 10.0 * (j + 1), 0.5, 0.5, frozenset()) for j in range(5)])
    cls = Robot("R", (0.0, 0.0), 1.0).robot_class
    full = subsequent_rows(cls, tasks, range(5), Euclidean())
    part = subsequent_rows(cls, tasks, [3, 1], Euclidean())
    assert np.array_equal(part, full[[3, 1]])
    assert subsequent_rows(cls, tasks, [], Euclidean()).shape == (0, 5)


# --- the boundaries, exactly -----------------------------------------------------------------------

@pytest.mark.parametrize("delivery_time, feasible", [
    (3.0, True),  # on time to the microsecond: feasible
    (3.0 - 1e-3, False),  # 1 ms late: infeasible (the mask allows no lateness at all)
    (3.0 - 0.5, False),
    (3.0 - 4.0, False),  # even 4 s late: a loosened mask (e.g. late <= 5) shows here
    (3.0 + 1e-3, True),
])
def test_first_row_lateness_boundary(delivery_time, feasible):
    r = Robot("A", (0.0, 0.0), 1.0)
    t = Task("t", (1.0, 0.0), (3.0, 0.0), delivery_time)
    row = first_row(r, [t], Euclidean(), 0.0)
    assert row.late[0] == pytest.approx(3.0 - delivery_time)
    assert row.cost[0] == (3.0 if feasible else KAPPA)


def test_the_masks_tolerances_are_inclusive():
    # Lateness of exactly 1e-9 s (available at 1e-9, a task at its pose due at 0): still feasible.
    r = Robot("A", (0.0, 0.0), 1.0, available_at=1e-9)
    row = first_row(r, [Task("t", (0.0, 0.0), (0.0, 0.0), 0.0)], Euclidean(), 0.0)
    assert row.late[0] == 1e-9 and row.cost[0] == 0.0
    # A subsequent leg of exactly slack + 1e-9 s: 1.000000001 m at 1 m/s with 1 s of slack.
    k = Task("k", (0.0, 0.0), (0.0, 0.0), 10.0)
    j = Task("j", (1.000000001, 0.0), (1.000000001, 0.0), 11.0)
    rows = subsequent_rows(Robot("A", (0, 0), 1.0).robot_class, [k, j], [0], Euclidean())
    assert 1.0 + 1e-9 == 1.000000001 and rows[0, 1] == 1.000000001


def test_an_oracle_without_a_matrix_gives_the_same_rows():
    class Plain:  # distances one source at a time only, as a minimal DistanceOracle
        def distances(self, source, targets):
            return Euclidean().distances(source, targets)

        def distance(self, a, b):
            return Euclidean().distance(a, b)

    tasks = make_tasks([((j, 0), (j + 1, 1), 10.0 * (j + 1), 0.5, 0.5, frozenset()) for j in range(4)])
    cls = Robot("R", (0.0, 0.0), 1.0).robot_class
    assert np.array_equal(subsequent_rows(cls, tasks, [2, 0, 1], Plain()),
                          subsequent_rows(cls, tasks, [2, 0, 1], Euclidean()))


def test_first_row_counts_load_time_availability_and_speed_factor():
    t = Task("t", (1.0, 0.0), (3.0, 0.0), 10.0, load_time=2.0)
    r = Robot("A", (0.0, 0.0), 1.0)
    assert first_row(r, [t], Euclidean(), 0.0).late[0] == pytest.approx(-5.0)
    assert first_row(r.with_(available_at=6.0), [t], Euclidean(), 0.0).late[0] == pytest.approx(1.0)
    assert first_row(r.with_(available_at=6.0), [t], Euclidean(), 0.0).cost[0] == KAPPA
    assert first_row(r, [t], Euclidean(), 5.5).cost[0] == KAPPA  # now = 5.5: 0.5 s late
    assert first_row(r, [t], Euclidean(), 0.0, speed_factor=0.5).late[0] == pytest.approx(-2.0)
    assert first_row(r, [t], Euclidean(), 0.0, speed_factor=0.3).cost[0] == KAPPA
    assert first_row(r, [t], Euclidean(), 0.0, kappa=77.0, speed_factor=0.3).cost[0] == 77.0


def test_first_row_skills_and_unreachable():
    t = Task("t", (1.0, 0.0), (3.0, 0.0), 10.0, skills=frozenset({"cold"}))
    assert first_row(Robot("A", (0.0, 0.0), 1.0), [t], Euclidean(), 0.0).cost[0] == KAPPA
    assert first_row(Robot("A", (0.0, 0.0), 1.0, skills=frozenset({"cold", "x"})), [t], Euclidean(), 0.0).cost[0] == 3.0

    class Walled(Euclidean):  # the pick-up is cut off
        def distances(self, source, targets):
            return np.full(len(np.asarray(targets).reshape(-1, 2)), np.inf)

    row = first_row(Robot("A", (0.0, 0.0), 1.0, skills=frozenset({"cold"})), [t], Walled(), 0.0)
    assert row.cost[0] == KAPPA and math.isinf(row.distance[0])
    empty = first_row(Robot("A", (0, 0), 1.0), [], Euclidean(), 0.0)
    assert empty.cost.shape == empty.distance.shape == empty.late.shape == (0,)


def pair(t_j, load_j=0.0, unload_k=0.0, skills_j=frozenset(), skills_k=frozenset()):
    k = Task("k", (0.0, 0.0), (0.0, 0.0), 10.0, unload_time=unload_k, skills=skills_k)
    j = Task("j", (3.0, 0.0), (5.0, 0.0), t_j, load_time=load_j, skills=skills_j)  # d2 = 3 + 2 = 5 m
    return [k, j]


@pytest.mark.parametrize("t_j, load_j, unload_k, want", [
    (15.0, 0.0, 0.0, 5.0),  # 5 m in exactly the 5 s of slack
    (15.0 - 1e-3, 0.0, 0.0, KAPPA),  # 1 ms short
    (16.0, 0.5, 0.5, 5.0),  # load and unload take the extra second
    (16.0, 0.6, 0.5, KAPPA),
    (10.0, 0.0, 0.0, math.inf),  # no slack at all: j is not after k
    (10.5, 0.0, 1.0, math.inf),  # negative slack after unloading
    (10.0 + 1e-3, 0.0, 0.0, KAPPA),  # after k, but too little slack for the distance
])
def test_subsequent_time_boundaries(t_j, load_j, unload_k, want):
    tasks = pair(t_j, load_j, unload_k)
    cls = Robot("R", (0.0, 0.0), 1.0).robot_class
    rows = subsequent_rows(cls, tasks, [0, 1], Euclidean())
    assert rows[0, 1] == want
    assert rows[1, 0] == math.inf and rows[0, 0] == math.inf and rows[1, 1] == math.inf


def test_subsequent_skills_and_speed():
    slow = Robot("R", (0.0, 0.0), 0.5).robot_class
    assert subsequent_rows(slow, pair(25.0), [0], Euclidean())[0, 1] == 5.0  # 10 s of 15
    assert subsequent_rows(slow, pair(15.0), [0], Euclidean())[0, 1] == KAPPA
    assert subsequent_rows(slow, pair(25.0), [0], Euclidean(), speed_factor=0.25)[0, 1] == KAPPA
    assert subsequent_rows(slow, pair(25.0), [0], Euclidean(), kappa=9.0, speed_factor=0.25)[0, 1] == 9.0
    plain = Robot("R", (0.0, 0.0), 1.0).robot_class
    assert subsequent_rows(plain, pair(25.0, skills_j=frozenset({"cold"})), [0], Euclidean())[0, 1] == KAPPA
    assert subsequent_rows(plain, pair(25.0, skills_k=frozenset({"cold"})), [0], Euclidean())[0, 1] == math.inf
    cold = Robot("R", (0.0, 0.0), 1.0, skills=frozenset({"cold"})).robot_class
    assert subsequent_rows(cold, pair(25.0, skills_j=frozenset({"cold"}), skills_k=frozenset({"cold"})),
                           [0], Euclidean())[0, 1] == 5.0


# --- the solver on its own ------------------------------------------------------------------------------

def walk(plan, robots, tasks, now):
    """An independent check of a plan on the open plane: coverage, skills, every delivery on time."""
    by_t, by_r = {t.id: t for t in tasks}, {r.id: r for r in robots}
    placed = [t for c in plan.chains.values() for t in c]
    assert sorted(placed + [x.task for x in plan.rejected]) == sorted(by_t), "coverage"
    total = 0.0
    for rid, chain in plan.chains.items():
        r = by_r[rid]
        here, t = r.pose, (now if r.available_at is None else max(now, r.available_at))
        for tid in chain:
            task = by_t[tid]
            assert task.skills <= r.skills, (rid, tid)
            d = dist(here, task.pickup) + dist(task.pickup, task.delivery)
            total += d
            assert t + d / r.speed + task.load_time <= task.delivery_time + 1e-6, (rid, tid)
            here, t = task.delivery, task.delivery_time + task.unload_time
    assert plan.total_distance == pytest.approx(total, rel=1e-6, abs=1e-6)


@PROPS
@given(st.lists(task_raw, min_size=1, max_size=9), st.lists(robot_raw, min_size=1, max_size=4),
       st.sampled_from(["lexicographic", "dream"]))
def test_solver_plans_pass_an_independent_walk_without_the_verifier(traw, rraw, method):
    tasks, robots = make_tasks(traw), make_robots(rraw)
    plan = solve(build_problem(robots, tasks, 0.0), method, check=False)
    walk(plan, robots, tasks, 0.0)
