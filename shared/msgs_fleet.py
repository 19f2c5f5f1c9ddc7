"""The fleet protocol between coordinator, agents and clients (keys in shared/keys.py).

Planning round (coordinator -> agents -> coordinator -> agents):
  1. `PlanRequest` on keys.plan_request: plan id, reference time, the open tasks, every candidate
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
from typing import Any

from shared.model import Robot, Task
from shared.wire import message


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
    tasks: list[TaskMsg]  # the open (uncommitted) tasks, column order of every row
    robots: dict[str, Availability]  # candidate robots (active and rest)
    shards: dict[str, list[int]]  # robot -> indices k of its class's subsequent rows it computes


@message("cost_rows")
@dataclass(slots=True)
class CostRows:
    plan_id: int
    robot: str
    map_version: int
    first: list[float]  # cost of each task as this robot's first task (d1, or kappa)
    first_distance: list[float]  # raw d1 (inf = unreachable), for rejection reasons
    first_late: list[float]  # seconds late if done first (<= 0: on time)
    rows: dict[int, list[float]]  # k -> this class's subsequent row C^s[k, :] (d2, kappa or inf)
    kappa: float
    compute_ms: float


@message("assignment")
@dataclass(slots=True)
class Assignment:
    plan_id: int
    t_ref: float
    first: dict[str, str]  # robot -> its first (uncommitted) task
    next: dict[str, str]  # task -> the task the same robot does next
    tasks: list[TaskMsg]  # every task named in first/next
    activated: list[str]
    rest: list[str]  # robots with no work: go to (or stay at) the charger
    missing: list[str] = field(default_factory=list)  # agents left out (missed the row deadline)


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
    """kind: started | picked | delivered | failed | conflict | idle | resting | state."""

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
    #            robot_joined, woken, rested, map_changed, plan, bad_message, conflict
    robot: str | None = None
    task: str | None = None
    detail: str = ""
    data: dict[str, Any] = field(default_factory=dict)
