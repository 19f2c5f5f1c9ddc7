"""The background full solve: the child process (coordinator/refresh.py) for real, and the rounds' use of it
(coordinator/rounds.py) driven directly with a stand-in solver, so that what is sent and adopted is exact."""

from __future__ import annotations

import dataclasses
import time

import pytest

from coordinator import rounds as rounds_mod
from coordinator.records import Trigger
from coordinator.refresh import BackgroundSolver
from coordinator.rounds import FULL_REFRESH_EVERY, adopts
from coordinator.solver import solve
from shared.costs import build_problem
from shared.generate import heterogeneous
from tests.coordinator.helpers import register, submit
from tests.coordinator.test_rounds import A, B, answer_all, finish, make


def _problem(m: int, seed: int):
    robots, tasks = heterogeneous(m, max(6, m // 3), seed, rate=0.25)
    return build_problem(robots, tasks, 0.0)


def _wait(solver: BackgroundSolver, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = solver.poll()
        if got is not None:
            return got
        if not solver.alive:
            return None
        time.sleep(0.01)
    raise AssertionError(f"no result from the background solver within {timeout} s")


# --- the child process --------------------------------------------------------------------------------

def test_the_child_solves_from_scratch_what_solve_gives_here_and_only_the_newest_waiting_problem():
    solver = BackgroundSolver()
    try:
        problems = {k: _problem(40, k) for k in (1, 2, 3)}
        for k in (1, 2, 3):  # 1 goes at once; 2 waits and is replaced by 3
            solver.submit(k, problems[k], "lexicographic")
        assert solver.dropped == 1
        got = [_wait(solver), _wait(solver)]
        assert [g[0] for g in got] == [1, 3]
        for key, plan, err, cpu_ms in got:
            here = solve(problems[key], check=False)
            assert err == "" and cpu_ms > 0
            assert (plan.chains, plan.rejected, plan.total_distance) == (here.chains, here.rejected,
                                                                         here.total_distance)
        assert solver.poll() is None and solver.busy is None
    finally:
        solver.close()
    assert solver.proc.returncode == 0  # it ended because its stdin closed


def test_a_failed_solve_is_an_error_reply_and_a_dead_child_ends_the_background_mode():
    solver = BackgroundSolver()
    try:
        solver.submit(7, _problem(20, 0), "no-such-method")
        key, plan, err, _ = _wait(solver)
        assert key == 7 and plan is None and "no-such-method" in err and solver.alive
        solver.proc.kill()
        solver.proc.wait(5)
        assert _wait(solver) is None and not solver.alive
        solver.submit(8, _problem(20, 0), "lexicographic")  # ignored: nothing to send it to
        assert solver.busy is None and solver.sent == 1
    finally:
        solver.close()


def test_adopts_fewer_robots_at_once_and_the_same_fleet_only_if_shorter_by_the_margin():
    assert adopts((0, 3, 0, 500.0), (0, 4, 0, 100.0))
    assert not adopts((1, 3, 0, 100.0), (0, 4, 0, 900.0))  # a rejection outweighs a robot
    assert adopts((0, 4, 0, 100.0 * (1 - 2 * rounds_mod.REFRESH_MIN_GAIN)), (0, 4, 0, 100.0))
    assert not adopts((0, 4, 0, 100.0 * (1 - rounds_mod.REFRESH_MIN_GAIN / 2)), (0, 4, 0, 100.0))


# --- the rounds with a stand-in solver --------------------------------------------------------------------

class Standin:
    """What Rounds needs of a BackgroundSolver: what was sent, and results handed back by the test."""

    def __init__(self) -> None:
        self.alive = True
        self.sent: list[tuple[int, object, str]] = []
        self.results: list[tuple[int, object, str, float]] = []

    def submit(self, key, problem, method) -> None:
        self.sent.append((key, problem, method))

    def poll(self):
        return self.results.pop(0) if self.results else None


H = register("H", (10.0, 8.0), speed=0.8, skills=("heavy",))


def _round(st, k, regs=(A, B, H)):
    st.submit(submit((1 + k % 15, 2), (3 + k % 15, 5), 30.0 + 15 * k, skills=("heavy",) if k % 3 == 0 else (),
                     tid=f"t{k}"), 0.0, 0.0, f"k{k}")
    rnd = st.begin_round(0.0, 0.0)
    answer_all(st, rnd, list(regs))
    res = finish(st, rnd)
    assert res.plan is not None
    return rnd, res


def test_a_repaired_round_goes_to_the_background_and_no_round_is_solved_from_scratch_in_it():
    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    how = []
    for k in range(FULL_REFRESH_EVERY + 1):
        rnd, res = _round(st, k)
        how.append("repaired" in " ".join(res.plan.notes))
    assert how == [False] + [True] * FULL_REFRESH_EVERY  # inline, the 10th would be a full solve: see test_rounds
    assert [key for key, _, _ in bg.sent] == list(range(2, FULL_REFRESH_EVERY + 2))  # each repaired round's id
    key, problem, method = bg.sent[-1]
    assert method == "lexicographic" and [t.id for t in problem.tasks] == [t.id for t in rnd.tasks]
    assert st.status(0.0).last_plan.refresh == "background"
    bg.alive = False  # a dead background solver: the rounds go back to the inline refresh
    assert st.status(0.0).last_plan.refresh == "inline"


def test_a_better_background_plan_starts_a_round_planned_from_it_and_a_worse_one_does_not(monkeypatch):
    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    _round(st, 0)
    rnd, res = _round(st, 1)
    ((key, problem, _),) = bg.sent
    full = solve(problem, check=False)
    worse = dataclasses.replace(full, total_distance=res.plan.total_distance * 2)
    bg.results.append((key, worse, "", 5.0))
    assert not st.poll_refresh() and not st.triggers and st.rounds.refreshes == 1
    rnd, res = _round(st, 2)  # each round's problem comes back once: the next round's
    key, problem, _ = bg.sent[-1]
    better = dataclasses.replace(solve(problem, check=False), total_distance=res.plan.total_distance * 0.5)
    bg.results.append((key, better, "", 5.0))
    assert st.poll_refresh() and st.triggers == {Trigger.REFRESH}
    assert (st.rounds.refreshes, st.rounds.refreshes_adopted) == (2, 1)
    starts = []
    real = rounds_mod.replan

    def spy(problem, previous, *a, **kw):
        starts.append(previous)
        return real(problem, previous, *a, **kw)
    monkeypatch.setattr(rounds_mod, "replan", spy)
    rnd = st.begin_round(0.0, 0.0)
    assert rnd is not None and rnd.triggers == {Trigger.REFRESH}
    answer_all(st, rnd, [A, B, H])
    assert finish(st, rnd).plan is not None
    assert starts[-1] is better and len(starts) == 2  # the last plan and the background one, the better kept
    assert len(bg.sent) == 2  # a round that only adopted a refresh is not sent again
    assert st.poll_refresh() is False and st.rounds._better is None


def test_a_failed_background_solve_changes_nothing():
    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    _round(st, 0)
    _round(st, 1)
    bg.results.append((bg.sent[0][0], None, "ValueError: boom", 1.0))
    assert not st.poll_refresh() and not st.triggers


@pytest.mark.parametrize("method", ["dream", "milp"])
def test_other_methods_refresh_inline(method):
    st = make(None, A, B, H, method=method)
    bg = st.rounds.refresher = Standin()
    _round(st, 0)
    _round(st, 1)
    assert bg.sent == [] and st.status(0.0).last_plan.refresh == "inline"
