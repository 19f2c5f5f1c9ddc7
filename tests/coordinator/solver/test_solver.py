import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import maximum_bipartite_matching

from coordinator.solver import coverage_bound, literal_orphans, solve, solve_class
from coordinator.solver.classsolve import _Classes
from coordinator.solver.heterogeneous import _eligible
from coordinator.solver.lagrangians import DISTANCE_PRED, DISTANCE_ROBOTS, _CoverMatchings
from deploy.plan_cmd import main
from shared.costs import KAPPA, build_problem
from shared.generate import heterogeneous, random_tasks
from shared.instance import load_instance
from shared.maps import default_map_path
from shared.model import Mode, Robot, Task
from shared.plan import RejectCode
from shared.verify import verify
from tests.props import examples

EXAMPLES = Path(__file__).resolve().parents[3] / "deploy" / "examples"
SETTINGS = settings(max_examples=examples(25), deadline=None, suppress_health_check=[HealthCheck.too_slow])


def test_paper_hardware_experiment_chains():
    """Seed paper §4.2: R1 does {T1, T3, T5}, R2 does {T2, T4}."""
    problem = load_instance(EXAMPLES / "paper-hardware.json").problem()
    for method in ("lexicographic", "dream", "milp"):
        plan = solve(problem, method)
        assert plan.chains == {"R1": ["T1", "T3", "T5"], "R2": ["T2", "T4"]}, method
        assert not plan.rejected


def test_paper_simulation_study_needs_at_most_four_robots():
    problem = load_instance(EXAMPLES / "paper-gazebo.json").problem()
    plan = solve(problem)
    assert not plan.rejected and plan.robots_used <= 4
    assert sorted(t for c in plan.chains.values() for t in c) == [f"T{i}" for i in range(7)]


def tasks_strategy(max_tasks=14):
    point = st.tuples(st.floats(0, 20), st.floats(0, 20))
    task = st.tuples(point, point, st.floats(5, 120), st.floats(0, 3), st.floats(0, 3))
    return st.lists(task, min_size=1, max_size=max_tasks)


def make_tasks(raw):
    return [Task(f"T{j}", p, d, round(t, 3), round(lt, 3), round(u, 3)) for j, (p, d, t, lt, u) in enumerate(raw)]


def min_path_cover(problem, served):
    """Independent: |served| - maximum matching over feasible subsequent edges among served tasks."""
    idx = np.array(sorted(served))
    sub = problem.subsequent[0][np.ix_(idx, idx)]
    ok = np.isfinite(sub) & (sub < problem.kappa)
    np.fill_diagonal(ok, False)
    match = maximum_bipartite_matching(sp.csr_matrix(ok.astype(np.int8)), perm_type="column")
    return len(idx) - int((match >= 0).sum())


@SETTINGS
@given(tasks_strategy(), st.floats(0.5, 2.0))
def test_one_class_uses_the_minimum_path_cover_and_the_milp_distance(raw, speed):
    tasks = make_tasks(raw)
    # As many identical robots as tasks, all at one depot: the fleet is never the limit.
    robots = [Robot(f"R{i}", (10.0, 10.0), speed) for i in range(len(tasks))]
    problem = build_problem(robots, tasks, 0.0)
    plan = solve(problem)
    assert verify(plan, problem).ok
    served = [j for j, t in enumerate(tasks) if t.id not in {r.task for r in plan.rejected}]
    for rej in plan.rejected:  # alone infeasible: nobody can reach it in time
        assert rej.code is RejectCode.TOO_LATE and rej.short_by is not None and rej.short_by > 0
    if served:
        assert plan.robots_used == min_path_cover(problem, served)
    exact = solve(problem, "milp")
    assert exact.robots_used == plan.robots_used
    assert plan.total_distance == pytest.approx(exact.total_distance, rel=1e-6, abs=1e-6)


@SETTINGS
@given(st.integers(0, 10_000), st.integers(8, 30), st.integers(3, 14))
@example(679, 29, 14)  # the largest distance gap measured (3.55 %)
@example(6459, 27, 13)  # 3.09 %
def test_heterogeneous_plans_never_orphan_and_stay_near_the_milp(seed, n_tasks, n_robots):
    robots, tasks = heterogeneous(n_tasks, n_robots, seed, rate=0.3)
    problem = build_problem(robots, tasks, 0.0)
    plan = solve(problem)  # solve() verifies; check again explicitly
    verdict = verify(plan, problem)
    assert verdict.ok, verdict.errors
    planned = [t for c in plan.chains.values() for t in c]
    assert len(planned) + len(plan.rejected) == len(tasks)
    by_id = {t.id: t for t in tasks}
    skills = {r.id: r.skills for r in robots}
    for rid, chain in plan.chains.items():  # class-consistent: the robot itself can do each task
        assert all(by_id[t].skills <= skills[rid] for t in chain)
    assert solve(problem).chains == plan.chains  # deterministic
    exact = solve(problem, "milp")
    assert len(plan.rejected) >= len(exact.rejected)  # the MILP is the optimum: a broken one shows here
    # Whatever the counts: a task the MILP serves and we reject can only be fleet_busy (nobody claims it is
    # infeasible alone), and every other rejection of ours is the MILP's too, with the same code.
    ours, theirs = {r.task: r.code for r in plan.rejected}, {r.task: r.code for r in exact.rejected}
    assert all(c is RejectCode.FLEET_BUSY for t, c in ours.items() if t not in theirs), (ours, theirs)
    assert all(theirs.get(t) is c for t, c in ours.items() if c is not RejectCode.FLEET_BUSY), (ours, theirs)
    # Bounds from the measured distribution: 150 draws of this test's distribution
    # (`python -c "from tests.bench.bench_properties import gap_sample; gap_sample(150, 11)"`, i.e.
    # random.Random(11) over the same ranges): saturated fleets (robots < tasks / 4, 29 draws) 27 with no
    # extra rejection and 2 with one; otherwise (121 draws) none; no extra robot at equal rejections in 148;
    # at the same fleet (56 draws) distance gap median 0 %, p90 0 %, max 3.55 % (seed 679, 29 tasks, 14
    # robots; 3.09 % at seed 6459, 27, 13: both pinned as examples). An earlier sample of 300 draws saw
    # one extra robot once. `make bench` (tests/bench/bench_properties.py) keeps sampling it.
    assert len(ours) <= len(theirs) + (1 if n_robots < n_tasks / 4 else 0)
    if len(ours) == len(theirs):
        assert exact.robots_used <= plan.robots_used <= exact.robots_used + 1
    if not plan.rejected and not exact.rejected and plan.robots_used == exact.robots_used:
        assert exact.total_distance - 1e-6 <= plan.total_distance <= exact.total_distance * 1.05 + 1e-6


def test_the_papers_literal_rows_orphan_tasks_and_ours_do_not():
    orphaned = []
    for seed in range(5):
        robots, tasks = heterogeneous(40, 12, seed, rate=0.3)
        problem = build_problem(robots, tasks, 0.0)
        orphaned.append(literal_orphans(problem))
        assert verify(solve(problem), problem).ok
    assert min(orphaned) > 0  # the flaw is real on every one of these instances


def test_rejection_reasons_are_specific():
    robots = [Robot("R1", (0.0, 0.0), 1.0, skills=frozenset({"cold"}))]
    tasks = [
        Task("heavy", (1, 0), (2, 0), 100, skills=frozenset({"heavy"})),
        Task("far", (50, 0), (60, 0), 20),
        Task("ok", (1, 0), (2, 0), 50),
        Task("clash", (1, 0), (3, 0), 50.5),
    ]
    plan = solve(build_problem(robots, tasks, 0.0))
    by = {r.task: r for r in plan.rejected}
    assert by["heavy"].code is RejectCode.MISSING_SKILL and "heavy" in by["heavy"].reason
    assert by["far"].code is RejectCode.TOO_LATE and by["far"].robot == "R1"
    assert by["far"].short_by == pytest.approx(60 - 20)
    assert "40.0 s" in by["far"].reason
    assert {"ok", "clash"} & set(by) and by[({"ok", "clash"} & set(by)).pop()].code is RejectCode.FLEET_BUSY
    assert plan.chains["R1"] in (["ok"], ["clash"])


def test_dream_wakes_the_nearest_rest_robot_and_lexicographic_prefers_fewer():
    robots = [Robot("A", (0, 0), 1.0), Robot("near", (30, 0), 1.0, mode=Mode.REST),
              Robot("far", (0, 30), 1.0, mode=Mode.REST)]
    tasks = [Task("T1", (1, 0), (2, 0), 10), Task("T2", (31, 0), (32, 0), 10)]
    problem = build_problem(robots, tasks, 0.0)
    for method in ("dream", "lexicographic"):
        plan = solve(problem, method)
        assert plan.chains == {"A": ["T1"], "near": ["T2"]}, method
        assert plan.activated == ["near"] and plan.rest == ["far"]
    # Both tasks reachable by one robot in sequence: lexicographic uses one, dream keeps two active.
    robots = [Robot("A", (0, 0), 1.0), Robot("B", (5, 0), 1.0)]
    tasks = [Task("T1", (1, 0), (2, 0), 10), Task("T2", (6, 0), (7, 0), 30)]
    problem = build_problem(robots, tasks, 0.0)
    assert solve(problem).robots_used == 1
    assert solve(problem, "dream").robots_used == 2


def test_failed_robots_are_never_planned():
    robots = [Robot("A", (0, 0), 1.0, mode=Mode.FAILED), Robot("B", (20, 0), 1.0)]
    plan = solve(build_problem(robots, [Task("T1", (1, 0), (2, 0), 60)], 0.0))
    assert plan.chains == {"B": ["T1"]}


def test_rejected_task_never_carries_a_successor():
    # One robot, T1 infeasible for it in time but T1's row would be the cheapest way to reach T2.
    first = np.array([[KAPPA, 5.0]])
    sub = np.array([[np.inf, 1.0], [np.inf, np.inf]])
    pred, dist = solve_class(first, sub, KAPPA, np.ones(1))
    assert pred.tolist() == [-1, 0] and dist == pytest.approx(5.0)


def test_sparse_candidates_match_the_exact_solve_on_one_class():
    rng = np.random.default_rng(3)
    robots = [Robot(f"R{i}", (float(x), float(y)), 1.0) for i, (x, y) in enumerate(rng.uniform(0, 40, (40, 2)))]
    tasks = random_tasks(600, rng, rate=0.5)
    problem = build_problem(robots, tasks, 0.0)
    due = np.array([t.delivery_time for t in tasks])
    exact = solve_class(problem.first, problem.subsequent[0], KAPPA, np.ones(40))
    pruned = solve_class(problem.first, problem.subsequent[0], KAPPA, np.ones(40), candidates=24, order=due)
    used = lambda pred: int(((pred >= 0) & (pred < 40)).sum())
    assert (exact[0] < 0).sum() == (pruned[0] < 0).sum() == 0
    assert used(pruned[0]) == used(exact[0])
    assert exact[1] <= pruned[1] <= exact[1] * 1.005


def test_large_instances_go_sparse_and_stay_verified():
    rng = np.random.default_rng(5)
    robots = [Robot(f"R{i}", (float(x), float(y)), 1.0) for i, (x, y) in enumerate(rng.uniform(0, 40, (40, 2)))]
    tasks = random_tasks(2000, rng, rate=0.5)
    problem = build_problem(robots, tasks, 0.0)
    assert sp.issparse(problem.subsequent[0])
    plan = solve(problem)  # rolling horizon above 1500 tasks; verified inside solve()
    assert not plan.rejected and plan.robots_used <= 40


def test_plan_cli_json_and_errors(tmp_path, capsys):
    assert main([str(EXAMPLES / "paper-hardware.json"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["chains"] == {"R1": ["T1", "T3", "T5"], "R2": ["T2", "T4"]}
    for key in ("activated", "rest", "rejected", "robots_used", "total_distance", "solves", "solve_ms"):
        assert key in out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"robots": [{"id": "R1", "pose": [0, 0], "speed": -1}], "tasks": []}))
    assert main([str(bad)]) == 2
    err = capsys.readouterr().err
    assert "speed must be > 0" in err and "Traceback" not in err
    (tmp_path / "broken.toml").write_text("robots = [")
    assert main([str(tmp_path / "broken.toml")]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.json")]) == 2


def test_plan_on_a_map_instance(tmp_path, capsys):
    inst: dict[str, Any] = {
        "map": str(default_map_path()),
        "robots": [{"id": "R1", "pose": [1.2, 3.0], "speed": 1.0, "radius": 0.3}],
        "tasks": [{"id": "T1", "pickup": [10.0, 6.5], "delivery": [15.0, 1.2], "delivery_time": 60}],
    }
    f = tmp_path / "i.json"
    f.write_text(json.dumps(inst))
    assert main([str(f), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["chains"] == {"R1": ["T1"]}
    straight = ((10 - 1.2) ** 2 + (6.5 - 3) ** 2) ** 0.5 + ((15 - 10) ** 2 + (6.5 - 1.2) ** 2) ** 0.5
    assert out["total_distance"] > straight  # around the shelves, not through them
    inst["tasks"][0]["pickup"] = [10.0, 5.5]  # inside a shelf row
    f.write_text(json.dumps(inst))
    assert main([str(f)]) == 2
    assert "inside an obstacle" in capsys.readouterr().err


@SETTINGS
@given(tasks_strategy(max_tasks=20), st.floats(0.5, 2.0))
def test_class_cover_is_the_minimum_path_cover(raw, speed):
    tasks = make_tasks(raw)
    robots = [Robot(f"R{i}", (10.0, 10.0), speed) for i in range(len(tasks))]
    problem = build_problem(robots, tasks, 0.0)
    K = _Classes(problem, np.ones(len(robots), dtype=bool), np.ones(len(robots)), None)
    for picked in (range(len(tasks)), range(0, len(tasks), 2)):
        served = list(picked)
        assert K.cover(0, frozenset(served)) == min_path_cover(problem, served)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_coverage_bound_is_below_the_milp_optimum(seed):
    robots, tasks = heterogeneous(24, 16, seed, rate=0.3)
    problem = build_problem(robots, tasks, 0.0)
    exact = solve(problem, "milp")
    # no task rejected for want of robots (ones nobody can reach in time are outside both)
    assert all(r.code is not RejectCode.FLEET_BUSY for r in exact.rejected) and not problem.is_rest().any()
    lb, unit = coverage_bound(problem)
    assert lb <= exact.robots_used * unit + exact.total_distance + 1e-6 * unit
    assert int(np.floor(lb / unit + 1e-9)) <= exact.robots_used
    assert lb > (exact.robots_used - 2) * unit  # not vacuous: within two robots of the optimum


@pytest.mark.parametrize("seed", [0, 1])
def test_cover_matchings_are_each_class_optimum(seed):
    """_CoverMatchings (the distance Lagrangian's sparse per-class matchings) against a dense LSA of the
    same costs, written out independently: robots cost first + mu * weight, leaving a task out costs
    its price, a task only this class can do may not be left out. Small enough that nothing is pruned."""
    robots, tasks = heterogeneous(DISTANCE_PRED, DISTANCE_ROBOTS * 3, seed, rate=0.3)
    problem = build_problem(robots, tasks, 0.0)
    ok = np.ones(len(robots), dtype=bool)
    weights = np.where(np.arange(len(robots)) % 4 == 0, 1.5, 1.0)
    elig = _eligible(problem, ok)
    T = np.nonzero(elig.any(axis=0))[0]
    cls = problem.robot_class_index()
    rng = np.random.default_rng(seed)
    lam = rng.uniform(-5.0, 40.0, len(T))
    leave = elig[:, T].sum(axis=0) > 1
    mu = 17.0
    z, value, used = _CoverMatchings(problem, ok, weights, elig, T, cls).solve(lam, mu, leave)
    want, want_used = 0.0, 0
    for c in range(len(problem.classes)):
        cols = np.nonzero(elig[c, T])[0]
        rows = np.nonzero(cls == c)[0]
        n, R = len(cols), len(rows)
        if not n:
            continue
        C = np.full((R + n, n), np.inf)
        for a, i in enumerate(rows):
            for b, j in enumerate(T[cols]):
                if problem.first[i, j] < problem.kappa:
                    C[a, b] = problem.first[i, j] + mu * weights[i]
        for a, k in enumerate(T[cols]):
            for b, j in enumerate(T[cols]):
                v = problem.subsequent[c][k, j]
                if a != b and np.isfinite(v) and v < problem.kappa:
                    C[R + a, b] = v
        for b in range(n):
            C[R + b, b] = lam[cols[b]] if leave[cols[b]] else 1e12
        r, cc = linear_sum_assignment(C)
        want += C[r, cc].sum()
        want_used += int((r < R).sum())
    assert value == pytest.approx(want, rel=1e-9)
    assert used == want_used
    assert (z.sum(axis=0) >= 1)[~leave].all()  # a task no other class can do is always covered


def test_heterogeneous_100_tasks_within_one_percent_of_the_milp():
    """The distance Lagrangian's labels: at 100 tasks the label search alone stopped 1.31 % above the
    MILP on this instance (tests/bench/README.md before it); the target is 1 %."""
    robots, tasks = heterogeneous(100, 33, 0, rate=0.25)
    problem = build_problem(robots, tasks, 0.0)
    plan, exact = solve(problem), solve(problem, "milp")
    assert (plan.robots_used, len(plan.rejected)) == (exact.robots_used, len(exact.rejected))
    assert exact.total_distance - 1e-6 <= plan.total_distance <= exact.total_distance * 1.01


@pytest.mark.parametrize("seed", [0, 1])
def test_heterogeneous_plans_on_sparse_candidate_matrices(seed):
    """Above DENSE_LIMIT_CLASSES tasks the subsequent matrices are sparse candidates; the label search's
    move pricing reads them too (it crashed on them, and read absent entries as free arcs). Forced
    sparse here so the path runs on a small instance."""
    robots, tasks = heterogeneous(60, 20, seed, rate=0.3)
    dense = build_problem(robots, tasks, 0.0)
    sparse = build_problem(robots, tasks, 0.0, sparse=True)
    assert sp.issparse(sparse.subsequent[0])
    plan, ref = solve(sparse), solve(dense)  # both verified by solve()
    assert len(plan.rejected) == len(ref.rejected)
    assert plan.robots_used <= ref.robots_used + 1
    assert plan.total_distance <= ref.total_distance * 1.05 or plan.robots_used < ref.robots_used


def test_the_distance_lagrangian_goes_on_while_it_has_found_nothing_better(monkeypatch):
    """On this instance its default steps (33 at 240 tasks) find no labels better than the incumbent, and the
    full solve stops 5 % above what more steps reach (found by search over the bench's instance family: 3 of
    24 instances of 240 and 300 tasks change, each for the better). Steps that go on (DISTANCE_EXTEND) reach it."""
    import coordinator.solver.lagrangians as lagrangians

    problem = build_problem(*heterogeneous(240, 80, 4, rate=0.25), 0.0)
    monkeypatch.setattr(lagrangians, "DISTANCE_EXTEND", 1)
    stopped = solve(problem)
    monkeypatch.setattr(lagrangians, "DISTANCE_EXTEND", 3)
    extended = solve(problem)  # verified (check=True)
    assert (len(extended.rejected), extended.robots_used) == (len(stopped.rejected), stopped.robots_used)
    assert extended.total_distance < 0.97 * stopped.total_distance
