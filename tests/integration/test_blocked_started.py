"""Issue 11, failed bodies (the gaps): a task already started when a failed body blocks its delivery point
fails at once with a reason naming the point, and its robot gives it up and works on; not left to the
agent to fail with "path blocked" after it drove there. Real processes over a real router."""

from __future__ import annotations

import signal
import time

import pytest

from shared.msgs_fleet import SubmitTask
from tests.integration.stations import CHG, PACK, PICK, TERMINAL

pytestmark = pytest.mark.integration


def test_a_started_task_whose_delivery_point_a_failed_body_blocks_fails_naming_it_and_its_robot_works_on(fleet):
    fleet.start_router()
    fleet.start_world("2")
    fleet.start_coordinator("--grace", "3", "--overdue-grace", "2")
    fleet.start_agent("r1", CHG["C01"], charger=f"{CHG['C01'][0]},{CHG['C01'][1]}", journal="none")
    fleet.start_agent("r2", PICK["P13"], charger=f"{CHG['C17'][0]},{CHG['C17'][1]}", journal="none")
    fleet.wait_for(lambda: (st := fleet.status()) is not None and all(
        (r := st.robots.get(rid)) is not None and r.live and r.speed for rid in ("r1", "r2")), 60, "agents up")
    # r2, near the far pick-up, takes a task to the charger r1 stands on; once it has set off, r1 dies there.
    rep = fleet.submit(SubmitTask(PICK["P05"], CHG["C01"], 150.0, True, 1.0, 1.0, [], "to-c01"))
    assert rep.accepted and rep.robot == "r2", rep
    fleet.wait_for(lambda: fleet.reports_of("started", "r2", "to-c01"), 30, "r2 setting off")
    victim = fleet.by_name["agent-r1"]
    victim.signal(signal.SIGKILL)
    victim.proc.wait(5)
    t_kill = time.monotonic()
    st = fleet.wait_for(lambda: (s := fleet.status()) and s.tasks["to-c01"].state in TERMINAL and s, 30,
                        "the started task decided once r1's body blocks C01")
    rec = st.tasks["to-c01"]
    assert rec.state == "failed", rec
    assert "charging station C01" in rec.reason and "failed robot r1" in rec.reason, rec.reason
    assert "r2, on its way to it, gives it up" in rec.reason, rec.reason
    assert st.robots["r1"].mode == "failed"
    decided = time.monotonic() - t_kill
    # r2 gives it up (released), never reports it failed, and is at once free for other work.
    fleet.wait_for(lambda: fleet.reports_of("released", "r2", "to-c01"), 20, "r2 releasing the task")
    assert not fleet.reports_of("failed", "r2", "to-c01"), fleet.reports_of("failed", "r2")
    rep = fleet.submit(SubmitTask(PICK["P14"], PACK["K4"], 120.0, True, 1.0, 1.0, [], "next"))
    assert rep.accepted and rep.robot == "r2", rep
    fleet.wait_for(lambda: (s := fleet.status()) and s.tasks["next"].state in TERMINAL and s, 150, "next task")
    assert fleet.status().tasks["next"].state == "delivered"
    assert not fleet.reports_of("failed", "r2", "to-c01")
    print(f"the started task failed {decided:.1f} s (wall) after the kill: {rec.reason}")
