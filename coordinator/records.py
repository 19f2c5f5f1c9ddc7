"""The coordinator's plain record types: task and robot records, their states, replan triggers, tunables.

Times: `now`/`t` fields are fleet (world) seconds; `wall` fields are monotonic wall seconds. The ledger
(coordinator/ledger.py) stores TaskRec; the state pieces (registry, task book, rounds) share the rest;
Round and RoundResult are a planning round in flight and its outcome (coordinator/rounds.py).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, cast

from shared.model import Mode, Point, Robot, RobotClass, Task
from shared.msgs_fleet import (
    Assignment,
    Availability,
    CostRows,
    PlanRequest,
    ReplyCode,
    RobotStatus,
    SubmitReply,
    TaskStatus,
    UtilisationStatus,
)
from shared.plan import Plan
from shared.spec import RobotSpec

__all__ = ["COMMITTED", "OPEN", "TERMINAL", "Pending", "RobotRec", "Round", "RoundResult", "Settings", "TaskRec",
           "TaskState", "Trigger", "Utilisation", "as_point"]


class TaskState(str, Enum):  # noqa: UP042 (StrEnum would change str() and format())
    """Where a task is in its life; OPEN ones are planned again each round, COMMITTED ones stay with their robot."""

    ACCEPTED = "accepted"  # accepted, waiting for a plan that gives it a robot
    PLANNED = "planned"  # in the last plan's chain of some robot, not started
    STARTED = "started"  # the robot is on its way to the pick-up (committed)
    PICKED = "picked"  # the item is on board (committed)
    DELIVERED = "delivered"
    LATE = "late"
    FAILED = "failed"
    REJECTED = "rejected"
    CANCELLED = "cancelled"  # an operator cancelled it before its pick-up


OPEN = frozenset({TaskState.ACCEPTED, TaskState.PLANNED})
COMMITTED = frozenset({TaskState.STARTED, TaskState.PICKED})
TERMINAL = frozenset({TaskState.DELIVERED, TaskState.LATE, TaskState.FAILED, TaskState.REJECTED,
                      TaskState.CANCELLED})
# Failure codes the coordinator presumes without the robot's word (it was lost, or no report came in time):
# the robot's own delivery report, when it comes, wins over them (docs/design.md §4).
PRESUMED = frozenset({"robot_failed", "overdue"})


class Trigger(str, Enum):  # noqa: UP042 (as TaskState)
    """Why a planning round is wanted."""

    NEW_TASK = "new_task"
    ROBOT_LOST = "robot_lost"
    ROBOT_JOINED = "robot_joined"
    DELIVERY_OFF_PLAN = "delivery_off_plan"
    MAP_CHANGE = "map_change"
    CONFLICT = "conflict"
    TASK_REOPENED = "task_reopened"
    RETRY = "retry"
    STALE_PLAN = "stale_plan"
    STARTUP = "startup"
    OVERDUE = "overdue"
    OPERATOR = "operator"  # a task cancelled, a robot decommissioned or recommissioned
    REFRESH = "refresh"  # a background full solve beat the last plan (rounds.py)


def as_point(p: Sequence[float]) -> Point:
    """`tuple(p)`: wire values may arrive as lists; typed as the (x, y) point they are."""
    return cast(Point, tuple(p))


@dataclass(slots=True)
class Settings:
    """The coordinator's tunables, shared by the state pieces (CoordinatorState's keyword arguments)."""

    method: str  # solver method (coordinator.solver.METHODS)
    speed_factor: float  # plan with this fraction of each robot's top speed
    row_deadline: float  # wall seconds agents have to send their cost rows
    tolerance: float  # world seconds: |actual - tD| above this is late (or early)
    alpha: float  # EWMA weight of the latest planning delay
    submit_timeout: float  # wall seconds a submission may wait for the plan that decides it
    retry_limit: int  # rounds retried at once for tasks undecided because agents were missing
    overdue_grace: float  # world seconds after delivery_time + tolerance: no report = failed
    horizon: float = 3600.0  # world seconds: a delivery time further ahead than this is refused


@dataclass(slots=True)
class TaskRec:
    """The coordinator's (and the ledger's) record of one task. Times are world seconds."""

    task: Task
    state: TaskState
    robot: str | None = None
    planned: dict[str, float] = field(default_factory=dict)
    actual: float | None = None  # actual delivery time
    reason: str = ""
    code: str = ""
    accepted_at: float = 0.0
    plan_id: int = 0
    # The robot it was taken from, unloaded, when that robot became unreachable (not in the ledger): the robot
    # may still have done it (an agent that lost only the coordinator keeps its chain), so its delivery report
    # wins over a failure decided without its word (no one else could take it: "no longer feasible").
    lost_from: str | None = None

    def status(self) -> TaskStatus:
        """The record as the status query reports it."""
        return TaskStatus(self.state.value, self.robot, self.task.delivery_time, self.task.pickup,
                          self.task.delivery, sorted(self.task.skills), dict(self.planned), self.actual,
                          self.reason, ReplyCode(self.code), self.plan_id)


@dataclass(slots=True)
class RobotRec:
    """What the coordinator knows of one robot. Times are world seconds."""

    id: str
    spec: RobotSpec | None = None  # None until the agent registers (e.g. known from the ledger only)
    mode: Mode = Mode.REST
    live: bool = False
    pose: Point = (0.0, 0.0)
    last_seen: float | None = None  # fleet time of the last message from the agent
    last_report: str = ""
    reported: Availability | None = None  # the agent's own availability, if it sent one
    committed: str | None = None
    loaded: str | None = None  # task whose item is on board
    chain: list[str] = field(default_factory=list)  # planned, uncommitted tasks in order
    failed_reason: str = ""
    busy_until: float = -float("inf")  # fleet time the unloading of its last delivered task ends
    refused: str | None = None  # the task this robot last claimed that is committed to another robot
    heard: bool = True  # a report came since the coordinator started (or since it was lost): plannable
    unreachable_since: float | None = None  # fleet time its token vanished (None: reachable, or failed)
    in_doubt_until: float | None = None  # unreachable: declared failed at this fleet time unless it returns
    decommissioned: bool = False  # an operator took it out of service: no candidate, takes no new work
    distance: float = 0.0  # metres between its reported poses

    def active_at(self, t: float) -> bool:
        """Counted active (RUF): from its first task's start until its last task's unloading ends."""
        return self.live and self.mode != Mode.FAILED and (self.committed is not None or t < self.busy_until)

    @property
    def candidate(self) -> bool:
        """Plannable: live, registered, not failed, not decommissioned, and heard from (its own state)."""
        return (self.live and self.spec is not None and self.mode != Mode.FAILED and not self.decommissioned
                and self.heard)

    def robot_class(self) -> RobotClass:
        s = self.spec
        assert s is not None, f"robot {self.id} has not registered"
        return s.robot_class

    def let_go(self, tid: str) -> None:
        """Forget task `tid` (it ended or went elsewhere): not committed, not on board, out of the chain."""
        if self.committed == tid:
            self.committed = None
        if self.loaded == tid:
            self.loaded = None
        self.chain = [x for x in self.chain if x != tid]

    def forget_work(self) -> None:
        """After a failure: no committed or loaded task, no chain, no reported availability."""
        self.committed = self.loaded = None
        self.chain = []
        self.reported = None

    def status(self, now: float) -> RobotStatus:
        """The robot as the status query reports it at world time `now`."""
        s = self.spec
        return RobotStatus(self.mode, self.live, self.pose, self.committed, self.loaded, list(self.chain),
                           self.last_seen, self.last_report, s.speed if s else None, s.radius if s else None,
                           list(s.skills) if s else [], self.failed_reason, self.active_at(now),
                           self.decommissioned, round(self.distance, 3), self.unreachable_since,
                           self.in_doubt_until)


@dataclass(slots=True)
class Pending:
    """A submission waiting for the plan that decides it."""

    task: Task
    token: Any  # opaque to the state machine: the service's handle for the reply
    wall: float  # when it arrived (wall seconds)
    retries: int = 0  # rounds that could not decide it because candidate agents were missing


@dataclass(slots=True)
class Round:
    """A round in flight: what was requested, and the rows received so far."""

    plan_id: int
    request: PlanRequest
    tasks: list[Task]
    robots: dict[str, Robot]  # candidates as planned: pose and availability at t_ref
    expected: set[str]
    rows: dict[str, CostRows]
    pending: list[Pending]
    started_wall: float
    deadline_wall: float
    triggers: set[Trigger]
    lost: set[str] = field(default_factory=set)  # candidates that failed during the round


@dataclass(slots=True)
class RoundResult:
    """A finished round: the assignment to publish (None if none), and the submitters' replies."""

    plan_id: int
    assignment: Assignment | None
    plan: Plan | None
    replies: list[tuple[Any, SubmitReply]]
    discarded: bool = False
    missing: list[str] = field(default_factory=list)
    rows_ms: float = 0.0
    solve_ms: float = 0.0
    local_rows: int = 0  # rows the coordinator computed itself
    error: str = ""
    deferred: list[str] = field(default_factory=list)  # submissions kept for the next round (agents missing)


class Utilisation:
    """Time spent with n robots active (for the paper's RUF(n)), and active time per robot (world seconds)."""

    def __init__(self) -> None:
        self.since: float | None = None
        self._t: float | None = None
        self._active: frozenset[str] = frozenset()
        self.by_n: dict[int, float] = {}
        self.by_robot: dict[str, float] = {}

    @property
    def last(self) -> float | None:
        """The time of the last mark (None before the first)."""
        return self._t

    def mark(self, t: float, active: Iterable[str]) -> None:
        """From the last mark to `t` the previously active robots were active; from `t` on, `active` are."""
        active = frozenset(active)
        if self._t is None:
            self.since = self._t = t
        elif t > self._t:
            dt = t - self._t
            n = len(self._active)
            self.by_n[n] = self.by_n.get(n, 0.0) + dt
            for r in self._active:
                self.by_robot[r] = self.by_robot.get(r, 0.0) + dt
            self._t = t
        self._active = active

    def summary(self, now: float) -> UtilisationStatus:
        """Totals up to world time `now` (RUF(n) as fractions of the time with n robots active)."""
        self.mark(now, self._active)
        total = sum(self.by_n.values())
        mean = sum(n * s for n, s in self.by_n.items()) / total if total > 0 else float(len(self._active))
        return UtilisationStatus(
            self.since, total, len(self._active),
            {str(n): round(s, 3) for n, s in sorted(self.by_n.items())},
            {str(n): round(s / total, 4) for n, s in sorted(self.by_n.items())} if total > 0 else {},
            {r: round(s, 3) for r, s in sorted(self.by_robot.items())}, round(mean, 4))
