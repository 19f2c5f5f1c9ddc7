"""The coordinator's state machine: robots, tasks, planning rounds, reports. Pure: no Zenoh, no SQLite.

Every method takes the times it needs, so the whole machine is driven by tests exactly as by the service:
`now` is fleet time (world seconds: the world's clock, which may run faster than wall time, e.g. at
speed 10), `wall` is monotonic wall seconds (row deadlines, submission time-outs, the planning delay).
Outputs are collected, not sent: `drain_events()` gives the FleetEvents to publish, `drain_dirty()` the
task records to persist.

A planning round (DESIGN §1, shared/msgs_fleet.py):

    rnd = st.begin_round(now, wall, speed)     # -> Round with .request (PlanRequest) or None
    st.add_rows(cost_rows, wall)               # per agent; stale/unknown/malformed rows -> error text
    if st.round_ready(wall): res = st.finish_round(now, wall)   # -> RoundResult (assignment, replies)

Open tasks are accepted/planned ones that no robot has started; committed tasks (started, picked) stay
with their robot, whose availability becomes (D_k, tD_k + tu_k). A submission is not accepted until a
verified plan includes it: `submit()` validates and queues it for the next round, whose result carries
the SubmitReply. A plan never drops an accepted task to admit a new one.

CoordinatorState is a facade over three pieces that share one Outbox (events, triggers) and one Settings:
the Registry (coordinator/registry.py: robots, liveness, utilisation), the TaskBook
(coordinator/taskbook.py: tasks, submissions, reports), and the Rounds (coordinator/rounds.py: planning
rounds; rows to Problem in coordinator/assembly.py), which read the other two. The facade owns the map
and glues what spans pieces (a lost robot).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Generic, TypeVar, cast

from coordinator import controls
from coordinator.assembly import assemble
from coordinator.outbox import Outbox
from coordinator.records import Pending, RobotRec, Round, RoundResult, Settings, TaskRec, Trigger, Utilisation
from coordinator.registry import Registry
from coordinator.rounds import Rounds
from coordinator.taskbook import TaskBook
from shared.costs import Problem
from shared.errors import ValidationError
from shared.maps import OccupancyMap, Rect
from shared.model import Mode, RobotClass
from shared.msgs_fleet import (
    AgentReport,
    Availability,
    ControlResult,
    CostRows,
    EventKind,
    FleetEvent,
    PlanStatus,
    Register,
    StatusReply,
    SubmitReply,
    SubmitTask,
    UtilisationStatus,
)

__all__ = ["DEFAULT_SPEED_FACTOR", "CoordinatorState", "RoundResult"]  # the record types: coordinator/records.py

# Plan with this fraction of each robot's top speed. Measured on real local fleets (agent processes
# driving sim2d bodies; `picked` reports carry each leg to the pick-up, driven at full speed): over 21
# legs of stream.toml at world speeds 5 and 10 (1.2 and 0.9 m/s robots, shelves, avoidance) and paper.toml
# at 10 (0.22 m/s), grid distance / (leg time x top speed) was min 0.687, p10 0.76, median 0.91; at 0.8
# the slowest leg took 1.16x its planned time, at 0.7 1.02x (acceleration from rest is not in the plan).
DEFAULT_SPEED_FACTOR = 0.7

T = TypeVar("T")


class _Via(Generic[T]):
    """A facade attribute that lives on one of its pieces, under the same name: read and written through."""

    def __init__(self, piece: str, name: str | None = None) -> None:
        self.piece = piece
        self.name = name or ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = self.name or name

    def __get__(self, obj: object, owner: type | None = None) -> T:
        return cast(T, getattr(getattr(obj, self.piece), self.name))

    def __set__(self, obj: object, value: T) -> None:
        setattr(getattr(obj, self.piece), self.name, value)


class CoordinatorState:
    """The service's one state object (see the module docstring); times as there: `now` world, `wall` wall s."""

    # Tunables (Settings), each also a keyword argument.
    method: _Via[str] = _Via("cfg")
    speed_factor: _Via[float] = _Via("cfg")
    row_deadline: _Via[float] = _Via("cfg")  # wall seconds
    tolerance: _Via[float] = _Via("cfg")  # world seconds: |actual - tD| above this is late (or early)
    alpha: _Via[float] = _Via("cfg")
    submit_timeout: _Via[float] = _Via("cfg")  # wall seconds
    retry_limit: _Via[int] = _Via("cfg")
    overdue_grace: _Via[float] = _Via("cfg")  # world seconds after delivery_time + tolerance: no report = failed
    horizon: _Via[float] = _Via("cfg")  # world seconds: delivery times further ahead are refused
    # The pieces' state.
    robots: _Via[dict[str, RobotRec]] = _Via("registry")
    util: _Via[Utilisation] = _Via("registry")
    tasks: _Via[dict[str, TaskRec]] = _Via("book")
    pending: _Via[list[Pending]] = _Via("book")
    _dirty: _Via[set[str]] = _Via("book", "dirty")
    triggers: _Via[set[Trigger]] = _Via("out")
    event_counts: _Via[dict[str, int]] = _Via("out", "counts")
    round: _Via[Round | None] = _Via("rounds")
    next_plan_id: _Via[int] = _Via("rounds")
    delay_wall: _Via[float] = _Via("rounds")  # EWMA of the planning delay, wall seconds
    last_plan: _Via[dict[str, Any]] = _Via("rounds")
    stale_rows: _Via[int] = _Via("rounds")
    discarded_rounds: _Via[int] = _Via("rounds")

    def __init__(self, omap: OccupancyMap | None = None, *, method: str = "lexicographic",
                 speed_factor: float = DEFAULT_SPEED_FACTOR, row_deadline: float = 0.5, tolerance: float = 1.0,
                 first_plan_id: int = 1, initial_delay: float | None = None, ewma_alpha: float = 0.3,
                 submit_timeout: float = 4.0, retry_limit: int = 3, overdue_grace: float = 10.0,
                 horizon: float = 3600.0, require_heard: bool = False) -> None:
        self.map = omap
        self.map_version = omap.version if omap is not None else 0
        self._base_map = omap
        self.cfg = Settings(method, speed_factor, row_deadline, tolerance, ewma_alpha, submit_timeout, retry_limit,
                            overdue_grace, horizon)
        self.out = Outbox()
        self.registry = Registry(self.out)
        self.registry.require_heard = require_heard  # plan a robot only once it has reported (the service)
        self.grace_over = False  # set by reconcile_absent: plan even if some robot the ledger names is silent
        self.book = TaskBook(self.cfg, self.registry, self.out)
        self.rounds = Rounds(self.cfg, self.registry, self.book, self.out, first_plan_id, initial_delay)

    # --- outputs -----------------------------------------------------------------------------
    def event(self, t: float, kind: EventKind, robot: str | None = None, task: str | None = None, detail: str = "",
              **data: Any) -> FleetEvent:
        """Record a FleetEvent at world time `t` (published with the next drain)."""
        return self.out.event(t, kind, robot, task, detail, **data)

    def drain_events(self) -> list[FleetEvent]:
        return self.out.drain()

    def drain_dirty(self) -> list[TaskRec]:
        """The task records changed since the last drain: the ones to persist."""
        return self.book.drain_dirty()

    def _trigger(self, why: Trigger) -> None:
        self.out.trigger(why)

    # --- restore from the ledger -------------------------------------------------------------------
    def restore(self, recs: list[TaskRec]) -> None:
        """Reload tasks after a restart: planned ones are open again; committed ones keep their robot."""
        self.book.restore(recs)

    def settled(self) -> bool:
        """After a restart: every robot the ledger names has reported (replayed its journal) since start."""
        return self.registry.settled()

    def reconcile_absent(self, now: float) -> None:
        """After the start-up grace period: robots holding committed tasks that never came back failed."""
        self.grace_over = True
        for rid in self.registry.absent_holding_work():
            self.robot_unreachable(rid, now, "not heard from since the coordinator restarted")

    # --- robots ------------------------------------------------------------------------------
    def on_alive(self, rid: str, alive: bool, now: float) -> None:
        """Liveliness: PUT (alive) or DELETE (lost -> failure handling)."""
        if self.registry.on_alive(rid, alive, now):
            r = self.registry.robots[rid]
            if r.spec is None and r.committed is None and r.loaded is None:
                r.live = False  # a token that never registered and holds nothing: gone, nothing to fail
                return
            self.robot_unreachable(rid, now, "its liveliness token vanished")

    def robot_unreachable(self, rid: str, now: float, why: str) -> None:
        """Unreachable is not dead (docs/design.md §4): not planned, its unloaded tasks reassigned now, its
        on-board task in doubt until its delivery time + grace; declared failed then (`check_unreachable`),
        unless it comes back, when its own report decides."""
        r = self.registry.robots.get(rid)
        if r is None or r.mode == Mode.FAILED:
            return
        self.registry.mark_util(now)
        r.live = False
        r.heard = not self.registry.require_heard
        r.unreachable_since = now
        until = self.book.robot_unreachable(r, now)
        r.in_doubt_until = until if until is not None else now + self.cfg.overdue_grace
        self.out.event(now, EventKind.ROBOT_UNREACHABLE, rid, detail=f"{why}; declared failed at "
                       f"{r.in_doubt_until:.2f} s unless it comes back")
        self.rounds.robot_lost(rid)
        self.out.trigger(Trigger.ROBOT_LOST)
        self.registry.mark_util(now)

    def check_unreachable(self, now: float) -> list[str]:
        """Unreachable robots whose doubt ran out are failed now (their body an obstacle). Returns them."""
        out = []
        for r in list(self.registry.robots.values()):
            if r.unreachable_since is not None and not r.live and r.in_doubt_until is not None \
                    and now > r.in_doubt_until:
                since = r.unreachable_since
                r.unreachable_since = r.in_doubt_until = None
                self.robot_lost(r.id, now, f"unreachable since {since:.2f} s and not back in time")
                out.append(r.id)
        return out

    def needs_register(self, rid: str) -> bool:
        return self.registry.needs_register(rid)

    def on_register(self, reg: Register, now: float) -> str | None:
        """An agent's spec. Returns an error text for an invalid one."""
        return self.registry.on_register(reg, now)

    def robot_lost(self, rid: str, now: float, why: str) -> None:
        """Mark a robot failed: unloaded tasks back to open, a loaded one failed with the reason."""
        r = self.registry.fail(rid, now, why)
        if r is None:
            return
        self.registry.releases.pop(rid, None)
        self.book.robot_failed(r, now)
        r.forget_work()
        self.book.fail_blocked(now, self.map)  # its body stands where it failed: tasks there cannot be done
        self.rounds.robot_lost(rid)
        self.out.trigger(Trigger.ROBOT_LOST)
        self.registry.mark_util(now)

    def candidates(self) -> list[RobotRec]:
        return self.registry.candidates()

    def availability(self, r: RobotRec, t_ref: float) -> Availability:
        """Where and from when (world seconds) `r` is free for a plan at `t_ref`."""
        return self.registry.availability(r, t_ref, self.book.task_of(r.committed))

    # --- agent reports and overdue tasks -------------------------------------------------------------
    def on_report(self, rep: AgentReport, now: float) -> str | None:
        """An agent's report; an error text if it contradicts what the coordinator holds."""
        return self.book.on_report(rep, now)

    def check_overdue(self, now: float) -> list[str]:
        """Fail every accepted task past delivery_time + tolerance + grace without a delivery report."""
        return self.book.check_overdue(now)

    # --- map --------------------------------------------------------------------------------------
    def on_map(self, version: int, closures: Sequence[Any], now: float) -> str | None:
        """A map change (the full current set of closures); older versions are ignored. Error text if bad."""
        if version <= self.map_version:
            return None
        if self._base_map is not None:
            try:
                rects = [Rect.from_list(c) for c in closures]
            except ValidationError as e:
                return f"map change {version}: {e}"
            self.map = self._base_map.with_closures(rects, version)
        self.map_version = version
        self.out.event(now, EventKind.MAP_CHANGED, detail=f"version {version}, {len(closures)} closure(s)",
                       version=version)
        self.out.trigger(Trigger.MAP_CHANGE)
        return None

    # --- task intake ------------------------------------------------------------------------------
    def new_task_id(self) -> str:
        return self.book.new_task_id()

    def submit(self, msg: SubmitTask, now: float, wall: float, token: Any) -> SubmitReply | None:
        """Validate a submission; a reply now (invalid, duplicate), or None: it waits for the next plan."""
        return self.book.submit(msg, now, wall, token, self.map, self.round.pending if self.round else ())

    def expire_pending(self, wall: float) -> list[tuple[Any, SubmitReply]]:
        """Submissions that waited too long for a plan (no round could start) are answered 'busy'."""
        return self.book.expire_pending(wall)

    def reply_for(self, rec: TaskRec) -> SubmitReply:
        return self.book.reply_for(rec)

    # --- planning rounds ---------------------------------------------------------------------------
    def t_ref(self, now: float, speed: float) -> float:
        """The reference time of a plan started now: now + the expected planning delay in world time."""
        return self.rounds.t_ref(now, speed)

    @staticmethod
    def shards(classes: dict[str, RobotClass], m: int) -> dict[str, list[int]]:
        """Each class's subsequent rows 0..m-1 dealt round-robin among that class's agents (sorted ids)."""
        return Rounds.shards(classes, m)

    def wants_round(self) -> bool:
        return self.rounds.wants_round()

    def begin_round(self, now: float, wall: float, speed: float = 1.0) -> Round | None:
        """Start a round if one is wanted; `speed` is world seconds per wall second. After a restart, none
        until every robot the ledger names has replayed its journal (`settled`) or the grace period ended."""
        if not (self.grace_over or self.settled()):
            return None
        return self.rounds.begin_round(now, wall, speed, self.map_version)

    def add_rows(self, rows: CostRows, wall: float) -> str | None:
        """Rows from one agent. Returns an error text for stale, unexpected or malformed rows."""
        return self.rounds.add_rows(rows, wall)

    def round_ready(self, wall: float) -> bool:
        return self.rounds.round_ready(wall)

    def assemble(self, rnd: Round) -> tuple[Problem, list[str], int]:
        """The Problem from the received rows; agents without rows are left out, missing shard rows local."""
        return assemble(rnd, self.map, self.cfg.speed_factor)

    def finish_round(self, now: float, wall: float) -> RoundResult:
        return self.rounds.finish_round(now, wall, self.map)

    def poll_refresh(self) -> bool:
        """Take a finished background full solve (rounds.py): True if it beat its round's plan (a round is wanted)."""
        return self.rounds.poll_refresh()

    # --- an operator's controls (coordinator/controls.py) -------------------------------------------
    def cancel(self, tid: str, now: float) -> ControlResult:
        """Cancel a task before its pick-up; refused (with a code) once it is loaded or ended."""
        return controls.cancel(tid, now, self.book, self.registry, self.out,
                               self.round.pending if self.round else [])

    def decommission(self, rid: str, now: float) -> ControlResult:
        """Take a robot out of service: its unloaded tasks are replanned, it takes no work."""
        return controls.decommission(rid, now, self.book, self.registry, self.out)

    def recommission(self, rid: str, now: float) -> ControlResult:
        return controls.recommission(rid, now, self.registry, self.out)

    def clear(self, rid: str, now: float) -> ControlResult:
        """Forget a failed robot whose body a person removed."""
        return controls.clear(rid, now, self.registry, self.out)

    # --- status ------------------------------------------------------------------------------------
    def status(self, now: float) -> StatusReply:
        """Everything the status query answers: robots, tasks, the last plan, event counts, utilisation."""
        counts: dict[str, int] = {}
        for rec in self.tasks.values():
            counts[rec.state.value] = counts.get(rec.state.value, 0) + 1
        robots = {rid: r.status(now) for rid, r in sorted(self.robots.items())}
        rounds = self.rounds
        plan = PlanStatus(**self.last_plan, discarded_rounds=self.discarded_rounds, stale_rows=self.stale_rows,
                          pending=len(self.pending), in_flight=self.round.plan_id if self.round else None,
                          refresh=rounds.refresh_mode(), refreshes=rounds.refreshes,
                          refreshes_adopted=rounds.refreshes_adopted)
        return StatusReply(now, robots, {tid: rec.status() for tid, rec in self.tasks.items()}, plan,
                           dict(sorted(self.event_counts.items())), self._utilisation(now), counts)

    def _utilisation(self, now: float) -> UtilisationStatus:
        self.registry.mark_util(now)
        return self.registry.util.summary(now)
