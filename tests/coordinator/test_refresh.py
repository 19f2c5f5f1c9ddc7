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

    def pending(self):
        return {key for key, _, _ in self.sent[-2:]}

    def poll(self):
        return self.results.pop(0) if self.results else None


H = register("H", (10.0, 8.0), speed=0.8, skills=("heavy",))


@pytest.fixture
def small(monkeypatch):
    """Rounds send problems of any size (the real threshold, REPLAN_FULL_BELOW, is 120 tasks)."""
    monkeypatch.setattr(rounds_mod, "REPLAN_FULL_BELOW", 0)


def _round(st, k, regs=(A, B, H)):
    st.submit(submit((1 + k % 15, 2), (3 + k % 15, 5), 30.0 + 15 * k, skills=("heavy",) if k % 3 == 0 else (),
                     tid=f"t{k}"), 0.0, 0.0, f"k{k}")
    rnd = st.begin_round(0.0, 0.0)
    answer_all(st, rnd, list(regs))
    res = finish(st, rnd)
    assert res.plan is not None
    return rnd, res


def test_a_repaired_round_goes_to_the_background_and_no_round_is_solved_from_scratch_in_it(small):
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


def test_a_better_background_plan_starts_a_round_planned_from_it_and_a_worse_one_does_not(monkeypatch, small):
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

    made = []

    def spy(problem, previous, *a, **kw):
        starts.append(previous)
        made.append(real(problem, previous, *a, **kw))
        return made[-1]
    monkeypatch.setattr(rounds_mod, "replan", spy)
    rnd = st.begin_round(0.0, 0.0)
    assert rnd is not None and rnd.triggers == {Trigger.REFRESH}
    answer_all(st, rnd, [A, B, H])
    res = finish(st, rnd)
    assert starts[-1] is better and len(starts) == 2  # the last plan and the background one, the better kept
    assert rounds_mod._score(res.plan) == min(rounds_mod._score(p) for p in made)
    assert len(bg.sent) == 2  # a round that only adopted a refresh is not sent again
    assert st.poll_refresh() is False and st.rounds._better is None


def test_a_failed_background_solve_changes_nothing(small):
    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    _round(st, 0)
    _round(st, 1)
    bg.results.append((bg.sent[0][0], None, "ValueError: boom", 1.0))
    assert not st.poll_refresh() and not st.triggers


@pytest.mark.parametrize("method", ["dream", "milp"])
def test_other_methods_have_no_repairs_to_check(method, small):
    st = make(None, A, B, H, method=method)
    bg = st.rounds.refresher = Standin()
    _round(st, 0)
    _round(st, 1)
    assert bg.sent == [] and st.status(0.0).last_plan.refresh == "none"


def test_below_the_replans_own_full_solve_threshold_nothing_is_sent():
    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    for k in range(3):
        _round(st, k)
    assert bg.sent == [] and st.status(0.0).last_plan.refresh == "background"


def test_a_refresh_that_lands_while_a_round_is_in_flight_is_used_by_that_round_not_by_another(small):
    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    _round(st, 0)
    rnd, res = _round(st, 1)
    key, problem, _ = bg.sent[-1]
    st.submit(submit((5, 2), (7, 5), 80.0, tid="t9"), 0.0, 0.0, "k9")
    rnd = st.begin_round(0.0, 0.0)  # in flight when the background plan lands
    better = dataclasses.replace(solve(problem, check=False), total_distance=res.plan.total_distance * 0.5)
    bg.results.append((key, better, "", 5.0))
    assert st.poll_refresh() and Trigger.REFRESH in st.triggers
    answer_all(st, rnd, [A, B, H])
    assert finish(st, rnd).plan is not None
    assert Trigger.REFRESH not in st.triggers and st.rounds._better is None  # no second round for it


def _landed_better():
    """Two rounds, then a background plan for the second that beats it (half its distance) taken by poll_refresh:
    (state, that round, its result, its problem, the background plan)."""
    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    _round(st, 0)
    rnd, res = _round(st, 1)
    key, problem, _ = bg.sent[-1]
    better = dataclasses.replace(solve(problem, check=False), total_distance=res.plan.total_distance * 0.5)
    bg.results.append((key, better, "", 5.0))
    assert st.poll_refresh()
    return st, rnd, res, problem, better


def test_a_background_plan_whose_round_is_discarded_as_stale_is_planned_from_by_the_next_round(monkeypatch, small):
    from shared.msgs_fleet import AgentReport

    st, rnd, res, problem, better = _landed_better()
    starts = []
    real = rounds_mod.replan

    def spy(problem, previous, *a, **kw):
        starts.append(previous)
        return real(problem, previous, *a, **kw)
    monkeypatch.setattr(rounds_mod, "replan", spy)
    rnd = st.begin_round(0.0, 0.0)
    assert rnd is not None and rnd.triggers == {Trigger.REFRESH}
    answer_all(st, rnd, [A, B, H])
    holder = next(rid for rid, chain in res.plan.chains.items() if "t1" in chain)
    other = next(rid for rid in ("A", "B") if rid != holder)
    st.on_report(AgentReport(other, "started", 0.1, (3.0, 2.0), "t1"), 0.1)  # t1 changes hands meanwhile
    assert finish(st, rnd, now=0.1).discarded
    assert better in starts and st.rounds._better is better  # kept for the next round, not lost
    starts.clear()
    rnd = st.begin_round(0.1, 0.1)
    assert rnd is not None and Trigger.STALE_PLAN in rnd.triggers
    answer_all(st, rnd, [A, B, H])
    res = finish(st, rnd, now=0.1)
    assert res.plan is not None and not res.discarded
    assert better in starts and st.rounds._better is None and st.rounds._adopting is None


def test_a_newer_background_plan_is_not_replaced_by_the_one_of_a_discarded_round(small):
    st, rnd, _, problem, old = _landed_better()
    st.rounds._solve(problem, rnd, None, warm=True)  # a round takes it ...
    newer = dataclasses.replace(old, total_distance=old.total_distance * 0.9)
    st.rounds._better = newer  # ... while a newer one lands
    st.rounds._keep_adopting()  # and that round is discarded
    assert st.rounds._better is newer and st.rounds._adopting is None


def test_after_a_cancellation_a_repair_the_fleet_probe_doubts_is_checked_with_a_full_solve_at_once(monkeypatch, small):
    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    probed, solved = [], []
    verdict = {"value": False}

    def probe(plan, problem):
        probed.append([t.id for t in problem.tasks])
        return verdict["value"]
    real_solve = rounds_mod.solve

    def spy_solve(problem, *a, **kw):
        solved.append(1)
        return real_solve(problem, *a, **kw)
    monkeypatch.setattr(rounds_mod, "saves_robot", probe)
    monkeypatch.setattr(rounds_mod, "solve", spy_solve)
    for k in range(4):
        _round(st, k)
    assert probed == []  # arrivals only: no task left a plan
    sent = len(bg.sent)

    def cancel_one_and_plan(tid):
        assert st.cancel(tid, 0.0).ok
        rnd = st.begin_round(0.0, 0.0)
        answer_all(st, rnd, [A, B, H])
        return finish(st, rnd)
    solved.clear()
    res = cancel_one_and_plan("t1")
    assert len(probed) == 1 and "t1" not in probed[0] and solved == []  # probed, it saw no robot to save
    assert res.plan is not None and len(bg.sent) == sent + 1  # a repair: to the background solver as usual
    verdict["value"] = True
    res = cancel_one_and_plan("t2")
    assert len(probed) == 2 and solved == [1]  # the full solve at once, the better plan kept
    assert res.plan is not None


def test_a_round_whose_plan_failed_verification_is_not_sent(monkeypatch, small):
    from shared.verify import Verdict

    st = make(None, A, B, H)
    bg = st.rounds.refresher = Standin()
    _round(st, 0)
    real = rounds_mod.verify
    calls = []

    def once_bad(plan, problem):
        calls.append(1)
        return Verdict(["made to fail"]) if len(calls) == 1 else real(plan, problem)
    monkeypatch.setattr(rounds_mod, "verify", once_bad)
    _round(st, 1)  # its repair "fails": recomputed from local rows, solved from scratch
    assert calls and bg.sent == []


PARENT = """
import sys
from coordinator.refresh import BackgroundSolver
from tests.coordinator.test_refresh import _problem
solver = BackgroundSolver()
solver.submit(1, _problem(700, 0), "lexicographic")
print(solver.proc.pid, flush=True)
sys.stdin.read()  # until killed
"""


def _cpu_s(pid: int) -> float:
    import os

    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def test_the_child_dies_with_its_parent_even_in_the_middle_of_a_solve():
    import os
    import signal
    import subprocess
    import sys

    from tests.integration.test_refresh import _gone

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, cwd=root)
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 60
        while _cpu_s(child) < 1.0:  # the child's imports, then the problem: well into the solve
            assert time.monotonic() < deadline, "the child never got busy"
            time.sleep(0.05)
        parent.send_signal(signal.SIGKILL)
        parent.wait(5)
        deadline = time.monotonic() + 1.0  # the solve of 700 tasks takes several seconds more
        while not _gone(child):
            assert time.monotonic() < deadline, "the child went on solving after its parent was killed"
            time.sleep(0.02)
    finally:
        parent.kill()
        parent.wait(5)
