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

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from typing import Any

import numpy as np

from shared.model import Mode, Point, Task
from shared.spec import RobotSpec
from shared.wire import Floats, message, plain


class ReportKind(StrEnum):
    """What an agent reports (`AgentReport.kind`)."""

    STARTED = "started"  # it set off to a task's pick-up: the task is committed to it
    PICKED = "picked"  # loaded at the pick-up
    DELIVERED = "delivered"  # unloaded at the delivery point (detail carries `actual=<world time>`)
    FAILED = "failed"  # it gave a task up (detail: why)
    CONFLICT = "conflict"  # an assignment contradicts what it has committed to
    RELEASED = "released"  # it gave up a started task that the coordinator holds for another robot
    IDLE = "idle"  # no work
    RESTING = "resting"  # at (or going to) its charger
    STATE = "state"  # periodic: pose and availability only


class EventKind(StrEnum):
    """What the coordinator tells the fleet's observers (`FleetEvent.kind`)."""

    TASK_ACCEPTED = "task_accepted"
    TASK_REJECTED = "task_rejected"
    TASK_REOPENED = "task_reopened"  # a robot was lost before it loaded the item: planned again
    TASK_FAILED = "task_failed"
    PICKED = "picked"
    DELIVERED = "delivered"
    LATE = "late"
    ROBOT_JOINED = "robot_joined"
    ROBOT_FAILED = "robot_failed"
    WOKEN = "woken"
    RESTED = "rested"
    MAP_CHANGED = "map_changed"
    PLAN = "plan"
    BAD_MESSAGE = "bad_message"
    CONFLICT = "conflict"
    RELEASED = "released"
    TASK_CANCELLED = "task_cancelled"  # an operator cancelled it before its pick-up
    ROBOT_DECOMMISSIONED = "robot_decommissioned"  # an operator took it out of service: it takes no work
    ROBOT_RECOMMISSIONED = "robot_recommissioned"
    ROBOT_CLEARED = "robot_cleared"  # a failed robot's body was removed (by a person), and the robot forgotten
    ROAD_CLOSED = "road_closed"
    ROAD_OPENED = "road_opened"
    CONTROL_REFUSED = "control_refused"  # an operator's control request was refused (detail: why)
    RECONCILED = "reconciled"  # a record corrected from an agent's journal (a report the coordinator missed)
    ROBOT_UNREACHABLE = "robot_unreachable"  # its token vanished: not heard, not (yet) dead (docs/design.md §4)
    ROBOT_REACHABLE = "robot_reachable"  # an unreachable robot's token is back (planned once it reports)


class ReplyCode(StrEnum):
    """Why a submission was answered as it was (`SubmitReply.code`), and a task record's outcome code."""

    NONE = ""  # accepted, nothing to add
    MISSING_SKILL = "missing_skill"  # no robot in the fleet has the skills
    UNREACHABLE = "unreachable"  # pick-up or delivery cannot be reached by any robot with the skills
    TOO_LATE = "too_late"  # even the best-placed robot would arrive after the delivery time
    FLEET_BUSY = "fleet_busy"  # feasible alone, but the robots that could do it are needed elsewhere
    INFEASIBLE = "infeasible"  # the supplied cost matrices allow no robot to do it
    NO_ROBOTS = "no_robots"  # no robot is registered and live
    INVALID = "invalid"  # the submission breaks the task model's rules (the reason names the field)
    DUPLICATE_ID = "duplicate_id"  # another task holds that id
    BUSY = "busy"  # no plan could decide it in time: try again
    NOT_READY = "not_ready"  # the coordinator has no fleet clock yet
    SHUTDOWN = "shutdown"  # the coordinator is stopping
    INTERNAL = "internal"  # the planner failed: a bug, logged
    ROBOT_FAILED = "robot_failed"  # accepted, then its robot failed with the item on board
    AGENT_FAILED = "agent_failed"  # accepted, then its agent reported that it failed
    OVERDUE = "overdue"  # accepted, and no delivery report came by its delivery time plus grace
    CANCELLED = "cancelled"  # accepted, then cancelled by an operator before its pick-up


def _finite(what: str, *values: float) -> None:
    """ValueError (a WireError on decode) unless every value is a finite number."""
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite, got {', '.join(repr(v) for v in values)}")


def _enum(cls: type[Enum], v: Any, what: str) -> Any:
    try:
        return cls(v)
    except ValueError:
        raise ValueError(f"{what} {v!r} is not one of {[m.value for m in cls]}") from None


@message("task")
@dataclass(slots=True)
class TaskMsg:
    """One task as a message (a submission's or a scenario's); `TaskTable` packs many."""

    id: str
    pickup: tuple[float, float]
    delivery: tuple[float, float]
    delivery_time: float
    load_time: float = 0.0
    unload_time: float = 0.0
    skills: list[str] = field(default_factory=list)

    @classmethod
    def of(cls, t: Task) -> TaskMsg:
        """The message form of a Task."""
        return cls(t.id, t.pickup, t.delivery, t.delivery_time, t.load_time, t.unload_time, sorted(t.skills))

    def task(self) -> Task:
        """The Task it describes."""
        return Task(self.id, (self.pickup[0], self.pickup[1]), (self.delivery[0], self.delivery[1]),
                    self.delivery_time, self.load_time, self.unload_time, frozenset(self.skills))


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
        for k in self.skills:
            if not 0 <= k < m:
                raise ValueError(f"skills for row {k}, but there are {m} task(s)")

    @classmethod
    def of(cls, tasks: Iterable[Task | TaskMsg]) -> TaskTable:
        """From Tasks or TaskMsgs (both have the same field names)."""
        tasks = list(tasks)
        vals = np.array([(t.pickup[0], t.pickup[1], t.delivery[0], t.delivery[1], t.delivery_time, t.load_time,
                          t.unload_time) for t in tasks], dtype=np.float64).reshape(len(tasks), len(TASK_COLUMNS))
        return cls([t.id for t in tasks], vals, {j: sorted(t.skills) for j, t in enumerate(tasks) if t.skills})

    def __len__(self) -> int:
        return len(self.ids)

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, TaskTable) and self.ids == other.ids and self.skills == other.skills
                and np.array_equal(self.values, other.values))

    def task(self, j: int) -> Task:
        """Task j of the table."""
        px, py, dx, dy, td, tl, tu = self.values[j].tolist()
        return Task(self.ids[j], (px, py), (dx, dy), td, tl, tu, frozenset(self.skills.get(j, ())))

    def tasks(self) -> list[Task]:
        """Every task of the table, in row order."""
        rows = self.values.tolist()
        sk = self.skills
        return [Task(i, (r[0], r[1]), (r[2], r[3]), r[4], r[5], r[6], frozenset(sk[j]) if j in sk else frozenset())
                for j, (i, r) in enumerate(zip(self.ids, rows))]

    def key(self, j: int) -> tuple[Any, ...]:
        """What makes task j the same task for costing: its row and its skills."""
        return (self.ids[j], *self.values[j].tolist(), tuple(self.skills.get(j, ())))


def _table(tasks: TaskTable | Iterable[Task | TaskMsg]) -> TaskTable:
    return tasks if isinstance(tasks, TaskTable) else TaskTable.of(tasks)


@message("register")
@dataclass(slots=True)
class Register:
    """An agent's spec, published when it starts and whenever the coordinator asks (Hello).

    Attributes:
        spec: the robot (shared/spec.py), validated on decode; its pose is the spawn pose.
        pid: the agent's process id (for the operator's view).
    """

    spec: RobotSpec
    pid: int = 0

    @property
    def robot(self) -> str:
        """The robot's id."""
        return self.spec.id


@message("hello")
@dataclass(slots=True)
class Hello:
    """Coordinator -> agents on keys.plan_request when it starts: agents answer with Register."""

    coordinator: str
    t: float

    def __post_init__(self) -> None:
        _finite("hello t", self.t)


@message("availability")
@dataclass(slots=True)
class Availability:
    """Where and from when a robot is free (world time), and the task it is committed to, if any."""

    pose: Point  # where the robot is free
    time: float  # from when (world time)
    mode: Mode  # active | rest
    committed: str | None = None  # the task it is committed to, if any

    def __post_init__(self) -> None:
        self.mode = _enum(Mode, self.mode, "mode")
        _finite("availability pose and time", *self.pose, self.time)


@message("plan_request")
@dataclass(slots=True)
class PlanRequest:
    """A planning round's request to every agent: the open tasks and the candidates' availability, with
    each agent's shard of its class's subsequent rows (module docstring, step 1)."""

    plan_id: int
    t_ref: float  # reference world time the plan is made for
    deadline_s: float  # wall seconds from sending within which rows must arrive
    map_version: int
    speed_factor: float
    tasks: TaskTable  # the open (uncommitted) tasks, column order of every row (a list of TaskMsg is packed)
    robots: dict[str, Availability]  # candidate robots (active and rest)
    shards: dict[str, list[int]]  # robot -> indices k of its class's subsequent rows it computes
    coordinator: str = ""  # the sending coordinator's id (its Hello's): agents answer only their coordinator

    def __post_init__(self) -> None:
        _finite("plan request t_ref, deadline_s, speed_factor", self.t_ref, self.deadline_s, self.speed_factor)
        if not (self.deadline_s > 0 and 0 < self.speed_factor <= 1):
            raise ValueError(f"plan request deadline_s must be > 0 and speed_factor in (0, 1], got "
                             f"{self.deadline_s!r}, {self.speed_factor!r}")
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
    seq: int = 0  # this agent's rows messages, 1, 2, ... (0: not counted): a gap is a message lost on the bus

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
        if not (math.isfinite(self.compute_ms) and self.compute_ms >= 0):
            raise ValueError(f"compute_ms must be finite and >= 0, got {self.compute_ms}")


@message("assignment")
@dataclass(slots=True)
class Assignment:
    """A verified plan as links (first task of each robot, next task after each task): each agent builds its
    own chain from it (module docstring, step 3)."""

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
    # robot -> a task it has started but must give up before loading (cancelled, or its robot decommissioned)
    release: dict[str, str] = field(default_factory=dict)
    coordinator: str = ""  # the publishing coordinator's id (its Hello's): agents obey only their coordinator

    def __post_init__(self) -> None:
        _finite("assignment t_ref", self.t_ref)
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
    """What an agent did or is doing (`ReportKind`), at world time `t`, with its availability."""

    robot: str
    kind: ReportKind
    t: float  # world time
    pose: tuple[float, float]
    task: str | None = None
    plan_id: int = 0  # the assignment the agent is following
    availability: Availability | None = None
    detail: str = ""
    replay: bool = False  # re-sent from the agent's journal (robot_agent/journal.py), not new
    due: float | None = None  # replays: the task's delivery time as the agent had it (tells reused ids apart)

    def __post_init__(self) -> None:
        self.kind = _enum(ReportKind, self.kind, "report kind")
        _finite("report t and pose", self.t, *self.pose)
        if self.t < 0:
            raise ValueError(f"report t must be >= 0 (world or Unix time), got {self.t!r}")
        if self.due is not None:
            _finite("report due", self.due)


@message("submit")
@dataclass(slots=True)
class SubmitTask:
    """A task submission (client -> coordinator's tasks queryable); points in m, times in fleet seconds."""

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
    """The answer to a submission: accepted (with its robot and planned times) or not, with a code and a
    reason a person understands."""

    accepted: bool
    task: str
    reason: str = ""
    code: ReplyCode = ReplyCode.NONE
    robot: str | None = None
    planned: dict[str, float] = field(default_factory=dict)  # arrive_pickup, arrive_delivery, deliver, free

    def __post_init__(self) -> None:
        self.code = _enum(ReplyCode, self.code, "reply code")


@dataclass(slots=True)
class RobotStatus:
    """One robot as the coordinator sees it (world seconds, metres)."""

    mode: Mode
    live: bool  # its liveliness token is present
    pose: Point  # last reported
    current: str | None = None  # the committed task
    loaded: str | None = None  # the task whose item is on board
    chain: list[str] = field(default_factory=list)  # planned, uncommitted tasks in order
    last_seen: float | None = None  # fleet time of the last message from its agent
    last_report: str = ""  # the kind of that message
    speed: float | None = None  # from its spec; None until it registered
    radius: float | None = None
    skills: list[str] = field(default_factory=list)
    failed_reason: str = ""
    working: bool = False  # counted active in the utilisation (RUF) now
    decommissioned: bool = False  # taken out of service by an operator: planned for no task
    distance: float = 0.0  # metres driven, from its reported poses
    unreachable_since: float | None = None  # fleet time its token vanished; None while reachable (or failed)
    in_doubt_until: float | None = None  # unreachable: when it is declared failed if it does not come back

    def __post_init__(self) -> None:
        self.mode = _enum(Mode, self.mode, "mode")


@dataclass(slots=True)
class TaskStatus:
    """One task's record (world seconds, metres)."""

    state: str  # accepted | planned | started | picked | delivered | late | failed | rejected | cancelled
    robot: str | None
    delivery_time: float
    pickup: Point
    delivery: Point
    skills: list[str] = field(default_factory=list)
    planned: dict[str, float] = field(default_factory=dict)  # arrive_pickup, arrive_delivery, deliver, free
    actual: float | None = None  # actual delivery time
    reason: str = ""
    code: ReplyCode = ReplyCode.NONE
    plan_id: int = 0

    def __post_init__(self) -> None:
        self.code = _enum(ReplyCode, self.code, "task code")


@dataclass(slots=True)
class ClockStatus:
    """Which clock the coordinator runs on."""

    source: str  # world | wall
    synced: bool  # it has heard the clock
    speed: float  # world seconds per wall second (0 in lockstep)


@dataclass(slots=True)
class PlanStatus:
    """The last planning round's figures (all None/empty before the first plan), and the round counters."""

    id: int | None = None
    t_ref: float | None = None  # the world time it planned for
    tasks: int = 0  # open tasks in it
    robots_used: int = 0
    missing: list[str] = field(default_factory=list)  # agents whose rows missed the deadline
    solve_ms: float | None = None
    rows_ms: float | None = None  # wall ms from request to the last rows
    local_rows: int = 0  # rows the coordinator computed itself
    rejected: int = 0
    deferred: list[str] = field(default_factory=list)
    triggers: list[str] = field(default_factory=list)
    method: str = ""
    candidates: int = 0
    expected_delay_s: float | None = None
    finish_ms: float | None = None
    discarded_rounds: int = 0
    stale_rows: int = 0
    pending: int = 0  # submissions waiting for a plan
    in_flight: int | None = None  # the plan id of the round in flight
    clock: ClockStatus | None = None
    ledger: str = ""
    refresh: str = ""  # what checks the repairs: "background" (a child), "inline" or "none" (coordinator/rounds.py)
    refreshes: int = 0  # background full solves finished
    refreshes_adopted: int = 0  # ... that beat their round's plan, each planned again from in a new round


@dataclass(slots=True)
class UtilisationStatus:
    """Time spent with n robots active (the paper's RUF(n)) and active time per robot, world seconds."""

    since: float | None = None
    seconds: float = 0.0
    active_now: int = 0
    seconds_by_active: dict[str, float] = field(default_factory=dict)
    fraction_by_active: dict[str, float] = field(default_factory=dict)
    robot_active_seconds: dict[str, float] = field(default_factory=dict)
    mean_active: float = 0.0


@message("status_query")
@dataclass(slots=True)
class StatusQuery:
    """Ask the coordinator for its status."""

    detail: bool = True


@message("status")
@dataclass(slots=True)
class StatusReply:
    """The coordinator's whole view at fleet time `t`; `to_dict()` gives it as plain JSON-ready data."""

    t: float
    robots: dict[str, RobotStatus]
    tasks: dict[str, TaskStatus]
    last_plan: PlanStatus
    events: dict[str, int]  # count of each event kind so far
    utilisation: UtilisationStatus
    task_counts: dict[str, int] = field(default_factory=dict)  # tasks per state

    def to_dict(self) -> dict[str, Any]:
        """Plain data (enums as their values, points as lists), the shape `jitfleet status --json` prints."""
        out: dict[str, Any] = plain(self)
        return out


@message("event")
@dataclass(slots=True)
class FleetEvent:
    """Something that happened in the fleet (`EventKind`), at fleet time `t`."""

    t: float
    kind: EventKind
    robot: str | None = None
    task: str | None = None
    detail: str = ""
    data: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.kind = _enum(EventKind, self.kind, "event kind")


@message("agent_status")
@dataclass(slots=True)
class AgentStatus:
    """An agent's own status reply (keys.agent_status(robot))."""

    robot: str
    mode: Mode  # active | rest
    phase: str  # what its executor is doing (robot_agent.executor.Phase value)
    t: float  # world time
    pose: Point
    task: str | None = None  # the committed task
    loaded: bool = False
    chain: list[str] = field(default_factory=list)  # committed task first, then the planned ones
    plan_id: int = 0
    map_version: int = 0
    world: bool = True  # drives a body in sim2d (False: integrates its own kinematic body)
    pid: int = 0
    delivered: int = 0
    plans_seen: int = 0
    rows_sent: int = 0
    coordinator: str = ""  # the coordinator it follows (the id of the last Hello; "" before any)
    ignored: int = 0  # plan requests and assignments it ignored because another coordinator sent them
    bad_messages: dict[str, int] = field(default_factory=dict)  # key -> messages on it the agent could not use

    def __post_init__(self) -> None:
        self.mode = _enum(Mode, self.mode, "mode")


class ControlAction(StrEnum):
    """What an operator's `ControlRequest` asks the coordinator (keys.control)."""

    CANCEL = "cancel"  # target: a task id. Before its pick-up only: a loaded item is always delivered
    DECOMMISSION = "decommission"  # target: a robot id. Its unloaded tasks are replanned; it takes no work
    RECOMMISSION = "recommission"  # target: a robot id. It takes work again
    CLEAR = "clear"  # target: a failed robot. Its body is removed from the world and the robot forgotten
    CLOSE_ROAD = "close_road"  # rect [x0, y0, x1, y1]; target: an optional road id
    OPEN_ROAD = "open_road"  # target: a road id


class ControlCode(StrEnum):
    """Why a control request was refused (`ControlResult.code`); empty when it was done."""

    NONE = ""
    NOT_FOUND = "not_found"  # no such task, robot or road
    PICKED = "picked"  # cancel: the item is on board; it is delivered
    ENDED = "ended"  # cancel: the task has ended already
    PENDING = "pending"  # cancel: the submission is still being decided; try again
    ALREADY = "already"  # decommission/recommission: it is so already
    NOT_FAILED = "not_failed"  # clear: only a failed robot's body can be cleared
    INVALID = "invalid"  # the request itself is malformed (the reason names the field)
    WORLD = "world"  # the world refused or did not answer


@message("control")
@dataclass(slots=True)
class ControlRequest:
    """An operator's request to the coordinator (`ControlAction`); answered with a `ControlResult`."""

    action: ControlAction
    target: str = ""
    rect: list[float] = field(default_factory=list)  # close_road: [x0, y0, x1, y1] metres

    def __post_init__(self) -> None:
        self.action = _enum(ControlAction, self.action, "control action")


@message("control_result")
@dataclass(slots=True)
class ControlResult:
    """The answer to a ControlRequest: done (`ok`) or refused with a code and a reason a person understands."""

    ok: bool
    action: ControlAction
    target: str
    reason: str = ""
    code: ControlCode = ControlCode.NONE
    t: float = 0.0  # fleet time
    detail: dict[str, Any] = field(default_factory=dict)  # e.g. the tasks replanned, a road's map version

    def __post_init__(self) -> None:
        self.action = _enum(ControlAction, self.action, "control action")
        self.code = _enum(ControlCode, self.code, "control code")
