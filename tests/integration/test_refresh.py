"""The coordinator's background full solve (coordinator/refresh.py) as a real process beside a real
coordinator: status reports it, and it never outlives the coordinator, on SIGTERM or on kill -9. (What it is
sent and what is adopted: tests/coordinator/test_refresh.py, also with the child process for real.)"""

from __future__ import annotations

import json
import os
import signal
import time

from tests.integration.test_coordinator_process import both_live, fleet  # noqa: F401  (the fixture)


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/children") as fh:
            out += [int(x) for x in fh.read().split()]
    return out


def _solver_of(pid: int) -> int:
    """The coordinator's background solver: its one child running coordinator.refresh."""
    for c in _children(pid):
        with open(f"/proc/{c}/cmdline", "rb") as fh:
            if b"coordinator.refresh" in fh.read():
                return c
    raise AssertionError(f"the coordinator {pid} has no background solver child: {_children(pid)}")


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"  # a zombie has exited
    except FileNotFoundError:
        return True


def _wait_gone(pid: int, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if _gone(pid):
            return
        time.sleep(0.05)
    raise AssertionError(f"{what}: process {pid} still running after {timeout} s")


def _submit(fleet, pick: str, drop: str, due: str, tid: str) -> None:  # noqa: F811
    p = fleet.cli("submit", pick, drop, due, "--id", tid, "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["accepted"], p.stdout + p.stderr


def test_the_coordinator_runs_a_background_solver_and_sigterm_ends_it(fleet):  # noqa: F811
    fleet.wait_status(both_live, 10, "both agents registered")
    solver = _solver_of(fleet.coordinator.pid)
    _submit(fleet, "4,4", "8,4", "+30", "a1")  # the first plan: a full solve
    _submit(fleet, "12,12", "14,10", "+40", "a2")  # one new task: repaired from the last plan, which at two
    d = fleet.status()  # tasks ran the full solve itself (REPLAN_FULL_BELOW): nothing to send the solver
    assert d["last_plan"]["refresh"] == "background" and d["last_plan"]["refreshes"] == 0
    assert d["tasks"]["a2"]["state"] == "planned" and not _gone(solver)
    assert "background full solves: 0 done" in fleet.cli("status").stdout
    fleet.coordinator.signal(signal.SIGTERM)  # only the coordinator: it must end its solver itself
    assert fleet.coordinator.proc.wait(15) == 0
    _wait_gone(solver, 5, "the background solver after the coordinator's SIGTERM")


def test_the_background_solver_exits_when_its_coordinator_is_killed(fleet):  # noqa: F811
    fleet.wait_status(both_live, 10, "both agents registered")
    solver = _solver_of(fleet.coordinator.pid)
    fleet.coordinator.signal(signal.SIGKILL)
    fleet.coordinator.proc.wait(5)
    _wait_gone(solver, 5, "the background solver after kill -9 of its coordinator")  # its stdin closed
