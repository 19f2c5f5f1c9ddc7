"""The ledger under SIGKILL, a failed save, and a change of robot.

The crash test starts a writer child (tests/coordinator/ledger_writer.py, with subprocess through
deploy.process.Child, never fork) that acknowledges each record only after `save` returned, kills it with
SIGKILL at random points many times, and after each kill opens the ledger and checks it.
"""

from __future__ import annotations

import random
import signal
import sqlite3
import sys
import time

import pytest

from coordinator.ledger import Ledger
from coordinator.records import TaskRec, TaskState
from deploy.process import Child
from shared.model import Task
from tests.coordinator.ledger_writer import STEPS

KILLS = 30
SEED = 1515  # the kill points (after how many ACK lines); fixed so that a failure can be replayed


def check_consistent(path, acked: dict[str, int]) -> dict[str, TaskRec]:
    """The ledger opens, its records and history agree, and every acknowledged change is there."""
    raw = sqlite3.connect(path)
    try:
        assert raw.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        ids = {r[0] for r in raw.execute("SELECT id FROM tasks")}
        orphans = raw.execute("SELECT DISTINCT id FROM history WHERE id NOT IN (SELECT id FROM tasks)").fetchall()
        assert orphans == [], f"history rows without a task: {orphans}"
        states = {s.value for s in TaskState}
        for (s,) in raw.execute("SELECT state FROM history"):
            assert s in states
    finally:
        raw.close()
    led = Ledger(path)
    try:
        recs = {r.task.id: r for r in led.load_tasks()}  # every state parses (TaskState(...))
        assert set(recs) == ids
        for tid, rec in recs.items():
            hist = led.history(tid)
            assert hist, f"{tid} has no history"
            assert hist[-1][:2] == (rec.state.value, rec.robot), (tid, hist, rec)  # written in one transaction
            step = STEPS.index((rec.state, rec.robot))
            assert [STEPS.index((TaskState(s), r)) for s, r, _ in hist] == list(range(step + 1)), (tid, hist)
        missing = sorted(set(acked) - set(recs))
        assert not missing, f"acknowledged but lost: {missing[:10]}"
        for tid, step in acked.items():  # at least the acknowledged step (a later unacknowledged one may be in)
            assert STEPS.index((recs[tid].state, recs[tid].robot)) >= step, (tid, step, recs[tid])
    finally:
        led.close()
    return recs


@pytest.mark.timeout(300)
def test_sigkill_at_random_points_loses_nothing_acknowledged(tmp_path):
    path = str(tmp_path / "ledger.sqlite")
    rng = random.Random(SEED)
    acked: dict[str, int] = {}
    first = 0
    kills_mid_write = 0
    deadline = time.monotonic() + 240
    for kill in range(KILLS):
        assert time.monotonic() < deadline, f"only {kill} kills in the time bound"
        child = Child(f"writer{kill}", [sys.executable, "-m", "tests.coordinator.ledger_writer", path, str(first),
                                         str(SEED + kill)])
        try:
            want = rng.randint(1, 40)
            for _ in range(want):
                line = child.wait_for(lambda ln: ln.startswith("ACK "), timeout=30.0)
                _, tid, step = line.split()
                acked[tid] = max(acked.get(tid, 0), int(step))
            child.proc.send_signal(signal.SIGKILL)
            rc = child.proc.wait(timeout=10)
        finally:
            if child.proc.poll() is None:
                child.proc.kill()
                child.proc.wait(timeout=10)
        assert rc == -signal.SIGKILL, (rc, child.lines[-5:])
        kills_mid_write += any(tmp_path.glob("ledger.sqlite-journal"))
        recs = check_consistent(path, acked)
        first = max(int(t[1:]) for t in recs) + 1  # the next writer starts after everything written
    # The point of the test: some kills did land inside a transaction (a hot journal was left behind).
    # Measured over 3 runs (`pytest -s -k sigkill tests/coordinator/test_ledger_crash.py`): 9, 16 and 9 of
    # the 30 kills left a journal; at least one is required.
    print(f"kills that left a hot journal: {kills_mid_write} of {KILLS}")
    assert kills_mid_write >= 1


def rec(tid, state, robot=None, planned=None):
    return TaskRec(Task(tid, (0.0, 0.0), (1.0, 1.0), 50.0), state, robot, planned or {}, accepted_at=1.0)


def test_a_failed_save_rolls_back_the_whole_batch(tmp_path):
    led = Ledger(tmp_path / "l.sqlite")
    led.save([rec("kept", TaskState.ACCEPTED)])
    bad = rec("bad", TaskState.PLANNED, "A", planned={"deliver": object()})  # not JSON: fails mid-batch
    with pytest.raises(TypeError):
        led.save([rec("kept", TaskState.PLANNED, "A"), rec("new", TaskState.ACCEPTED), bad])
    assert [(r.task.id, r.state) for r in led.load_tasks()] == [("kept", TaskState.ACCEPTED)]
    assert led.history("kept") == [("accepted", None, "")] and led.history("new") == []
    other = Ledger(tmp_path / "l.sqlite")  # another connection is not blocked by a dangling transaction
    assert [r.task.id for r in other.load_tasks()] == ["kept"]
    other.save([rec("other", TaskState.ACCEPTED)])
    led.save([rec("after", TaskState.ACCEPTED)])  # and the failed connection can write again
    assert sorted(r.task.id for r in Ledger(tmp_path / "l.sqlite").load_tasks()) == ["after", "kept", "other"]


def test_history_records_a_change_of_robot_and_only_changes():
    led = Ledger(":memory:")
    led.save([rec("t", TaskState.PLANNED, "A")])
    led.save([rec("t", TaskState.PLANNED, "A", {"deliver": 50.0})])  # same state and robot: no new row
    led.save([rec("t", TaskState.PLANNED, "B")])  # same state, another robot
    led.save([rec("t", TaskState.PLANNED, None)])
    led.save([rec("t", TaskState.STARTED, None)])
    assert led.history("t") == [("planned", "A", ""), ("planned", "B", ""), ("planned", None, ""),
                                ("started", None, "")]
    assert led.load_tasks()[0].planned == {}


def test_every_field_survives_a_reopen_and_the_ledger_works_across_threads(tmp_path):
    import threading

    path = tmp_path / "a" / "b" / "ledger.sqlite"  # its folders are made
    led = Ledger(path)
    r = TaskRec(Task("x", (1.0, 2.0), (3.0, 4.0), 60.0, 1.0, 2.0), TaskState.FAILED, "R", {"deliver": 60.0},
                61.5, "gone", "robot_lost", 7.25, 3)
    done = []
    th = threading.Thread(target=lambda: (led.save([r]), done.append(True)))  # the service saves off its loop
    th.start()
    th.join(timeout=30)
    assert done == [True]
    led.set_meta("k", 1)
    led.set_meta("k", 2)
    led.close()
    again = Ledger(path)
    (back,) = again.load_tasks()
    assert (back.task, back.state, back.robot, back.planned, back.actual, back.reason, back.code, back.accepted_at,
            back.plan_id) == (r.task, r.state, "R", {"deliver": 60.0}, 61.5, "gone", "robot_lost", 7.25, 3)
    assert again.history("x") == [("failed", "R", "gone")] and again.get_meta("k") == "2"


def test_records_load_in_acceptance_order():
    led = Ledger(":memory:")
    led.save([TaskRec(Task(t, (0, 0), (1, 1), 50.0), TaskState.ACCEPTED, accepted_at=a)
              for t, a in (("b", 2.0), ("c", 1.0), ("a", 2.0))])
    assert [r.task.id for r in led.load_tasks()] == ["c", "a", "b"]


def test_an_unopenable_ledger_is_a_ledger_error(tmp_path):
    from coordinator.errors import LedgerError

    (tmp_path / "dir.sqlite").mkdir()
    with pytest.raises(LedgerError, match="cannot open the ledger"):
        Ledger(tmp_path / "dir.sqlite")
