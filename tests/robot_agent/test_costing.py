"""The agent's costing path without Zenoh: the task cache, and the costing thread that answers plan
requests apart from the control loop (newest request first)."""

from __future__ import annotations

import threading

import numpy as np

from robot_agent.agent import Agent, AgentConfig, TaskCache, cost_rows
from shared.bus.node import StopFlag
from shared.maps import OccupancyMap, default_map_path
from shared.model import Mode
from shared.msgs_fleet import Availability, CostRows, PlanRequest, TaskMsg, TaskTable
from shared.paths import oracle_for
from shared.spec import RobotSpec
from shared.wire import decode

MAP = OccupancyMap.load(default_map_path())
ST = MAP.station_points("pickup")
PK = MAP.station_points("packing")


def request(plan_id, tasks, rid="r1"):
    return PlanRequest(plan_id, 10.0, 0.5, 0, 0.8, TaskTable.of(tasks),
                       {rid: Availability((1.2, 3.0), 10.0, Mode.ACTIVE)}, {rid: list(range(len(tasks)))})


def tasks(n=3, due=100.0):
    picks, packs = list(ST.values()), list(PK.values())
    return [TaskMsg(f"t{j}", picks[j % len(picks)], packs[j % len(packs)], due + 10 * j, 1.0, 1.0) for j in range(n)]


def test_the_task_cache_reuses_unchanged_tasks_and_recomputes_changed_ones():
    oracle = oracle_for(MAP, 0.3)
    cfg, cache = RobotSpec("r1", (1.2, 3.0)), TaskCache()
    first = cost_rows(cfg, request(1, tasks()), oracle, 0, cache)
    assert cache.misses == 3 and cache.hits == 0
    again = cost_rows(cfg, request(2, tasks()), oracle, 0, cache)
    assert first is not None and again is not None
    assert cache.hits == 3 and np.array_equal(first.first, again.first)
    moved = tasks()
    moved[1] = TaskMsg("t1", moved[1].pickup, moved[2].delivery, moved[1].delivery_time, 1.0, 1.0)  # same id
    fresh = cost_rows(cfg, request(3, moved), oracle, 0, cache)
    uncached = cost_rows(cfg, request(3, moved), oracle, 0)
    assert cache.misses == 4
    assert fresh is not None and uncached is not None
    np.testing.assert_array_equal(fresh.first, uncached.first)
    cost_rows(cfg, request(4, moved), oracle, 1, cache)  # another map version: nothing reused
    assert cache.misses == 7 and len(cache.items) == 3


class _Pub:
    def __init__(self):
        self.sent, self.cv = [], threading.Condition()

    def put(self, data):
        with self.cv:
            self.sent.append(decode(data, CostRows))
            self.cv.notify_all()


def test_the_costing_thread_answers_the_newest_request_while_the_loop_is_busy():
    agent = Agent(AgentConfig(RobotSpec("r1", (1.2, 3.0)), world=False), None, StopFlag(install=False))
    agent.pub_rows = _Pub()
    agent.plan_q.put(request(5, tasks()))
    agent.plan_q.put(request(6, tasks(4)))  # queued behind: 5 is superseded before it is costed
    th = threading.Thread(target=agent.costing, daemon=True)
    th.start()
    try:
        with agent.pub_rows.cv:
            assert agent.pub_rows.cv.wait_for(lambda: agent.pub_rows.sent, timeout=10)
        assert [r.plan_id for r in agent.pub_rows.sent] == [6] and len(agent.pub_rows.sent[0].first) == 4
        assert agent.q.empty()  # the loop's queue saw nothing
    finally:
        agent.stop.set()
        th.join(5)
    assert not th.is_alive()
