"""The verifier given bad plans: every check it makes must reject the plan that breaks it, with its message.

Each test starts from a hand-made valid plan (checked valid in `base`), breaks one thing and requires the
verifier's own message for that thing. The property test at the end corrupts solver plans at random.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from coordinator.solver import solve
from shared.costs import KAPPA, Problem, build_problem
from shared.generate import heterogeneous
from shared.maps import OccupancyMap
from shared.model import Mode, Robot, Task
from shared.plan import Plan, RejectCode, Rejection
from shared.verify import EPS_D, EPS_T, verify
from tests.props import examples

# A (cold) at x=0, B at x=10, C at x=30 (active, idle), Z at x=20 at rest; all 1 m/s on the open plane.
ROBOTS = [
    Robot("A", (0.0, 0.0), 1.0, skills=frozenset({"cold"})),
    Robot("B", (10.0, 0.0), 1.0),
    Robot("C", (30.0, 0.0), 1.0),
    Robot("Z", (20.0, 0.0), 1.0, mode=Mode.REST),
]
TASKS = [
    Task("t1", (1.0, 0.0), (3.0, 0.0), 20.0, skills=frozenset({"cold"})),  # A: 3 m, on time by 17 s
    Task("t2", (11.0, 0.0), (13.0, 0.0), 20.0),  # B: 3 m
    Task("t3", (4.0, 0.0), (6.0, 0.0), 40.0),  # A after t1: 1 + 2 m from (3, 0), free at 20 s
]


def problem_of(robots=ROBOTS, tasks=TASKS, now=0.0, omap=None) -> Problem:
    return build_problem(list(robots), list(tasks), now, omap)


def base_plan() -> Plan:
    return Plan({"A": ["t1", "t3"], "B": ["t2"]}, [], ["C", "Z"], [], 9.0, 0, 0.0, "hand")


def errors(plan, problem=None):
    return verify(plan, problem if problem is not None else problem_of()).errors


def assert_rejected(plan, fragment, problem=None):
    errs = errors(plan, problem)
    assert any(fragment in e for e in errs), errs
    return errs


def test_the_hand_made_plan_is_valid_and_its_times_are_walked():
    v = verify(base_plan(), problem_of())
    assert v.ok, v.errors
    assert v.distance == pytest.approx(9.0)
    t3 = v.times["t3"]
    assert (t3.robot, t3.depart, t3.arrive_pickup, t3.arrive_delivery, t3.free) == ("A", 20.0, 21.0, 23.0, 40.0)
    assert v.times["t1"].arrive_pickup == pytest.approx(1.0) and v.times["t2"].distance == pytest.approx(3.0)


def test_times_are_walked_at_the_robots_own_speed_with_loading():
    robot = Robot("A", (0.0, 0.0), 2.0)
    t = Task("t", (4.0, 0.0), (10.0, 0.0), 20.0, load_time=1.5, unload_time=2.0)
    v = verify(Plan({"A": ["t"]}, [], [], [], 10.0, 0, 0.0, "hand"), build_problem([robot], [t], 1.0))
    assert v.ok, v.errors
    tt = v.times["t"]
    assert (tt.robot, tt.depart, tt.arrive_pickup, tt.leave_pickup, tt.arrive_delivery, tt.deliver, tt.free,
            tt.distance) == ("A", 1.0, 3.0, 4.5, 7.5, 20.0, 22.0, 10.0)
    assert tt.to_dict() == {"robot": "A", "depart": 1.0, "arrive_pickup": 3.0, "leave_pickup": 4.5,
                            "arrive_delivery": 7.5, "deliver": 20.0, "free": 22.0, "distance": 10.0}
    third = dataclasses.replace(tt, depart=1.0 / 3.0)
    assert third.to_dict()["depart"] == 0.333 and third.to_dict()["robot"] == "A"


# --- coverage ---------------------------------------------------------------------------------------

def test_a_dropped_task_is_neither_planned_nor_rejected():
    p = base_plan()
    p.chains["A"] = ["t1"]
    p.total_distance = 6.0
    assert assert_rejected(p, "task t3 is neither planned nor rejected") == ["task t3 is neither planned nor rejected"]


def test_a_task_in_two_chains_is_a_duplicate():
    p = base_plan()
    p.chains["B"] = ["t2", "t3"]
    assert_rejected(p, "task t3 appears twice (A and B)")


def test_a_task_twice_in_one_chain_is_a_duplicate():
    p = base_plan()
    p.chains["A"] = ["t1", "t3", "t3"]
    assert_rejected(p, "task t3 appears twice (A and A)")


def test_an_unknown_task_in_a_chain():
    p = base_plan()
    p.chains["B"] = ["t2", "ghost"]
    errs = assert_rejected(p, "B: unknown task 'ghost'")
    assert len(errs) == 1, errs  # the walk stops at it: no distance or timing noise


def test_an_unknown_rejected_task():
    p = base_plan()
    p.rejected = [Rejection("ghost", RejectCode.TOO_LATE, "late")]
    assert assert_rejected(p, "rejected unknown task 'ghost'") == ["rejected unknown task 'ghost'"]


def test_a_task_both_planned_and_rejected():
    p = base_plan()
    p.rejected = [Rejection("t2", RejectCode.FLEET_BUSY, "busy")]
    assert_rejected(p, "task t2 is both planned (B) and rejected")


def test_a_task_rejected_twice():
    p = base_plan()
    p.chains = {"A": ["t1", "t3"]}
    p.rest = ["B", "C", "Z"]
    p.total_distance = 6.0
    p.rejected = [Rejection("t2", RejectCode.FLEET_BUSY, "busy"), Rejection("t2", RejectCode.TOO_LATE, "late")]
    assert assert_rejected(p, "task t2 is both planned (rejected) and rejected") == [
        "task t2 is both planned (rejected) and rejected"]


def test_a_rejection_without_a_reason():
    p = base_plan()
    p.chains = {"A": ["t1", "t3"]}
    p.rest = ["B", "C", "Z"]
    p.total_distance = 6.0
    p.rejected = [Rejection("t2", RejectCode.FLEET_BUSY, "")]
    assert assert_rejected(p, "task t2 rejected without a reason") == ["task t2 rejected without a reason"]
    p.rejected = [Rejection("t2", RejectCode.FLEET_BUSY, "busy")]
    assert verify(p, problem_of()).ok  # the same plan with a reason is fine


# --- robots and modes ---------------------------------------------------------------------------------

def test_a_chain_for_an_unknown_robot():
    p = base_plan()
    p.chains["Q"] = p.chains.pop("B")
    assert_rejected(p, "chain for unknown robot 'Q'")


def test_an_unknown_robot_does_not_hide_the_errors_of_the_chains_after_it():
    p = base_plan()
    p.chains = {"Q": ["t2"], "A": ["t1", "t3"], "C": []}  # C: empty; and A's t3 made late below
    tasks = [dataclasses.replace(t, delivery_time=22.0) if t.id == "t3" else t for t in TASKS]
    errs = errors(p, problem_of(tasks=tasks))
    assert "chain for unknown robot 'Q'" in errs and "empty chain for C" in errs
    assert "A reaches t3's delivery 1.000 s late" in errs


def test_a_chain_for_a_failed_robot():
    robots = [r.with_(mode=Mode.FAILED) if r.id == "B" else r for r in ROBOTS]
    pr = problem_of()
    failed = Problem(robots, pr.tasks, pr.first, pr.subsequent, pr.kappa, pr.now, pr.speed_factor,
                     pr.first_distance, pr.first_late, pr.oracles)  # the same costs, B now failed
    assert_rejected(base_plan(), "chain for failed robot B", failed)


def test_an_empty_chain():
    p = base_plan()
    p.chains["C"] = []
    p.rest = ["Z"]
    assert assert_rejected(p, "empty chain for C") == ["empty chain for C"]


def test_a_rest_robot_with_work_must_be_activated():
    p = base_plan()
    p.chains = {"A": ["t1", "t3"], "Z": ["t2"]}
    p.rest = ["B", "C"]
    p.total_distance = 6.0 + math.hypot(9, 0) + 2.0  # Z from x=20 to the pick-up at 11, on to 13
    assert_rejected(p, "rest robot Z has work but is not listed as activated")
    p.activated = ["Z"]
    assert verify(p, problem_of()).ok, verify(p, problem_of()).errors


def test_only_rest_robots_can_be_activated():
    p = base_plan()
    p.activated = ["A"]
    assert_rejected(p, "activated A is not a rest robot")
    p.activated = ["Q"]
    assert_rejected(p, "activated Q is not a rest robot")


def test_an_activated_robot_needs_work():
    p = base_plan()
    p.activated = ["Z"]
    assert assert_rejected(p, "activated Z has no work") == ["activated Z has no work"]


def test_a_robot_sent_to_rest_cannot_have_work():
    p = base_plan()
    p.rest = ["A", "C", "Z"]
    assert assert_rejected(p, "A is sent to rest but has work") == ["A is sent to rest but has work"]


# --- skills, reachability, lateness, distance -------------------------------------------------------------

def test_a_robot_without_the_skills():
    p = base_plan()
    p.chains = {"A": ["t3"], "B": ["t1", "t2"]}
    # B: (10,0) -> t1 (1,0) -> (3,0): 11 m by 11 s, free at 20; -> t2 pick-up (11,0), (13,0): 10 m by 30 s: late
    p.total_distance = (4 + 2) + 11 + 10
    errs = assert_rejected(p, "B lacks skills ['cold'] for t1")
    assert not any("t1's delivery" in e for e in errs)  # t1 itself is on time: only the skill is wrong


def test_unreachable_pickup_on_a_map():
    # A room at the top right, closed on every side: its cells are free, but nobody gets in.
    omap = OccupancyMap.from_ascii("\n".join([
        "............#...#",
        "............#...#",
        "............#####",
        ".................",
        ".................",
    ]), resolution=1.0)
    robot = Robot("A", (0.5, 0.5), 1.0, radius=0.3)
    inside = Task("in", (14.5, 4.5), (1.5, 0.5), 100.0)
    pr = build_problem([robot], [inside], 0.0, omap)
    assert not math.isfinite(pr.first_distance[0, 0])  # the premise: the pick-up is walled in
    plan = Plan({"A": ["in"]}, [], [], [], 0.0, 0, 0.0, "hand")
    assert_rejected(plan, "A: in is unreachable from its position", pr)


def lateness_problem(delivery_time, load=0.0):
    """One robot at the origin, 1 m/s, one task whose delivery it reaches at exactly 3 s (+ load)."""
    robot = Robot("A", (0.0, 0.0), 1.0)
    return build_problem([robot], [Task("t", (1.0, 0.0), (3.0, 0.0), delivery_time, load)], 0.0, sparse=False)


ONE = Plan({"A": ["t"]}, [], [], [], 3.0, 0, 0.0, "hand")


@pytest.mark.parametrize("slack, ok", [
    (0.0, True),  # arrives exactly at the delivery time
    (-0.5 * EPS_T, True),  # late by less than the tolerance
    (-EPS_T, True),  # late by exactly the tolerance ((3 - 1e-6) + 1e-6 == 3.0 in floats): still accepted
    (-2 * EPS_T, False),  # late by twice the tolerance
    (-1e-3, False),
    (+1e-3, True),
])
def test_lateness_at_the_exact_boundary(slack, ok):
    v = verify(ONE, lateness_problem(3.0 + slack))
    assert v.ok is ok, v.errors
    if not ok:
        assert v.errors == [f"A reaches t's delivery {-slack:.3f} s late"]


def test_load_time_counts_towards_lateness():
    assert verify(ONE, lateness_problem(5.0, load=2.0)).ok
    v = verify(ONE, lateness_problem(4.5, load=2.0))
    assert v.errors == ["A reaches t's delivery 0.500 s late"]


def test_a_later_robot_availability_makes_it_late():
    pr = lateness_problem(10.0)
    late = Problem([pr.robots[0].with_(available_at=8.0)], pr.tasks, pr.first, pr.subsequent, pr.kappa, 0.0,
                   1.0, pr.first_distance, pr.first_late, pr.oracles)
    assert verify(ONE, late).errors == ["A reaches t's delivery 1.000 s late"]
    early = Problem(pr.robots, pr.tasks, pr.first, pr.subsequent, pr.kappa, 7.0, 1.0, pr.first_distance,
                    pr.first_late, pr.oracles)  # now = 7: it starts at 7 and arrives at 10
    assert verify(ONE, early).ok


def test_the_planning_speed_factor_is_used():
    pr = lateness_problem(5.0)
    slow = dataclasses.replace(pr, speed_factor=0.5)  # 3 m at 0.5 m/s: 6 s, due at 5 s
    assert verify(ONE, slow).errors == ["A reaches t's delivery 1.000 s late"]


def test_the_next_task_starts_at_the_previous_finish_time_with_unload():
    robot = Robot("A", (0.0, 0.0), 1.0)
    t1 = Task("t1", (1.0, 0.0), (3.0, 0.0), 10.0, unload_time=4.0)
    t2 = Task("t2", (3.0, 0.0), (5.0, 0.0), 16.0)  # from (3,0) at 14 s: 2 m, arrives at 16
    plan = Plan({"A": ["t1", "t2"]}, [], [], [], 5.0, 0, 0.0, "hand")
    assert verify(plan, build_problem([robot], [t1, t2], 0.0)).ok
    t2_early = dataclasses.replace(t2, delivery_time=15.5)
    assert verify(plan, build_problem([robot], [t1, t2_early], 0.0)).errors == [
        "A reaches t2's delivery 0.500 s late"]


@pytest.mark.parametrize("reported, ok", [
    (9.0, True),
    (9.0 * (1 + 0.5 * EPS_D), True),
    (9.0 * (1 + 2 * EPS_D), False),
    (9.0 * (1 - 2 * EPS_D), False),
    (8.0, False),
])
def test_the_reported_total_distance(reported, ok):
    p = base_plan()
    p.total_distance = reported
    errs = errors(p)
    assert (not errs) is ok, errs
    if not ok:
        assert errs == [f"reported total distance {reported:.3f} differs from the walked 9.000"]


def test_a_total_exactly_at_the_tolerance_is_accepted():
    # 15.625 m walked; 15.640625 differs by exactly 1e-3 x 15.625 = 0.015625 in floats.
    pr = build_problem([Robot("A", (0.0, 0.0), 1.0)], [Task("t", (15.625, 0.0), (15.625, 0.0), 100.0)], 0.0)
    edge = Plan({"A": ["t"]}, [], [], [], 15.640625, 0, 0.0, "hand")
    assert abs(15.625 - edge.total_distance) == EPS_D * 15.625  # the premise
    assert verify(edge, pr).ok
    assert not verify(dataclasses.replace(edge, total_distance=15.640626), pr).ok


def test_small_totals_use_an_absolute_tolerance():
    # Walked 3 m: the tolerance is EPS_D * max(1, 3) = 3 mm; below 1 m it stays 1 mm.
    assert verify(dataclasses.replace(ONE, total_distance=3.0 + 2.5e-3), lateness_problem(10.0)).ok
    assert not verify(dataclasses.replace(ONE, total_distance=3.0 + 4e-3), lateness_problem(10.0)).ok
    near = build_problem([Robot("A", (0.0, 0.0), 1.0)], [Task("t", (0.1, 0.0), (0.2, 0.0), 5.0)], 0.0)
    tiny = Plan({"A": ["t"]}, [], [], [], 0.2 + 0.9e-3, 0, 0.0, "hand")
    assert verify(tiny, near).ok
    assert not verify(dataclasses.replace(tiny, total_distance=0.2 + 1.2e-3), near).ok


# --- explicit cost matrices (no oracle: the matrices are the distances) ---------------------------------

def matrix_problem(first, sub):
    robots = [Robot("R1", (0.0, 0.0), 1.0)]
    tasks = [Task("T1", (0, 0), (0, 0), 100.0), Task("T2", (0, 0), (0, 0), 200.0)]
    return Problem(robots, tasks, np.array(first, dtype=float), [np.array(sub, dtype=float)])


def test_matrix_problem_distances_come_from_the_matrices():
    pr = matrix_problem([[5.0, 7.0]], [[np.inf, 2.0], [np.inf, np.inf]])
    plan = Plan({"R1": ["T1", "T2"]}, [], [], [], 7.0, 0, 0.0, "hand")
    v = verify(plan, pr)
    assert v.ok, v.errors
    assert v.times["T2"].distance == 2.0


def test_matrix_problem_infeasible_first_and_subsequent_entries():
    pr = matrix_problem([[KAPPA, 7.0]], [[np.inf, KAPPA], [np.inf, np.inf]])
    plan = Plan({"R1": ["T1", "T2"]}, [], [], [], 2 * KAPPA, 0, 0.0, "hand")
    errs = verify(plan, pr).errors
    assert "R1: start -> T1 is infeasible in the given cost matrix" in errs
    assert "R1: T1 -> T2 is infeasible in the given cost matrix" in errs


def test_matrix_problem_order_without_an_edge_is_unreachable():
    pr = matrix_problem([[5.0, 7.0]], [[np.inf, 2.0], [np.inf, np.inf]])
    plan = Plan({"R1": ["T2", "T1"]}, [], [], [], 7.0, 0, 0.0, "hand")
    assert_rejected(plan, "R1: T1 is unreachable from T2", pr)


# --- random corruptions of solver plans -------------------------------------------------------------

CORRUPTIONS = ("swap", "drop", "duplicate", "delay", "reassign", "reject_planned", "unknown")


def _corrupt(kind, plan: Plan, problem: Problem, data):
    """Apply one corruption; returns (plan, problem, expected message fragment)."""
    plan = copy.deepcopy(plan)
    tasks = {t.id: t for t in problem.tasks}
    chains = {r: c for r, c in plan.chains.items() if c}
    pick = lambda xs: xs[data.draw(st.integers(0, len(xs) - 1))]
    if kind == "swap":
        long = sorted(r for r, c in chains.items() if len(c) >= 2)
        assume(long)
        r = pick(long)
        k = data.draw(st.integers(0, len(chains[r]) - 2))
        c = chains[r]
        assume(tasks[c[k]].delivery_time < tasks[c[k + 1]].delivery_time)
        c[k], c[k + 1] = c[k + 1], c[k]
        return plan, problem, f"{r} reaches {c[k + 1]}'s delivery"
    if kind == "drop":
        r = pick(sorted(chains))
        tid = plan.chains[r].pop(data.draw(st.integers(0, len(chains[r]) - 1)))
        return plan, problem, f"task {tid} is neither planned nor rejected"
    if kind == "duplicate":
        r, other = pick(sorted(chains)), pick(sorted(chains))
        tid = pick(chains[r])
        plan.chains[other].append(tid)
        return plan, problem, f"task {tid} appears twice"
    if kind == "delay":
        r = pick(sorted(chains))
        last = max(tasks[t].delivery_time for t in chains[r])
        robots = [x.with_(available_at=last + 1.0) if x.id == r else x for x in problem.robots]
        late = Problem(robots, problem.tasks, problem.first, problem.subsequent, problem.kappa, problem.now,
                       problem.speed_factor, problem.first_distance, problem.first_late, problem.oracles)
        return plan, late, f"{r} reaches {chains[r][0]}'s delivery"
    if kind == "reassign":
        skills = {x.id: x.skills for x in problem.robots}
        moves = sorted((t, r) for rr, c in chains.items() for t in c for r in chains
                       if not tasks[t].skills <= skills[r])
        assume(moves)
        tid, r = pick(moves)
        src = next(rr for rr, c in chains.items() if tid in c)
        plan.chains[src].remove(tid)
        plan.chains[r].append(tid)
        return plan, problem, f"{r} lacks skills {sorted(tasks[tid].skills - skills[r])} for {tid}"
    if kind == "reject_planned":
        r = pick(sorted(chains))
        tid = pick(chains[r])
        plan.rejected.append(Rejection(tid, RejectCode.FLEET_BUSY, "busy"))
        return plan, problem, f"task {tid} is both planned ({r}) and rejected"
    r = pick(sorted(chains))
    plan.chains[r].insert(data.draw(st.integers(0, len(chains[r]))), "nosuch")
    return plan, problem, f"{r}: unknown task 'nosuch'"


@settings(max_examples=examples(60), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(st.integers(0, 5), st.sampled_from(CORRUPTIONS), st.data())
def test_every_random_corruption_of_a_valid_plan_is_rejected_with_its_message(seed, kind, data):
    problem, plan = _solved(seed)
    assert verify(plan, problem).ok
    bad, bad_problem, fragment = _corrupt(kind, plan, problem, data)
    errs = verify(bad, bad_problem).errors
    assert any(fragment in e for e in errs), (kind, fragment, errs)


_SOLVED: dict[int, tuple[Problem, Plan]] = {}


def _solved(seed):
    """A few solved heterogeneous instances (3 classes, skills), solved once per test session."""
    if seed not in _SOLVED:
        robots, tasks = heterogeneous(14, 6, seed, rate=0.3)
        problem = build_problem(robots, tasks, 0.0)
        _SOLVED[seed] = (problem, solve(problem))
    return _SOLVED[seed]
