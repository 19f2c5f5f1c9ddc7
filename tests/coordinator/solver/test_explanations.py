"""Every rejection code from the solver's own explanation, with several able robots, and the robot it names.

The fleets here always hold more than one robot that could be named, listed worst-placed first, so that a
reason naming the first or the worst robot instead of the best-placed one fails.
"""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.solver import explain, solve
from shared.costs import KAPPA, Problem, build_problem
from shared.maps import OccupancyMap
from shared.model import Mode, Robot, Task
from shared.plan import RejectCode


def rejections(problem, method="lexicographic"):
    plan = solve(problem, method)
    return plan, {r.task: r for r in plan.rejected}


def test_missing_skill_when_no_single_robot_has_every_skill():
    robots = [Robot("C", (0, 0), 1.0, skills=frozenset({"cold"})), Robot("H", (1, 0), 1.0, skills=frozenset({"heavy"})),
              Robot("P", (2, 0), 1.0)]
    task = Task("both", (1, 0), (2, 0), 100.0, skills=frozenset({"cold", "heavy"}))
    _, rej = rejections(build_problem(robots, [task], 0.0))
    r = rej["both"]
    assert r.code is RejectCode.MISSING_SKILL and r.robot is None and r.short_by is None
    assert r.reason == "needs skills ['cold', 'heavy']; no available robot has them (fleet skills: ['cold', 'heavy'])"


def test_missing_skill_counts_only_usable_robots():
    """The only robot with the skill has failed: the explanation must not count it."""
    robots = [Robot("A", (0, 0), 1.0), Robot("K", (1, 0), 1.0, skills=frozenset({"cold"}))]
    task = Task("c", (1, 0), (2, 0), 100.0, skills=frozenset({"cold"}))
    pr = build_problem(robots, [task], 0.0)
    failed = Problem([robots[0], robots[1].with_(mode=Mode.FAILED)], pr.tasks, pr.first, pr.subsequent, pr.kappa,
                     pr.now, pr.speed_factor, pr.first_distance, pr.first_late, pr.oracles)
    plan, rej = rejections(failed)
    assert plan.chains == {} and rej["c"].code is RejectCode.MISSING_SKILL
    assert "fleet skills: none" in rej["c"].reason
    usable = np.array([True, False])
    assert explain(failed, 0, usable).code is RejectCode.MISSING_SKILL
    assert explain(failed, 0, None).code is not RejectCode.MISSING_SKILL  # K counts when it is usable


def corridor_map():
    """Two open halls joined by a 1 m corridor: the 0.2 m robots pass it, the 0.45 m (heavy) ones cannot."""
    rows = (["#" * 40] + ["#" + "." * 12 + "#" * 14 + "." * 12 + "#"] * 8
            + ["#" + "." * 38 + "#"] * 2 + ["#" + "." * 12 + "#" * 14 + "." * 12 + "#"] * 8 + ["#" * 40])
    return OccupancyMap.from_ascii("\n".join(rows), resolution=0.5, name="corridor")


def test_unreachable_is_the_explanations_own_when_the_points_are_on_the_map():
    omap = corridor_map()
    heavy = frozenset({"heavy"})
    robots = [Robot("H1", (2.0, 2.0), 0.7, 0.45, heavy), Robot("H2", (3.0, 8.0), 0.7, 0.45, heavy),
              Robot("S", (3.0, 2.0), 1.0, 0.2)]
    task = Task("over", (17.0, 2.0), (18.0, 7.0), 500.0, skills=heavy)  # in the far hall
    ok = Task("near", (4.0, 4.0), (5.0, 4.0), 500.0, skills=heavy)  # in the near hall: the heavies can
    for p in (task.pickup, task.delivery):
        omap.check_point(p, "point", 0.45)  # the submission-time check passes: free even for a heavy one
    pr = build_problem(robots, [task, ok], 0.0, omap)
    # The premise: the small robot reaches the far hall, the heavies do not.
    assert np.isfinite(pr.first_distance[2, 0]) and np.isinf(pr.first_distance[:2, 0]).all()
    plan, rej = rejections(pr)
    r = rej["over"]
    assert r.code is RejectCode.UNREACHABLE and r.robot is None
    assert "cannot be reached by any robot with the skills (2 tried" in r.reason
    assert "near" not in rej and plan.robot_of()["near"] in ("H1", "H2")


FAR_FIRST = [Robot("far", (-100.0, 0.0), 1.0), Robot("mid", (-30.0, 0.0), 1.0), Robot("near", (-10.0, 0.0), 1.0),
             Robot("mid2", (-20.0, 0.0), 1.0)]


def test_too_late_names_the_best_placed_able_robot_and_by_how_much():
    # Closest of all is a robot without the skill; of the able ones, "near" arrives first (11 s for 5 s).
    robots = [Robot("unskilled", (0.5, 0.0), 5.0)] + [r.with_(skills=frozenset({"cold"})) for r in FAR_FIRST]
    task = Task("late", (0.0, 0.0), (1.0, 0.0), 5.0, skills=frozenset({"cold"}))
    for method in ("lexicographic", "dream", "milp"):
        _, rej = rejections(build_problem(robots, [task], 0.0), method)
        r = rej["late"]
        assert r.code is RejectCode.TOO_LATE and r.robot == "near", method
        assert r.short_by == pytest.approx(6.0)
        assert r.reason == ("near, the best placed robot with the skills, would arrive 6.0 s after the delivery "
                            "time 5 s")


def test_too_late_counts_when_the_best_placed_robot_is_free_and_says_it_is_busy():
    # "near" is busy until 3 s: it arrives at 14 s (9 s late); "mid2", free now, at 21 s: "near" is still best.
    robots = [r.with_(available_at=3.0) if r.id == "near" else r for r in FAR_FIRST]
    task = Task("late", (0.0, 0.0), (1.0, 0.0), 5.0)
    _, rej = rejections(build_problem(robots, [task], 0.0))
    r = rej["late"]
    assert r.robot == "near" and r.short_by == pytest.approx(9.0)
    assert "near, the best placed robot with the skills (it is busy until t = 3.0 s), would arrive 9.0 s" in r.reason
    # Busy long enough, it is no longer the best placed one.
    robots = [r.with_(available_at=20.0) if r.id == "near" else r for r in FAR_FIRST]
    r = rejections(build_problem(robots, [task], 0.0))[1]["late"]
    assert r.robot == "mid2" and r.short_by == pytest.approx(16.0) and "busy" not in r.reason


@pytest.mark.parametrize("available_at, busy", [(None, False), (0.0, False), (1e-6, False), (0.5, True)])
def test_too_late_says_busy_only_when_the_robot_is_busy_after_now(available_at, busy):
    robot = Robot("R", (-10.0, 0.0), 1.0, available_at=available_at)
    r = rejections(build_problem([robot, Robot("S", (-50.0, 0.0), 1.0)], [Task("t", (0.0, 0.0), (1.0, 0.0), 5.0)],
                                 0.0))[1]["t"]
    assert r.robot == "R" and ("busy" in r.reason) is busy, r.reason
    if busy:
        assert "(it is busy until t = 0.5 s)" in r.reason


def test_too_late_ignores_robots_that_cannot_reach_it():
    omap = corridor_map()
    heavy = frozenset({"heavy"})
    # H1 is closest as the crow flies but walled off from the far hall; H2 is in the far hall, too far to make it.
    robots = [Robot("H1", (5.0, 2.0), 0.7, 0.45, heavy), Robot("H2", (18.0, 8.0), 0.05, 0.45, heavy)]
    task = Task("t", (17.0, 2.0), (18.0, 2.0), 20.0, skills=heavy)
    pr = build_problem(robots, [task], 0.0, omap)
    assert np.isinf(pr.first_distance[0, 0]) and np.isfinite(pr.first_distance[1, 0])
    r = rejections(pr)[1]["t"]
    assert r.code is RejectCode.TOO_LATE and r.robot == "H2" and r.short_by > 0


def test_fleet_busy_reason_lists_the_robots_that_could_reach_it():
    # Six robots, seven tasks all due at 20 s: each robot can do any one, none two; one is left over.
    robots = [Robot(f"R{i}", (float(i), 0.0), 1.0) for i in range(6)] + [Robot("slow", (0.0, 0.0), 0.01)]
    tasks = [Task(f"T{k}", (3.0, float(k)), (3.0, float(k) + 0.5), 20.0) for k in range(7)]
    plan, rej = rejections(build_problem(robots, tasks, 0.0))
    assert plan.robots_used == 6 and len(rej) == 1
    (r,) = rej.values()
    assert r.code is RejectCode.FLEET_BUSY and r.short_by is None
    assert r.reason == ("only 6 robot(s) could reach it in time (R0, R1, R2, R3 ...) and each is needed for other "
                        "tasks at that time")
    assert r.robot in {f"R{i}" for i in range(6)}  # never the robot that cannot make it
    # Five: the first four and an ellipsis; exactly four: listed in full.
    plan, rej = rejections(build_problem(robots[1:], tasks[:6], 0.0))
    (r,) = rej.values()
    assert "(R1, R2, R3, R4 ...)" in r.reason and r.reason.startswith("only 5 robot(s)")
    plan, rej = rejections(build_problem(robots[2:], tasks[:5], 0.0))
    (r,) = rej.values()
    assert r.reason == ("only 4 robot(s) could reach it in time (R2, R3, R4, R5) and each is needed for other "
                        "tasks at that time")


def test_fleet_busy_names_the_best_placed_robot_that_could_do_it():
    # Three tasks all due at 10 s next to B; A (listed first) and B could each do any one alone, not two.
    robots = [Robot("A", (-5.0, 0.0), 1.0), Robot("B", (1.0, 0.0), 1.0)]
    tasks = [Task(f"T{k}", (1.0, float(k)), (1.0, float(k) + 0.5), 10.0) for k in range(3)]
    for method in ("lexicographic", "dream"):
        plan, rej = rejections(build_problem(robots, tasks, 0.0), method)
        assert plan.robots_used == 2 and len(rej) == 1, method
        (r,) = rej.values()
        assert r.code is RejectCode.FLEET_BUSY
        assert r.reason.startswith("only 2 robot(s) could reach it in time (")
        assert r.robot == "B", (method, r)


def test_infeasible_when_the_given_matrices_allow_no_robot():
    robots = [Robot("R1", (0, 0), 1.0), Robot("R2", (0, 0), 1.0)]
    tasks = [Task("T1", (0, 0), (0, 0), 100.0), Task("T2", (0, 0), (0, 0), 200.0)]
    first = np.array([[KAPPA, 3.0], [KAPPA, 4.0]])
    sub = [np.array([[np.inf, KAPPA], [np.inf, np.inf]])]
    plan, rej = rejections(Problem(robots, tasks, first, sub))
    assert plan.chains == {"R1": ["T2"]}
    assert rej["T1"].code is RejectCode.INFEASIBLE and rej["T1"].robot is None
    assert rej["T1"].reason == "every robot's entry in the given first-task cost matrix is infeasible (kappa)"


def test_fleet_busy_with_given_matrices_names_the_cheapest_entry():
    robots = [Robot("R1", (0, 0), 1.0), Robot("R2", (0, 0), 1.0)]
    tasks = [Task(f"T{k}", (0, 0), (0, 0), 100.0) for k in range(3)]
    first = np.array([[5.0, 5.0, 5.0], [1.0, 1.0, 1.0]])
    sub = [np.full((3, 3), np.inf)]  # no task can follow another
    plan, rej = rejections(Problem(robots, tasks, first, sub))
    assert plan.robots_used == 2 and len(rej) == 1
    (r,) = rej.values()
    assert r.code is RejectCode.FLEET_BUSY and r.robot == "R2"
