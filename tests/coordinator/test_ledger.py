"""The SQLite ledger: records and their history survive a restart."""

from __future__ import annotations

import pytest

from coordinator import errors
from coordinator.ledger import Ledger, LedgerError
from coordinator.records import TaskRec, TaskState
from coordinator.state import CoordinatorState
from shared.model import Task
from tests.coordinator.helpers import agent_rows, register, submit


def test_round_trip_through_a_file(tmp_path):
    path = tmp_path / "runs" / "ledger.sqlite"
    led = Ledger(path)
    t = Task("t1", (1.0, 2.0), (3.0, 4.0), 50.0, 1.0, 2.0, frozenset({"cold"}))
    rec = TaskRec(t, TaskState.PLANNED, "A", {"deliver": 50.0}, accepted_at=3.0, plan_id=7)
    led.save([rec])
    rec.state, rec.actual = TaskState.DELIVERED, 50.1
    led.save([rec, TaskRec(Task("t2", (0, 0), (1, 1), 9.0), TaskState.REJECTED, reason="needs skills")])
    led.set_meta("last_plan_id", 7)
    led.close()

    again = Ledger(path)
    recs = {r.task.id: r for r in again.load_tasks()}
    assert recs["t1"].task == t and recs["t1"].state == TaskState.DELIVERED and recs["t1"].actual == 50.1
    assert recs["t1"].planned == {"deliver": 50.0} and recs["t1"].plan_id == 7 and recs["t1"].robot == "A"
    assert recs["t2"].state == TaskState.REJECTED and recs["t2"].reason == "needs skills"
    assert again.history("t1") == [("planned", "A", ""), ("delivered", "A", "")]
    assert again.get_meta("last_plan_id") == "7" and again.get_meta("nope", "x") == "x"


def test_state_changes_reach_the_ledger_and_reload_into_a_new_state():
    led = Ledger(":memory:")
    st = CoordinatorState(None, speed_factor=1.0, initial_delay=0.0)
    reg = register("A")
    st.on_alive("A", True, 0.0)
    st.on_register(reg, 0.0)
    st.submit(submit((1, 0), (2, 0), 30.0, tid="t1"), 0.0, 0.0, None)
    rnd = st.begin_round(0.0, 0.0)
    assert rnd is not None
    st.add_rows(agent_rows(rnd.request, reg), 0.0)
    st.finish_round(0.0, 0.0)
    led.save(st.drain_dirty())
    assert st.drain_dirty() == []
    fresh = CoordinatorState(None)
    fresh.restore(led.load_tasks())
    assert fresh.tasks["t1"].state == TaskState.ACCEPTED  # planned -> open again after a restart
    assert fresh.wants_round()


def test_a_file_that_is_not_a_ledger_is_a_ledger_error(tmp_path):
    path = tmp_path / "not.sqlite"
    path.write_bytes(b"not a database, just bytes " * 100)
    assert LedgerError is errors.LedgerError  # the service imports it from coordinator.ledger
    with pytest.raises(LedgerError, match="cannot open the ledger"):
        Ledger(path)
