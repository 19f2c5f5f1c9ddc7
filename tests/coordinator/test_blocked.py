"""A robot that fails on a station blocks it until an operator clears its body (issue 11, point 4)."""

from __future__ import annotations

import numpy as np

from coordinator.records import TaskState
from shared.maps import OccupancyMap
from shared.msgs_fleet import AgentReport, ReportKind
from tests.coordinator.helpers import register, submit
from tests.coordinator.test_state import run_round


def station_map() -> OccupancyMap:
    grid = np.zeros((100, 100), dtype=bool)  # 20 m x 20 m at 0.2 m
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = True
    return OccupancyMap(grid, 0.2, stations={"packing": {"K0": (8.0, 4.0)}, "pickup": {"P0": (4.0, 4.0)}})


def test_a_body_failed_on_a_station_rejects_new_tasks_naming_it_and_fails_open_ones_until_cleared():
    from coordinator.state import CoordinatorState

    st = CoordinatorState(station_map(), speed_factor=1.0, initial_delay=0.0)
    A, B = register("A", (8.0, 3.0)), register("B", (2.0, 2.0))
    for r in (A, B):
        st.on_alive(r.robot, True, 0.0)
        st.on_register(r, 0.0)
    st.submit(submit((4, 4), (8, 4), 200.0, tid="later"), 0.0, 0.0, "tok")
    run_round(st, [A, B])
    assert st.tasks["later"].state == TaskState.PLANNED
    # A stops on the packing station K0 and is lost there for good.
    st.on_report(AgentReport("A", ReportKind.STATE, 1.0, (8.0, 4.1)), 1.0)
    st.on_alive("A", False, 2.0)
    assert st.check_unreachable(2.0 + st.overdue_grace + 0.1) == ["A"]
    rec = st.tasks["later"]
    assert rec.state == TaskState.FAILED and "packing station K0" in rec.reason and "failed robot A" in rec.reason
    rep = st.submit(submit((4, 4), (8, 4), 300.0, tid="new"), 20.0, 0.0, "tok2")
    assert rep is not None and not rep.accepted and rep.code == "unreachable"
    assert "delivery packing station K0 (8, 4) is blocked by failed robot A" in rep.reason
    # Elsewhere is fine; and once an operator clears the body, K0 takes tasks again.
    assert st.submit(submit((4, 4), (12, 4), 300.0, tid="other"), 20.0, 0.0, "tok3") is None
    assert st.clear("A", 21.0).ok
    assert st.submit(submit((4, 4), (8, 4), 300.0, tid="again"), 21.0, 0.0, "tok4") is None


def _two_robots_and_a_task(tid: str):
    from coordinator.state import CoordinatorState

    st = CoordinatorState(station_map(), speed_factor=1.0, initial_delay=0.0)
    A, B = register("A", (8.0, 3.0)), register("B", (2.0, 2.0))
    for r in (A, B):
        st.on_alive(r.robot, True, 0.0)
        st.on_register(r, 0.0)
    st.submit(submit((4, 4), (8, 4), 200.0, tid=tid), 0.0, 0.0, "tok")
    run_round(st, [A, B])
    rec = st.tasks[tid]
    assert rec.state == TaskState.PLANNED and rec.robot == "B", rec  # B does it: A, on K0, is the victim
    return st


def _lose_a_on_k0(st) -> None:
    st.on_report(AgentReport("A", ReportKind.STATE, 1.0, (8.0, 4.1)), 1.0)
    st.on_alive("A", False, 2.0)
    assert st.check_unreachable(2.0 + st.overdue_grace + 0.1) == ["A"]


def test_a_started_task_whose_point_a_body_then_blocks_fails_naming_it_and_its_robot_gives_it_up():
    """Not left to the agent to fail with "path blocked": the coordinator fails it the moment the body is
    declared, naming the station, tells B to give it up (release) and plans B for other work."""
    st = _two_robots_and_a_task("go")
    st.on_report(AgentReport("B", ReportKind.STARTED, 1.0, (2.5, 2.5), task="go"), 1.0)
    assert st.tasks["go"].state == TaskState.STARTED
    _lose_a_on_k0(st)
    rec = st.tasks["go"]
    assert rec.state == TaskState.FAILED and rec.robot == "B", rec
    assert "delivery packing station K0 (8, 4) is blocked by failed robot A" in rec.reason, rec.reason
    assert "B, on its way to it, gives it up" in rec.reason
    assert st.registry.releases.get("B") == "go"  # sent in every assignment until B says released
    assert st.robots["B"].committed is None
    # B gives it up; nothing contradicts the book, and the release is no longer sent.
    assert st.on_report(AgentReport("B", ReportKind.RELEASED, 20.0, (3.0, 3.0), task="go"), 20.0) is None
    assert "B" not in st.registry.releases
    # B is free for new work elsewhere.
    assert st.submit(submit((4, 4), (12, 4), 300.0, tid="next"), 20.0, 0.0, "tok2") is None


def test_a_loaded_task_whose_delivery_a_body_then_blocks_fails_naming_it_and_the_agents_failure_is_quiet():
    st = _two_robots_and_a_task("on-board")
    st.on_report(AgentReport("B", ReportKind.STARTED, 1.0, (2.5, 2.5), task="on-board"), 1.0)
    st.on_report(AgentReport("B", ReportKind.PICKED, 1.5, (4.0, 4.0), task="on-board"), 1.5)
    _lose_a_on_k0(st)
    rec = st.tasks["on-board"]
    assert rec.state == TaskState.FAILED and "delivery packing station K0" in rec.reason, rec
    assert "failed robot A" in rec.reason and "gives it up" not in rec.reason  # a loaded item is not released
    # B's agent later finds the point blocked and says so: no contradiction, B is free again.
    err = st.on_report(AgentReport("B", ReportKind.FAILED, 60.0, (6.0, 4.0), task="on-board",
                                   detail="could not reach the delivery point: path blocked"), 60.0)
    assert err is None and st.robots["B"].loaded is None and st.robots["B"].committed is None
    assert st.tasks["on-board"].reason == rec.reason  # the record keeps the reason that names the point


def test_a_body_blocking_only_the_pick_up_of_a_loaded_task_does_not_fail_it():
    st = _two_robots_and_a_task("picked-up")
    st.on_report(AgentReport("B", ReportKind.STARTED, 1.0, (2.5, 2.5), task="picked-up"), 1.0)
    st.on_report(AgentReport("B", ReportKind.PICKED, 1.5, (4.0, 4.0), task="picked-up"), 1.5)
    # A dies on the pick-up point P0 instead: the item is on board already, the delivery is free.
    st.on_report(AgentReport("A", ReportKind.STATE, 1.0, (4.0, 4.1)), 1.0)
    st.on_alive("A", False, 2.0)
    st.check_unreachable(2.0 + st.overdue_grace + 0.1)
    assert st.tasks["picked-up"].state == TaskState.PICKED


def aisle_map(gaps) -> OccupancyMap:
    """20 m x 10 m at 0.2 m; a wall at x = 10 m with openings (aisles) at the given (y0, y1) spans."""
    grid = np.zeros((50, 100), dtype=bool)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = True
    grid[:, 49:51] = True  # x 9.8 .. 10.2
    for y0, y1 in gaps:
        grid[int(round(y0 / 0.2)):int(round(y1 / 0.2)), 49:51] = False
    return OccupancyMap(grid, 0.2, stations={"pickup": {"P0": (4.0, 5.0)}, "packing": {"K0": (16.0, 5.0)}})


def _lose_a_in_the_aisle(omap):
    from coordinator.state import CoordinatorState

    st = CoordinatorState(omap, speed_factor=1.0, initial_delay=0.0)
    A, B = register("A", (10.0, 5.0)), register("B", (2.0, 2.0))
    for r in (A, B):
        st.on_alive(r.robot, True, 0.0)
        st.on_register(r, 0.0)
    st.on_report(AgentReport("A", ReportKind.STATE, 1.0, (10.0, 5.0)), 1.0)
    st.on_alive("A", False, 2.0)
    assert st.check_unreachable(2.0 + st.overdue_grace + 0.1) == ["A"]
    # the world puts the body's footprint into the planning map (a new version)
    assert st.on_map(omap.version + 1, [[9.6, 4.6, 10.4, 5.4]], 20.0) is None
    return st, B


def _round_on_the_map(st, regs, now):
    from tests.coordinator.helpers import agent_rows

    rnd = st.begin_round(now, 0.0)
    assert rnd is not None
    for reg in regs:
        if reg.robot in rnd.request.robots:
            assert st.add_rows(agent_rows(rnd.request, reg, st.map), 0.0) is None
    return st.finish_round(now, rnd.deadline_wall)


def test_a_task_whose_only_way_runs_through_a_failed_body_is_rejected_naming_the_body():
    """Not a blocked point: both stations are free; the one aisle between them is closed by A's body."""
    st, B = _lose_a_in_the_aisle(aisle_map([(4.4, 5.6)]))
    assert st.submit(submit((4, 5), (16, 5), 300.0, tid="across"), 20.0, 0.0, "tok") is None  # points are free
    res = _round_on_the_map(st, [B], 20.0)
    rep = {r.task: r for _, r in res.replies}["across"]
    assert not rep.accepted and rep.code == "unreachable", rep
    assert "closed by failed robot A's body at (10.00, 5.00)" in rep.reason, rep.reason
    assert "pick-up pickup station P0 (4, 5)" in rep.reason and "packing station K0 (16, 5)" in rep.reason, rep.reason
    # Once the operator clears A (the world removes the body: the closure goes), the task is plannable again.
    assert st.clear("A", 21.0).ok
    assert st.on_map(st.map_version + 1, [], 21.0) is None
    assert st.submit(submit((4, 5), (16, 5), 300.0, tid="again"), 21.0, 0.0, "tok2") is None
    res = _round_on_the_map(st, [B], 21.0)
    assert {r.task: r for _, r in res.replies}["again"].accepted


def test_a_task_with_another_way_around_a_failed_body_is_accepted_and_routed_around_it():
    from shared.paths import oracle_for

    omap = aisle_map([(4.4, 5.6), (7.4, 8.6)])
    st, B = _lose_a_in_the_aisle(omap)
    assert st.submit(submit((4, 5), (16, 5), 300.0, tid="around"), 20.0, 0.0, "tok") is None
    res = _round_on_the_map(st, [B], 20.0)
    rep = {r.task: r for _, r in res.replies}["around"]
    assert rep.accepted and rep.robot == "B", rep
    # Its path goes through the other aisle: longer than through A's, and nowhere near the body.
    path = oracle_for(st.map, 0.3).path((4, 5), (16, 5))
    assert path is not None and min(np.hypot(x - 10.0, y - 5.0) for x, y in path) > 1.0
    assert oracle_for(st.map, 0.3).distance((4, 5), (16, 5)) > oracle_for(omap, 0.3).distance((4, 5), (16, 5)) + 1
