"""The world's lockstep barrier and holds (sim2d/lockstep.py), without Zenoh: wall time is passed in."""

from __future__ import annotations

import math

import pytest

from sim2d.lockstep import Barrier, Holds


def test_waits_for_every_participant_then_opens():
    b = Barrier(timeout=1.0)
    assert b.ready(0.0)  # nobody to wait for: the world runs free
    b.answer("a", 0)
    b.answer("b", 0)
    b.open(1, now=10.0)
    assert b.waiting() == ["a", "b"] and not b.ready(10.1)
    b.answer("a", 1)
    assert b.waiting() == ["b"] and not b.ready(10.5)
    b.answer("b", 1)
    assert b.ready(10.5) and b.close(10.5) == []
    assert b.missed == {} and b.timed_out_s == 0.0


def test_answers_to_a_later_message_count_and_older_ones_do_not():
    b = Barrier(timeout=1.0)
    b.answer("a", 0)
    b.open(5, now=0.0)
    b.answer("a", 4)  # a late answer to an older message
    assert b.waiting() == ["a"]
    b.answer("a", 6)  # an agent that skipped a message answers the newest it saw
    assert b.waiting() == []


def test_commands_without_a_step_do_not_make_a_participant():
    b = Barrier(timeout=1.0)
    assert not b.answer("legacy", -1)
    b.open(1, now=0.0)
    assert b.waiting() == [] and b.ready(0.0)


def test_later_spawn_is_waited_for_from_its_first_command():
    b = Barrier(timeout=1.0)
    b.answer("a", 0)
    b.open(1, 0.0)
    b.answer("a", 1)
    assert b.ready(0.0)
    b.close(0.0)
    b.open(2, 0.1)
    b.answer("late", 2)  # its first command
    b.answer("a", 2)
    b.close(0.1)
    b.open(3, 0.2)
    assert b.waiting() == ["a", "late"]


def test_timeout_costs_once_then_the_silent_robot_is_not_waited_for_until_it_answers():
    b = Barrier(timeout=0.5)
    b.answer("a", 0)
    b.answer("frozen", 0)
    b.open(1, now=0.0)
    b.answer("a", 1)
    assert not b.ready(0.49)
    assert b.wait_left(0.2) == pytest.approx(0.3)
    assert b.ready(0.5)
    assert b.close(0.5) == ["frozen"]
    assert b.missed == {"frozen": 1} and b.stale() == ["frozen"] and b.waited() == ["a"]
    assert b.timed_out_s == pytest.approx(0.5)
    # the next steps wait only for a
    b.open(2, 0.6)
    assert b.waiting() == ["a"]
    b.answer("a", 2)
    assert b.ready(0.6) and b.close(0.6) == []
    # it wakes up and answers the message it saw last (1, or anything later): waited for again
    b.open(3, 0.7)
    b.answer("frozen", 1)
    assert b.stale() == [] and b.waiting() == ["a", "frozen"]
    b.answer("a", 3)
    assert not b.ready(1.0)
    assert b.close(1.2) == ["frozen"] and b.missed == {"frozen": 2}


def test_dropped_robots_are_not_waited_for_and_their_late_commands_do_not_count():
    b = Barrier(timeout=5.0)
    b.answer("a", 0)
    b.answer("dead", 0)
    b.open(1, now=0.0)
    b.answer("a", 1)
    assert not b.ready(0.1)
    b.drop("dead", "liveliness token gone")
    assert b.ready(0.1) and b.dropped == {"dead": "liveliness token gone"}
    assert not b.answer("dead", 1)  # a command still in flight when it died
    b.close(0.1)
    b.open(2, 0.2)
    assert b.waiting() == ["a"]
    # spawned again (or its token came back): waited for from its next command
    b.admit("dead")
    assert b.waiting() == ["a"]
    assert b.answer("dead", 2)
    assert b.waiting() == ["a"] and "dead" in b.waited() and "dead" not in b.dropped


def test_a_hold_stops_the_timeout_clock():
    b = Barrier(timeout=1.0)
    b.answer("busy", 0)
    b.open(1, now=0.0)
    b.hold(0.9)  # the world was held (a plan in flight) while the agent computed its rows
    assert not b.ready(1.5)
    assert b.ready(1.9)


def test_timeout_must_be_positive():
    with pytest.raises(ValueError):
        Barrier(0.0)


def test_holds_stop_at_a_world_time_lapse_and_release():
    h = Holds()
    assert h.held_by(t=5.0, now=0.0) == []
    h.set("scenario", until=10.0, lease=3.0, now=0.0)
    assert h.held_by(9.95, 1.0) == []  # the world may still step up to the first tick at or after 10
    assert h.held_by(10.0, 1.0) == ["scenario"]
    h.set("coordinator", until=9.0, lease=5.0, now=1.0)  # until = now: held at once
    assert h.held_by(10.0, 1.5) == ["coordinator", "scenario"]
    assert h.next_change(1.5) == pytest.approx(1.5)
    h.set("coordinator", until=math.inf, lease=5.0, now=2.0)  # released
    assert h.held_by(10.0, 2.0) == ["scenario"]
    assert h.held_by(10.0, 3.0) == []  # the scenario's lease lapsed: a dead holder cannot stop the world
    h.set("start", until=-math.inf, lease=math.inf, now=0.0)
    assert h.held_by(0.0, 1e9) == ["start"]
    h.release("start")
    assert h.held_by(0.0, 0.0) == []
