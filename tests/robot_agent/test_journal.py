"""The agent's durable journal (robot_agent/journal.py)."""

from __future__ import annotations

from robot_agent.journal import Journal


def test_entries_survive_a_reopen_and_a_torn_last_line_is_skipped(tmp_path):
    p = tmp_path / "r1.journal.jsonl"
    j = Journal(p)
    j.append("started", "a", 1.0, plan_id=3)
    j.append("delivered", "a", 9.5, "actual=9.500", 3)
    j.close()
    with open(p, "a") as fp:
        fp.write('{"kind": "picked", "task": "b", "t"')  # a crash mid-write
    again = Journal(p)
    assert [(e.kind, e.task, e.t, e.plan_id) for e in again.replay()] == [("started", "a", 1.0, 3),
                                                                         ("delivered", "a", 9.5, 3)]
    again.append("picked", "b", 12.0)
    again.close()
    assert [e.task for e in Journal(p).replay()] == ["a", "a", "b"]


def test_only_the_last_tasks_are_kept(tmp_path):
    p = tmp_path / "j.jsonl"
    j = Journal(p, keep=3)
    for i in range(30):
        j.append("started", f"t{i}", float(i))
        j.append("delivered", f"t{i}", float(i) + 0.5)
    j.close()
    kept = Journal(p, keep=3).replay()
    assert sorted({e.task for e in kept}) == ["t27", "t28", "t29"] and len(kept) == 6


def test_memory_only_journal():
    j = Journal(None)
    j.append("failed", "x", 3.0, "path blocked")
    assert j.replay()[0].detail == "path blocked"
