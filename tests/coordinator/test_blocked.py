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
