"""The fleet protocol between coordinator, agents and clients (keys in shared/keys.py).

Planning round (coordinator -> agents -> coordinator -> agents):
  1. `PlanRequest` on keys.plan_request: plan id, reference time, the open tasks (a packed
     `TaskTable`: the whole open set every time, so an agent that missed a round is never behind), every candidate
     robot's availability, and for each agent the shard of its class's subsequent rows to compute.
  2. Each live agent answers `CostRows` on keys.plan_rows(robot) before `deadline_s` (wall seconds
     after the request): its own first-task row on its own inflated map plus its shard of rows.
  3. The coordinator assembles, solves, verifies and publishes `Assignment` on keys.assignment: the
     links of the solution (first task of each robot, next task after each task). Each agent builds
     its own chain from the links (paper Algorithm 2: `chain_from_links`). Plan ids only grow; an agent
     ignores an assignment older than the last it applied, and applying one twice changes nothing.
Agents report on keys.agent_report(robot) (`AgentReport`), clients use the `SubmitTask`/`SubmitReply`
and `StatusQuery` queryables, and the coordinator streams `FleetEvent`s on keys.events.

Commitment rule: a task an agent has started (moving to its pick-up, or loaded) is committed; the
coordinator never plans it again and uses the agent's reported availability after it. An assignment
whose links contradict the agent's commitment is answered with a `conflict` report.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from shared.model import Robot, Task
from shared.wire import Floats, message


@message("task")
@dataclass(slots=True)
class TaskMsg:
    id: str
    pickup: tuple[float, float]
    delivery: tuple[float, float]
    delivery_time: float
    load_time: float = 0.0
    unload_time: float = 0.0
    skills: list[str] = field(default_factory=list)

    @classmethod
    def of(cls, t: Task) -> "TaskMsg":
        return cls(t.id, t.pickup, t.delivery, t.delivery_time, t.load_time, t.unload_time, sorted(t.skills))

    def task(self) -> Task:
        return Task(self.id, tuple(self.pickup), tuple(self.delivery), self.delivery_time, self.load_time,
                    self.unload_time, frozenset(self.skills))


TASK_COLUMNS = ("pickup_x", "pickup_y", "delivery_x", "delivery_y", "delivery_time", "load_time", "unload_time")


@dataclass(slots=True)
class TaskTable:
    """Tasks as one packed float table (one row per task, TASK_COLUMNS) plus ids and the skills of the
    tasks that need some: a plan request or an assignment carries hundreds of tasks to every agent, and
    one frombuffer decodes them (a list of TaskMsg costs a validated Python object per field).

    Checked on construction (so on decode too): values are [len(ids), 7], finite, load and unload times
    >= 0, ids non-empty and distinct, skills keyed by a row index in range."""

    ids: list[str]
    values: Floats
    skills: dict[int, list[str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=np.float64)
        if v.size == 0:
            v = v.reshape(0, len(TASK_COLUMNS))
        self.values = v
        m = len(self.ids)
        if v.shape != (m, len(TASK_COLUMNS)):
            raise ValueError(f"task values must be {m}x{len(TASK_COLUMNS)} (one row per id), got {list(v.shape)}")
        if not np.isfinite(v).all():
            raise ValueError("task values must be finite")
        if m and (v[:, 5:] < 0).any():
            raise ValueError("load and unload times must be >= 0")
        if len(set(self.ids)) != m or not all(isinstance(i, str) and i for i in self.ids):
            raise ValueError("task ids must be distinct non-empty strings")
        for k, sk in self.skills.items():
            if not 0 <= k < m:
                raise ValueError(f"skills for row {k}, but there are {m} task(s)")

    @classmethod
    def of(cls, tasks: Iterable) -> "TaskTable":
        """From Tasks or TaskMsgs (both have the same field names)."""
        tasks = list(tasks)
        vals = np.array([(t.pickup[0], t.pickup[1], t.delivery[0], t.delivery[1], t.delivery_time, t.load_time,
                          t.unload_time) for t in tasks], dtype=np.float64).reshape(len(tasks), len(TASK_COLUMNS))
        return cls([t.id for t in tasks], vals, {j: sorted(t.skills) for j, t in enumerate(tasks) if t.skills})

    def __len__(self) -> int:
        return len(self.ids)

    def __eq__(self, other) -> bool:
        return (isinstance(other, TaskTable) and self.ids == other.ids and self.skills == other.skills
                and np.array_equal(self.values, other.values))

    def task(self, j: int) -> Task:
        px, py, dx, dy, td, tl, tu = self.values[j].tolist()
        return Task(self.ids[j], (px, py), (dx, dy), td, tl, tu, frozenset(self.skills.get(j, ())))

    def tasks(self) -> list[Task]:
        rows = self.values.tolist()
        sk = self.skills
        return [Task(i, (r[0], r[1]), (r[2], r[3]), r[4], r[5], r[6], frozenset(sk[j]) if j in sk else frozenset())
                for j, (i, r) in enumerate(zip(self.ids, rows))]

    def key(self, j: int) -> tuple:
        """What makes task j the same task for costing: its row and its skills."""
        return (self.ids[j], *self.values[j].tolist(), tuple(self.skills.get(j, ())))


def _table(tasks) -> TaskTable:
    return tasks if isinstance(tasks, TaskTable) else TaskTable.of(tasks)


@message("register")
@dataclass(slots=True)
class Register:
    """An agent's spec, published when it starts and whenever the coordinator asks (Hello)."""

    robot: str
    pose: tuple[float, float]  # spawn pose
    speed: float  # maximum speed, m/s
    accel: float  # maximum acceleration, m/s^2
    radius: float
    skills: list[str]
    mode: str  # active | rest (a restarted agent rejoins as rest)
    charger: tuple[float, float]  # where it rests
    pid: int = 0

    def robot_spec(self, pose=None, available_at=None, mode=None) -> Robot:
        from shared.model import Mode

        return Robot(self.robot, tuple(pose or self.pose), self.speed, self.radius, frozenset(self.skills),
                     Mode(mode or self.mode), available_at)


@message("hello")
@dataclass(slots=True)
class Hello:
    """Coordinator -> agents on keys.plan_request when it starts: agents answer with Register."""

    coordinator: str
    t: float


@message("availability")
@dataclass(slots=True)
class Availability:
    pose: tuple[float, float]  # where the robot is free
    time: float  # from when (world time)
    mode: str  # active | rest
    committed: str | None = None  # the task it is committed to, if any


@message("plan_request")
@dataclass(slots=True)
class PlanRequest:
    plan_id: int
    t_ref: float  # reference world time the plan is made for
    deadline_s: float  # wall seconds from sending within which rows must arrive
    map_version: int
    speed_factor: float
    tasks: TaskTable  # the open (uncommitted) tasks, column order of every row (a list of TaskMsg is packed)
    robots: dict[str, Availability]  # candidate robots (active and rest)
    shards: dict[str, list[int]]  # robot -> indices k of its class's subsequent rows it computes

    def __post_init__(self) -> None:
        self.tasks = _table(self.tasks)
        m = len(self.tasks)
        for rid, ks in self.shards.items():
            if any(not 0 <= k < m for k in ks):
                raise ValueError(f"shard of {rid} names a row outside 0..{m - 1}")


@message("cost_rows")
@dataclass(slots=True)
class CostRows:
    """One agent's rows, packed float arrays (lists are converted). Checked on construction, so a decoded
    message is consistent in itself: first, first_distance and first_late are 1-D of one length M, every
    row is 1-D of length M, nothing is NaN, costs and distances are >= 0 (inf allowed: unreachable / not
    after). The coordinator checks M, the shard, the plan id and the map version against its round."""

    plan_id: int
    robot: str
    map_version: int
    first: Floats  # [M] cost of each task as this robot's first task (d1, or kappa)
    first_distance: Floats  # [M] raw d1 (inf = unreachable), for rejection reasons
    first_late: Floats  # [M] seconds late if done first (<= 0: on time)
    rows: dict[int, Floats]  # k -> this class's subsequent row C^s[k, :] (d2, kappa or inf), [M] each
    kappa: float
    compute_ms: float

    def __post_init__(self) -> None:
        f = self.first = np.asarray(self.first, dtype=np.float64)
        d = self.first_distance = np.asarray(self.first_distance, dtype=np.float64)
        late = self.first_late = np.asarray(self.first_late, dtype=np.float64)
        if f.ndim != 1 or d.shape != f.shape or late.shape != f.shape:
            raise ValueError(f"first, first_distance and first_late must be 1-D of one length, got "
                             f"{list(f.shape)}, {list(d.shape)}, {list(late.shape)}")
        rows = {}
        for k, r in self.rows.items():
            r = np.asarray(r, dtype=np.float64)
            if r.shape != f.shape:
                raise ValueError(f"row {k} has shape {list(r.shape)}, the first row {list(f.shape)}")
            rows[k] = r
        self.rows = rows
        for name, a in (("first", f), ("first_distance", d), ("first_late", late)) + tuple(
                (f"row {k}", r) for k, r in rows.items()):
            if np.isnan(a).any():
                raise ValueError(f"{name} holds NaN")
            if name != "first_late" and (a < 0).any():
                raise ValueError(f"{name} holds a negative cost")
        if not (self.kappa > 0 and np.isfinite(self.kappa)):
            raise ValueError(f"kappa must be finite and > 0, got {self.kappa}")


@message("assignment")
@dataclass(slots=True)
class Assignment:
    plan_id: int
    t_ref: float
    first: dict[str, str]  # robot -> its first (uncommitted) task
    next: dict[str, str]  # task -> the task the same robot does next
    tasks: TaskTable  # every task named in first/next (a list of TaskMsg is packed)
    activated: list[str]
    rest: list[str]  # robots with no work: go to (or stay at) the charger
    missing: list[str] = field(default_factory=list)  # agents left out (missed the row deadline)
    # robot -> the task the coordinator holds committed to it when it made this plan. An agent that has
    # started a task this map gives to another robot gives it up (two robots started it in a race, and
    # the coordinator took the other claim); a task merely planned for another robot it keeps.
    committed: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.tasks = _table(self.tasks)


def chain_from_links(robot: str, first: dict[str, str], nxt: dict[str, str]) -> list[str]:
    """Paper Algorithm 2: the robot's first task, then the task after it, and so on."""
    chain: list[str] = []
    t = first.get(robot)
    seen = set()
    while t is not None and t not in seen:
        chain.append(t)
        seen.add(t)
        t = nxt.get(t)
    return chain


@message("agent_report")
@dataclass(slots=True)
class AgentReport:
    """kind: started | picked | delivered | failed | conflict | released | idle | resting | state."""

    robot: str
    kind: str
    t: float  # world time
    pose: tuple[float, float]
    task: str | None = None
    plan_id: int = 0  # the assignment the agent is following
    availability: Availability | None = None
    detail: str = ""


@message("submit")
@dataclass(slots=True)
class SubmitTask:
    pickup: tuple[float, float]
    delivery: tuple[float, float]
    delivery_time: float
    relative: bool = False  # delivery_time is seconds from now (world time)
    load_time: float = 0.0
    unload_time: float = 0.0
    skills: list[str] = field(default_factory=list)
    id: str | None = None  # the coordinator names it if absent


@message("submit_reply")
@dataclass(slots=True)
class SubmitReply:
    accepted: bool
    task: str
    reason: str = ""
    code: str = ""
    robot: str | None = None
    planned: dict[str, float] = field(default_factory=dict)  # arrive_pickup, arrive_delivery, deliver, free


@message("status_query")
@dataclass(slots=True)
class StatusQuery:
    detail: bool = True


@message("status")
@dataclass(slots=True)
class StatusReply:
    t: float
    robots: dict[str, Any]
    tasks: dict[str, Any]
    last_plan: dict[str, Any]
    events: dict[str, int]
    utilisation: dict[str, Any]


@message("event")
@dataclass(slots=True)
class FleetEvent:
    t: float
    kind: str  # task_accepted, task_rejected, picked, delivered, late, task_failed, robot_failed,
    #            robot_joined, woken, rested, map_changed, plan, bad_message, conflict, released
    robot: str | None = None
    task: str | None = None
    detail: str = ""
    data: dict[str, Any] = field(default_factory=dict)
