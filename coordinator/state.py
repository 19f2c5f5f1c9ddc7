"""The coordinator's state machine: robots, tasks, planning rounds, reports. Pure: no Zenoh, no SQLite.

Every method takes the times it needs (`now` = fleet/world time, `wall` = monotonic wall seconds), so
the whole machine is driven by tests exactly as by the service. Outputs are collected, not sent:
`drain_events()` gives the FleetEvents to publish, `drain_dirty()` the task ids to persist.

A planning round (DESIGN §1, shared/msgs_fleet.py):

    rnd = st.begin_round(now, wall, speed)     # -> Round with .request (PlanRequest) or None
    st.add_rows(cost_rows, wall)               # per agent; stale/unknown/malformed rows -> error text
    if st.round_ready(wall): res = st.finish_round(now, wall)   # -> RoundResult (assignment, replies)

Open tasks are accepted/planned ones that no robot has started; committed tasks (started, picked) stay
with their robot, whose availability becomes (D_k, tD_k + tu_k). A submission is not accepted until a
verified plan includes it: `submit()` validates and queues it for the next round, whose result carries
the SubmitReply. A plan never drops an accepted task to admit a new one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from coordinator.records import (COMMITTED, OPEN, TERMINAL, Pending, RobotRec, TaskRec, TaskState, Trigger,
                                Utilisation)
from coordinator.solver import solve
from shared.costs import KAPPA, Problem, build_problem, subsequent_rows
from shared.maps import OccupancyMap, Rect
from shared.model import Fleet, Mode, Robot, RobotClass, Task, ValidationError
from shared.msgs_fleet import (AgentReport, Assignment, Availability, CostRows, FleetEvent, PlanRequest,
                               Register, SubmitReply, SubmitTask, TaskTable)
from shared.paths import oracle_for
from shared.plan import Plan, RejectCode, Rejection
from shared.verify import PlanRejected, verify

log = logging.getLogger("jitfleet.coordinator")

# Plan with this fraction of each robot's top speed. Measured on real local fleets (agent processes
# driving sim2d bodies; `picked` reports carry each leg to the pick-up, driven at full speed): over 21
# legs of stream.toml at world speeds 5 and 10 (1.2 and 0.9 m/s robots, shelves, avoidance) and paper.toml
# at 10 (0.22 m/s), grid distance / (leg time x top speed) was min 0.687, p10 0.76, median 0.91; at 0.8
# the slowest leg took 1.16x its planned time, at 0.7 1.02x (acceleration from rest is not in the plan).
DEFAULT_SPEED_FACTOR = 0.7


@dataclass(slots=True)
class Round:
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


class CoordinatorState:
    def __init__(self, omap: OccupancyMap | None = None, *, method: str = "lexicographic",
                 speed_factor: float = DEFAULT_SPEED_FACTOR, row_deadline: float = 0.5, tolerance: float = 1.0,
                 first_plan_id: int = 1, initial_delay: float | None = None, ewma_alpha: float = 0.3,
                 submit_timeout: float = 4.0, retry_limit: int = 3, overdue_grace: float = 10.0) -> None:
        self.map = omap
        self.map_version = omap.version if omap is not None else 0
        self._base_map = omap
        self.method = method
        self.speed_factor = speed_factor
        self.row_deadline = row_deadline
        self.tolerance = tolerance  # seconds: |actual - tD| above this is late (or early)
        self.next_plan_id = first_plan_id
        self.delay_wall = row_deadline * 0.5 if initial_delay is None else initial_delay  # EWMA
        self.alpha = ewma_alpha
        self.submit_timeout = submit_timeout
        self.retry_limit = retry_limit
        self.overdue_grace = overdue_grace  # fleet seconds after delivery_time + tolerance: no report = failed
        self.robots: dict[str, RobotRec] = {}
        self.tasks: dict[str, TaskRec] = {}
        self.pending: list[Pending] = []
        self.triggers: set[Trigger] = set()
        self.round: Round | None = None
        self.last_plan: dict[str, Any] = {}
        self.event_counts: dict[str, int] = {}
        self.util = Utilisation()
        self._events: list[FleetEvent] = []
        self._dirty: set[str] = set()
        self._task_seq = 0
        self._retries = 0
        self.stale_rows = 0
        self.discarded_rounds = 0
        self._verdict: tuple | None = None  # (plan, problem, verdict) of the last _solve

    # --- outputs -----------------------------------------------------------------------------
    def event(self, t: float, kind: str, robot: str | None = None, task: str | None = None, detail: str = "",
              **data) -> FleetEvent:
        ev = FleetEvent(t, kind, robot, task, detail, data)
        self._events.append(ev)
        self.event_counts[kind] = self.event_counts.get(kind, 0) + 1
        return ev

    def drain_events(self) -> list[FleetEvent]:
        out, self._events = self._events, []
        return out

    def drain_dirty(self) -> list[TaskRec]:
        out = [self.tasks[t] for t in sorted(self._dirty) if t in self.tasks]
        self._dirty.clear()
        return out

    def _set(self, rec: TaskRec, state: TaskState, **changes) -> None:
        rec.state = state
        for k, v in changes.items():
            setattr(rec, k, v)
        self._dirty.add(rec.task.id)

    def _trigger(self, why: Trigger) -> None:
        self.triggers.add(why)

    def _active(self, t: float) -> list[str]:
        return [r.id for r in self.robots.values() if r.active_at(t)]

    def _mark_util(self, now: float) -> None:
        """Bring the utilisation up to `now`, marking each unloading end passed since the last mark."""
        last = self.util.last
        if last is not None:
            for end in sorted({r.busy_until for r in self.robots.values() if last < r.busy_until <= now}):
                self.util.mark(end, self._active(end))
        self.util.mark(now, self._active(now))

    # --- restore from the ledger -------------------------------------------------------------------
    def restore(self, recs: list[TaskRec]) -> None:
        """Reload tasks after a restart: planned ones are open again; committed ones keep their robot."""
        for rec in recs:
            self.tasks[rec.task.id] = rec
            if rec.state == TaskState.PLANNED:
                rec.state, rec.robot = TaskState.ACCEPTED, None
            if rec.state in COMMITTED and rec.robot:
                r = self.robots.setdefault(rec.robot, RobotRec(rec.robot))
                r.committed = rec.task.id
                if rec.state == TaskState.PICKED:
                    r.loaded = rec.task.id
        if any(r.state in OPEN for r in self.tasks.values()):
            self._trigger(Trigger.STARTUP)

    def reconcile_absent(self, now: float) -> None:
        """After the start-up grace period: robots holding committed tasks that never came back failed."""
        for r in list(self.robots.values()):
            if not r.live and r.mode != Mode.FAILED and (r.committed or r.loaded):
                self.robot_lost(r.id, now, "did not come back after the coordinator restarted")

    # --- robots ------------------------------------------------------------------------------
    def on_alive(self, rid: str, alive: bool, now: float) -> None:
        """Liveliness: PUT (alive) or DELETE (lost -> failure handling)."""
        self._mark_util(now)
        r = self.robots.get(rid)
        if alive:
            if r is None:
                r = self.robots[rid] = RobotRec(rid)
            was = r.candidate
            rejoin = r.mode == Mode.FAILED
            if rejoin:
                r.mode, r.failed_reason = Mode.REST, ""  # a restarted agent rejoins as rest
            r.live, r.last_seen = True, now
            self._joined(r, was, now, rejoin)
        elif r is not None and r.live:
            self.robot_lost(rid, now, "its liveliness token vanished")

    def _joined(self, r: RobotRec, was: bool, now: float, rejoin: bool) -> None:
        if r.candidate and not was:
            detail = "restarted agent rejoins as rest" if rejoin else f"mode {r.mode.value}"
            self.event(now, "robot_joined", r.id, detail=detail)
            self._trigger(Trigger.ROBOT_JOINED)
        self._mark_util(now)

    def needs_register(self, rid: str) -> bool:
        r = self.robots.get(rid)
        return r is None or r.spec is None

    def on_register(self, reg: Register, now: float) -> str | None:
        """An agent's spec. Returns an error text for an invalid one."""
        try:
            Robot.from_dict({"id": reg.robot, "pose": list(reg.pose), "speed": reg.speed, "radius": reg.radius,
                             "skills": list(reg.skills), "mode": reg.mode})
        except ValidationError as e:
            return f"register from {reg.robot!r}: {e}"
        if reg.mode == Mode.FAILED.value:
            return f"register from {reg.robot!r}: mode must be active or rest"
        r = self.robots.get(reg.robot)
        if r is None:
            r = self.robots[reg.robot] = RobotRec(reg.robot)
        was = r.candidate
        first_spec = r.spec is None
        changed = first_spec or (r.spec.speed, r.spec.radius, sorted(r.spec.skills)) != \
            (reg.speed, reg.radius, sorted(reg.skills))
        r.spec = reg
        rejoin = r.mode == Mode.FAILED
        if rejoin:
            r.mode, r.failed_reason = Mode.REST, ""  # a restarted agent rejoins as rest
        elif first_spec:
            r.mode = Mode(reg.mode)
        if first_spec and not r.committed:
            r.pose = tuple(reg.pose)
        r.last_seen = now
        if was and changed:
            self._trigger(Trigger.ROBOT_JOINED)
        self._joined(r, was, now, rejoin)
        return None

    def robot_lost(self, rid: str, now: float, why: str) -> None:
        """Mark a robot failed: unloaded tasks back to open, a loaded one failed with the reason."""
        r = self.robots.get(rid)
        if r is None:
            return
        self._mark_util(now)
        r.live = False
        if r.mode == Mode.FAILED:
            return
        r.mode = Mode.FAILED
        r.failed_reason = why
        self.event(now, "robot_failed", rid, detail=why)
        for rec in self.tasks.values():
            if rec.robot != rid:
                continue
            if rec.state == TaskState.PICKED or rec.task.id == r.loaded:
                reason = f"robot {rid} failed with the item on board"
                self._set(rec, TaskState.FAILED, reason=reason, code="robot_failed")
                self.event(now, "task_failed", rid, rec.task.id, reason)
            elif rec.state in OPEN or rec.state == TaskState.STARTED:
                self._set(rec, TaskState.ACCEPTED, robot=None, planned={})
                self.event(now, "task_reopened", rid, rec.task.id, f"robot {rid} failed before loading it")
        r.committed = r.loaded = None
        r.chain = []
        r.reported = None
        if self.round is not None and rid in self.round.robots:
            self.round.lost.add(rid)
            self.round.expected.discard(rid)
        self._trigger(Trigger.ROBOT_LOST)
        self._mark_util(now)

    # --- agent reports ------------------------------------------------------------------------------
    def on_report(self, rep: AgentReport, now: float) -> str | None:
        self._mark_util(now)  # close the intervals up to now with the state before the report
        err = self._on_report(rep, now)
        self._mark_util(now)
        return err

    def _on_report(self, rep: AgentReport, now: float) -> str | None:
        r = self.robots.get(rep.robot)
        if r is None or r.spec is None:
            return f"report from unknown robot {rep.robot!r}"
        if r.mode == Mode.FAILED:
            return f"report from failed robot {rep.robot!r} (it must restart and register)"
        r.pose, r.last_seen, r.last_report = tuple(rep.pose), now, rep.kind
        if rep.availability is not None:
            r.reported = rep.availability
        rec = self.tasks.get(rep.task) if rep.task else None
        if rep.kind in ("started", "picked", "delivered") and rec is None:
            return f"{rep.robot} reported {rep.kind} for unknown task {rep.task!r}"
        if rep.kind == "started":
            return self._commit(r, rec, TaskState.STARTED, now)
        if rep.kind == "picked":
            err = self._commit(r, rec, TaskState.PICKED, now)
            if err is None:
                r.loaded = rec.task.id
                self.event(now, "picked", r.id, rec.task.id)
            return err
        if rep.kind == "delivered":
            if rec.robot not in (None, r.id) and rec.state in COMMITTED:
                return f"{r.id} reported delivering {rec.task.id}, committed to {rec.robot}"
            if rec.state in TERMINAL:
                return f"{r.id} reported delivering {rec.task.id}, already {rec.state.value}"
            t = rep.t
            off = t - rec.task.delivery_time
            late = off > self.tolerance
            self._set(rec, TaskState.LATE if late else TaskState.DELIVERED, robot=r.id, actual=t,
                      reason=f"delivered {off:.2f} s late" if late else "")
            self.event(now, "late" if late else "delivered", r.id, rec.task.id,
                       f"at {t:.2f} s ({off:+.2f} s vs {rec.task.delivery_time:g})", offset=round(off, 3))
            if r.committed == rec.task.id:
                r.committed = None
            if r.loaded == rec.task.id:
                r.loaded = None
            r.chain = [x for x in r.chain if x != rec.task.id]
            r.busy_until = max(r.busy_until, t + rec.task.unload_time)
            r.reported = Availability(tuple(rec.task.delivery), max(t, rec.task.delivery_time) +
                                      rec.task.unload_time, r.mode.value)
            if abs(off) > self.tolerance:
                self._trigger(Trigger.DELIVERY_OFF_PLAN)
            return None
        if rep.kind == "failed":
            if rec is None:
                return None  # the robot reports a failure of its own; liveliness decides about the robot
            if rec.state in TERMINAL:
                return f"{r.id} reported {rec.task.id} failed, already {rec.state.value}"
            reason = rep.detail or f"{r.id} reported the task failed"
            self._set(rec, TaskState.FAILED, robot=r.id, reason=reason, code="agent_failed")
            self.event(now, "task_failed", r.id, rec.task.id, reason)
            if r.committed == rec.task.id:
                r.committed = None
            if r.loaded == rec.task.id:
                r.loaded = None
            r.chain = [x for x in r.chain if x != rec.task.id]
            self._trigger(Trigger.CONFLICT)
            return None
        if rep.kind == "released":
            # The agent gave up a task it had started because the plan holds it committed to another
            # robot (both started it in a race; the other claim came first). Nothing changes here.
            self.event(now, "released", r.id, rep.task, rep.detail)
            if r.refused == rep.task:
                r.refused = None
            return None
        if rep.kind in ("conflict", "state", "idle", "resting"):
            claimed = rep.availability.committed if rep.availability is not None else None
            if rep.kind == "conflict":
                self.event(now, "conflict", r.id, claimed or rep.task, rep.detail or "agent contradicts the plan")
                self._trigger(Trigger.CONFLICT)
            if claimed and claimed != r.committed:
                crec = self.tasks.get(claimed)
                if crec is None:
                    return f"{r.id} claims unknown task {claimed!r}"
                if crec.state in TERMINAL:
                    return None  # already ended here (e.g. overdue): the agent gives it up by itself
                err = self._commit(r, crec, TaskState.STARTED if crec.state != TaskState.PICKED else crec.state, now)
                # A refused claim replans once: the agent repeats it in every state report, and a round per
                # report kept the fleet replanning back to back (20 agents on 2 cores then missed deadlines).
                if err is None or r.refused != claimed:
                    self._trigger(Trigger.CONFLICT)
                r.refused = claimed if err else None
                return err
            if rep.kind in ("idle", "resting") and r.committed:
                old = self.tasks.get(r.committed)
                if old is not None and old.state in COMMITTED:
                    self.event(now, "conflict", r.id, old.task.id, f"{r.id} is {rep.kind} but held {old.task.id}")
                    if old.state == TaskState.PICKED:
                        self._set(old, TaskState.FAILED, reason=f"{r.id} went {rep.kind} with the item on board",
                                  code="agent_failed")
                        self.event(now, "task_failed", r.id, old.task.id, old.reason)
                    else:
                        self._set(old, TaskState.ACCEPTED, robot=None, planned={})
                    r.committed = r.loaded = None
                    self._trigger(Trigger.CONFLICT)
            if rep.kind == "resting" and not r.committed and r.mode == Mode.ACTIVE:
                r.mode = Mode.REST
                self._mark_util(now)
            return None
        return f"{r.id}: unknown report kind {rep.kind!r}"

    def _commit(self, r: RobotRec, rec: TaskRec, state: TaskState, now: float) -> str | None:
        if rec.state in TERMINAL:
            return f"{r.id} reported {state.value} for {rec.task.id}, already {rec.state.value}"
        if rec.state in COMMITTED and rec.robot != r.id:
            self.event(now, "conflict", r.id, rec.task.id, f"{rec.task.id} is already committed to {rec.robot}")
            return f"{r.id} reported {state.value} for {rec.task.id}, committed to {rec.robot}"
        if rec.robot not in (None, r.id):  # planned for another robot: the agent is the source of truth
            other = self.robots.get(rec.robot)
            if other is not None:
                other.chain = [x for x in other.chain if x != rec.task.id]
            self._trigger(Trigger.CONFLICT)
        if r.committed and r.committed != rec.task.id:
            prev = self.tasks.get(r.committed)
            if prev is not None and prev.state in COMMITTED:
                return f"{r.id} reported {state.value} for {rec.task.id} while committed to {prev.task.id}"
        self._set(rec, state, robot=r.id)
        r.committed = rec.task.id
        r.chain = [x for x in r.chain if x != rec.task.id]
        if r.mode == Mode.REST:
            r.mode = Mode.ACTIVE
            self._mark_util(now)
        return None

    # --- overdue tasks -------------------------------------------------------------------------------
    def check_overdue(self, now: float) -> list[str]:
        """Fail every accepted task past delivery_time + tolerance + grace without a delivery report.

        Nothing stays silently stuck: a robot blocked on its way (or an agent that lost the task) would
        otherwise keep it "started" forever. Returns the ids failed; a replan follows.
        """
        out = []
        self._mark_util(now)
        for rec in self.tasks.values():
            if rec.state not in OPEN and rec.state not in COMMITTED:
                continue
            due = rec.task.delivery_time + self.tolerance + self.overdue_grace
            if now <= due:
                continue
            rid = rec.robot
            where = f" (robot {rid}, {rec.state.value})" if rid else f" ({rec.state.value})"
            reason = f"no delivery report by {due:.1f} s (delivery time {rec.task.delivery_time:g} s){where}"
            self._set(rec, TaskState.FAILED, reason=reason, code="overdue")
            self.event(now, "task_failed", rid, rec.task.id, reason)
            r = self.robots.get(rid) if rid else None
            if r is not None:
                if r.committed == rec.task.id:
                    r.committed = None
                if r.loaded == rec.task.id:
                    r.loaded = None
                r.chain = [x for x in r.chain if x != rec.task.id]
            out.append(rec.task.id)
        if out:
            self._trigger(Trigger.OVERDUE)
            self._mark_util(now)
        return out

    # --- map --------------------------------------------------------------------------------------
    def on_map(self, version: int, closures, now: float) -> str | None:
        if version <= self.map_version:
            return None
        if self._base_map is not None:
            try:
                rects = [Rect.from_list(c) for c in closures]
            except ValidationError as e:
                return f"map change {version}: {e}"
            self.map = self._base_map.with_closures(rects, version)
        self.map_version = version
        self.event(now, "map_changed", detail=f"version {version}, {len(closures)} closure(s)", version=version)
        self._trigger(Trigger.MAP_CHANGE)
        return None

    # --- task intake ------------------------------------------------------------------------------
    def new_task_id(self) -> str:
        while True:
            self._task_seq += 1
            tid = f"T{self._task_seq}"
            if tid not in self.tasks and all(p.task.id != tid for p in self.pending):
                return tid

    def submit(self, msg: SubmitTask, now: float, wall: float, token: Any) -> SubmitReply | None:
        """Validate a submission; a reply now (invalid, duplicate), or None: it waits for the next plan."""
        tid = msg.id or self.new_task_id()
        t_abs = now + msg.delivery_time if msg.relative else msg.delivery_time
        try:
            task = Task.from_dict({"id": tid, "pickup": list(msg.pickup), "delivery": list(msg.delivery),
                                   "delivery_time": t_abs, "load_time": msg.load_time,
                                   "unload_time": msg.unload_time, "skills": list(msg.skills)}, now=now)
        except ValidationError as e:
            return SubmitReply(False, tid, str(e), "invalid")
        old = self.tasks.get(tid)
        if old is not None or any(p.task.id == tid for p in self.pending):
            if old is not None and old.task == task and old.state not in (TaskState.REJECTED,):
                return self.reply_for(old)  # an identical retry: the same answer again
            state = old.state.value if old is not None else "pending"
            return SubmitReply(False, tid, f"task id {tid!r} already exists (state {state})", "duplicate_id")
        if self.map is not None:
            for p, what in ((task.pickup, "pick-up"), (task.delivery, "delivery")):
                try:
                    self.map.check_point(p, what)
                except ValidationError as e:
                    rej = Rejection(tid, RejectCode.UNREACHABLE, str(e))
                    self._reject(task, rej, now)
                    return self.reply_for(self.tasks[tid])
        self.pending.append(Pending(task, token, wall))
        self._trigger(Trigger.NEW_TASK)
        return None

    def expire_pending(self, wall: float) -> list[tuple[Any, SubmitReply]]:
        """Submissions that waited too long for a plan (no round could start) are answered 'busy'."""
        out, keep = [], []
        for p in self.pending:
            if wall - p.wall > self.submit_timeout:
                out.append((p.token, SubmitReply(False, p.task.id, "the coordinator could not plan it within "
                                                 f"{self.submit_timeout:g} s; try again", "busy")))
            else:
                keep.append(p)
        self.pending = keep
        return out

    def reply_for(self, rec: TaskRec) -> SubmitReply:
        if rec.state == TaskState.REJECTED:
            return SubmitReply(False, rec.task.id, rec.reason, rec.code)
        return SubmitReply(True, rec.task.id, rec.reason, rec.code, rec.robot, dict(rec.planned))

    def _reject(self, task: Task, rej: Rejection, now: float, code: str | None = None) -> None:
        code = code or rej.code.value
        self.tasks[task.id] = TaskRec(task, TaskState.REJECTED, rej.robot, reason=rej.reason, code=code,
                                      accepted_at=now)
        self._dirty.add(task.id)
        self.event(now, "task_rejected", rej.robot, task.id, rej.reason, code=code)

    # --- planning rounds ---------------------------------------------------------------------------
    def t_ref(self, now: float, speed: float) -> float:
        """The reference time of a plan started now: now + the expected planning delay in world time."""
        return now + self.delay_wall * (speed if speed > 0 else 1.0)

    def candidates(self) -> list[RobotRec]:
        return [r for r in sorted(self.robots.values(), key=lambda r: r.id) if r.candidate]

    def availability(self, r: RobotRec, t_ref: float) -> Availability:
        if r.committed and r.committed in self.tasks:
            t = self.tasks[r.committed].task
            return Availability(tuple(t.delivery), max(t.finish_time, t_ref), Mode.ACTIVE.value, t.id)
        pose, t = r.pose, t_ref
        if r.reported is not None and r.reported.committed is None:
            pose, t = tuple(r.reported.pose), max(t_ref, r.reported.time)
        return Availability(pose, t, r.mode.value if r.mode != Mode.FAILED else Mode.REST.value, None)

    @staticmethod
    def shards(classes: dict[str, RobotClass], m: int) -> dict[str, list[int]]:
        """Each class's subsequent rows 0..m-1 dealt round-robin among that class's agents (sorted ids)."""
        by_class: dict[RobotClass, list[str]] = {}
        for rid in sorted(classes):
            by_class.setdefault(classes[rid], []).append(rid)
        out = {rid: [] for rid in classes}
        for agents in by_class.values():
            for k in range(m):
                out[agents[k % len(agents)]].append(k)
        return out

    def wants_round(self) -> bool:
        return self.round is None and bool(self.triggers or self.pending)

    def begin_round(self, now: float, wall: float, speed: float = 1.0) -> Round | None:
        if not self.wants_round():
            return None
        t_ref = self.t_ref(now, speed)
        pending, self.pending = self.pending, []
        tasks = [rec.task for rec in self.tasks.values() if rec.state in OPEN] + [p.task for p in pending]
        cands = self.candidates()
        avail = {r.id: self.availability(r, t_ref) for r in cands}
        robots = {r.id: Robot(r.id, tuple(avail[r.id].pose), r.spec.speed, r.spec.radius,
                              frozenset(r.spec.skills), Mode(avail[r.id].mode), avail[r.id].time)
                  for r in cands}
        shards = self.shards({r.id: r.robot_class() for r in cands}, len(tasks))
        pid = self.next_plan_id
        self.next_plan_id += 1
        req = PlanRequest(pid, t_ref, self.row_deadline, self.map_version, self.speed_factor,
                          TaskTable.of(tasks), avail, shards)
        self.round = Round(pid, req, tasks, robots, set(robots), {}, pending, wall, wall + self.row_deadline,
                           set(self.triggers))
        self.triggers.clear()
        return self.round

    def add_rows(self, rows: CostRows, wall: float) -> str | None:
        """Rows from one agent. Returns an error text for stale, unexpected or malformed rows."""
        rnd = self.round
        if rnd is None or rows.plan_id != rnd.plan_id:
            self.stale_rows += 1
            cur = rnd.plan_id if rnd else "none"
            return f"rows from {rows.robot} for stale plan {rows.plan_id} (current {cur})"
        if rows.robot not in rnd.robots:
            return f"rows from {rows.robot!r}, which is not a candidate of plan {rnd.plan_id}"
        if rows.robot in rnd.lost:
            return f"rows from {rows.robot}, which failed during plan {rnd.plan_id}"
        m = len(rnd.tasks)
        if len(rows.first) != m or len(rows.first_distance) != m or len(rows.first_late) != m:
            return f"rows from {rows.robot} for plan {rnd.plan_id}: first row has {len(rows.first)} entries, need {m}"
        want = set(rnd.request.shards.get(rows.robot, []))
        for k, row in rows.rows.items():
            if k not in want:
                return f"rows from {rows.robot} for plan {rnd.plan_id}: row {k} is not in its shard"
            if len(row) != m:
                return f"rows from {rows.robot} for plan {rnd.plan_id}: row {k} has {len(row)} entries, need {m}"
        if rows.map_version != rnd.request.map_version:
            return (f"rows from {rows.robot} for map version {rows.map_version}, plan {rnd.plan_id} is for "
                    f"{rnd.request.map_version}: left out")
        rnd.rows[rows.robot] = rows
        return None

    def round_ready(self, wall: float) -> bool:
        rnd = self.round
        return rnd is not None and (rnd.expected <= set(rnd.rows) or wall >= rnd.deadline_wall)

    def assemble(self, rnd: Round) -> tuple[Problem, list[str], int]:
        """The Problem from the received rows; agents without rows are left out, missing shard rows local."""
        included = [rid for rid in rnd.robots if rid in rnd.rows and rid not in rnd.lost]
        missing = sorted(rid for rid in rnd.robots if rid not in rnd.rows and rid not in rnd.lost)
        robots = [rnd.robots[rid] for rid in included]
        tasks = rnd.tasks
        m = len(tasks)
        first = np.empty((len(robots), m))
        dist = np.empty((len(robots), m))
        late = np.empty((len(robots), m))
        for i, rid in enumerate(included):
            cr = rnd.rows[rid]
            f = np.asarray(cr.first, dtype=float).reshape(m)
            first[i] = np.where(f >= cr.kappa, KAPPA, f)
            dist[i] = np.asarray(cr.first_distance, dtype=float).reshape(m)
            late[i] = np.asarray(cr.first_late, dtype=float).reshape(m)
        fleet = Fleet(robots)
        oracles = [oracle_for(self.map, c.radius) for c in fleet.classes]
        local = 0
        subs = []
        for ci, c in enumerate(fleet.classes):
            sub = np.full((m, m), np.nan)
            for rid, cr in rnd.rows.items():
                r = rnd.robots.get(rid)
                if r is None or r.robot_class != c:
                    continue
                for k, row in cr.rows.items():
                    v = np.asarray(row, dtype=float)
                    sub[k] = np.where(np.isfinite(v) & (v >= cr.kappa), KAPPA, v)
            todo = [k for k in range(m) if np.isnan(sub[k, 0])] if m else []
            if todo:
                sub[todo] = subsequent_rows(c, tasks, todo, oracles[ci], self.speed_factor, KAPPA)
                local += len(todo)
            subs.append(sub)
        problem = Problem(robots, tasks, first, subs, KAPPA, rnd.request.t_ref, self.speed_factor, dist, late,
                          oracles)
        return problem, missing, local

    def _local_problem(self, rnd: Round, robots: list[Robot]) -> Problem:
        return build_problem(robots, rnd.tasks, rnd.request.t_ref, self.map, self.speed_factor)

    def _solve(self, problem: Problem, rnd: Round) -> Plan:
        """Solve and verify once; the verdict (its times) is kept for _apply, which needs the same walk."""
        try:
            plan = solve(problem, self.method, check=False)
            verdict = verify(plan, problem)
            if not verdict.ok:
                raise PlanRejected(verdict)
            self._verdict = (plan, problem, verdict)
            return plan
        except PlanRejected as e:
            log.warning("plan %d from agents' rows failed verification (%s); recomputing every row locally",
                        rnd.plan_id, e)
            return solve(self._local_problem(rnd, problem.robots), self.method)

    def _verified(self, plan: Plan, problem: Problem):
        """The verifier's verdict on (plan, problem): the one _solve kept if it is for these, else a new walk."""
        kept, self._verdict = self._verdict, None
        if kept is not None and kept[0] is plan and kept[1] is problem:
            return kept[2]
        return verify(plan, problem)

    def _stale(self, rnd: Round, plan: Plan) -> str:
        """Why the plan no longer fits the state (tasks committed or closed meanwhile), or ''."""
        pending = {p.task.id for p in rnd.pending}
        for t in rnd.tasks:
            if t.id in pending:
                continue
            rec = self.tasks.get(t.id)
            if rec is None or rec.state in OPEN:
                continue
            if rec.state in COMMITTED:
                chain = plan.chains.get(rec.robot, [])
                if chain and chain[0] == t.id:
                    continue  # the robot started its own first task: splice it off
            return f"{t.id} became {rec.state.value} ({rec.robot}) during the round"
        return ""

    def finish_round(self, now: float, wall: float) -> RoundResult:
        rnd = self.round
        assert rnd is not None
        rows_ms = (wall - rnd.started_wall) * 1e3
        result = RoundResult(rnd.plan_id, None, None, [], rows_ms=rows_ms)
        try:
            problem, missing, local = self.assemble(rnd)
            result.missing, result.local_rows = missing, local
            plan, problem = self._protect_accepted(self._solve(problem, rnd), problem, rnd)
        except Exception as e:  # a bug or an inconsistent input must not lose the submissions
            log.exception("plan %d failed", rnd.plan_id)
            result.error = f"planning failed: {e}"
            self.round = None
            for p in rnd.pending:
                result.replies.append((p.token, SubmitReply(False, p.task.id, f"internal error: {e}", "internal")))
            self.event(now, "plan", detail=result.error, plan_id=rnd.plan_id, error=True)
            return result
        result.solve_ms = plan.solve_ms
        stale = self._stale(rnd, plan)
        if stale:
            self.round = None
            self.discarded_rounds += 1
            self.pending = rnd.pending + self.pending  # decided by the next round
            self._trigger(Trigger.STALE_PLAN)
            result.discarded, result.error = True, f"plan {rnd.plan_id} discarded: {stale}"
            log.info(result.error)
            return result
        result.plan = plan
        result.assignment = self._apply(plan, problem, rnd, missing, now, result, wall)
        alpha = self.alpha
        elapsed = wall - rnd.started_wall + plan.solve_ms / 1e3
        self.delay_wall = (1 - alpha) * self.delay_wall + alpha * elapsed
        self.last_plan = {"id": rnd.plan_id, "t_ref": rnd.request.t_ref, "tasks": len(rnd.tasks),
                          "robots_used": plan.robots_used, "missing": missing, "solve_ms": round(plan.solve_ms, 3),
                          "rows_ms": round(rows_ms, 3), "local_rows": local,
                          "rejected": len([r for r in plan.rejected if r.task not in result.deferred]),
                          "deferred": list(result.deferred),
                          "triggers": sorted(t.value for t in rnd.triggers), "method": plan.method,
                          "candidates": len(rnd.robots), "expected_delay_s": round(self.delay_wall, 4)}
        self.round = None
        return result

    def _protect_accepted(self, plan: Plan, problem: Problem, rnd: Round) -> tuple[Plan, Problem]:
        """Never drop an accepted task to admit a new one: if the plan does, admit new ones one by one."""
        pending = [p.task.id for p in rnd.pending]
        rejected = {r.task for r in plan.rejected}
        dropped = rejected - set(pending)
        if not pending or not dropped or not (set(pending) - rejected):
            return plan, problem
        base_cols = [j for j, t in enumerate(problem.tasks) if t.id not in set(pending)]
        sub = _subproblem(problem, base_cols)
        best_plan, best_problem = self._solve(sub, rnd), sub
        floor = {r.task for r in best_plan.rejected}
        cols = list(base_cols)
        index = {t.id: j for j, t in enumerate(problem.tasks)}
        for tid in pending:
            trial_cols = cols + [index[tid]]
            trial = _subproblem(problem, trial_cols)
            tp = self._solve(trial, rnd)
            if not ({r.task for r in tp.rejected} - {tid}) - floor and tid not in {r.task for r in tp.rejected}:
                cols, best_plan, best_problem = trial_cols, tp, trial
        kept = {problem.tasks[j].id for j in cols}
        extra = [Rejection(tid, RejectCode.FLEET_BUSY,
                           "accepting it would make already accepted task(s) "
                           f"{', '.join(sorted(dropped))} impossible") for tid in pending if tid not in kept]
        best_plan.rejected = list(best_plan.rejected) + extra
        return best_plan, best_problem

    def _may_serve(self, rid: str, task: Task) -> bool:
        r = self.robots.get(rid)
        return r is not None and r.candidate and r.spec is not None and task.skills <= frozenset(r.spec.skills)

    def _defer(self, p: Pending, missing: list[str], wall: float | None) -> bool:
        """Keep an undecided submission for the next round when agents that could serve it were missing."""
        if not missing or p.retries >= self.retry_limit:
            return False
        if wall is not None and wall - p.wall >= self.submit_timeout:
            return False
        if not any(self._may_serve(rid, p.task) for rid in missing):
            return False
        p.retries += 1
        self.pending.append(p)
        self._trigger(Trigger.RETRY)
        log.info("submission %s deferred to the next round (%d/%d): agents %s missing", p.task.id, p.retries,
                 self.retry_limit, ", ".join(missing))
        return True

    def _apply(self, plan: Plan, problem: Problem, rnd: Round, missing: list[str], now: float,
               result: RoundResult, wall: float | None = None) -> Assignment:
        times = self._verified(plan, problem).times
        self._mark_util(now)
        pending = {p.task.id: p for p in rnd.pending}
        rej = {r.task: r for r in plan.rejected}
        robot_of = plan.robot_of()
        deferred: list[str] = []
        retry = False  # some accepted task could not be decided because agents were missing
        for t in rnd.tasks:
            planned = {k: round(getattr(times[t.id], k), 3) for k in ("arrive_pickup", "arrive_delivery",
                                                                     "deliver", "free")} if t.id in times else {}
            if t.id in pending:
                p = pending[t.id]
                if t.id not in robot_of and self._defer(p, missing, wall):
                    deferred.append(t.id)
                    result.deferred.append(t.id)
                    continue  # maybe rejected only because agents were missing: decided by the next round
                if not problem.robots:
                    why = ("no robot is available (none registered and live)" if not missing else
                           f"no agent answered in time (missing: {', '.join(missing)})")
                    self._reject(t, Rejection(t.id, RejectCode.INFEASIBLE, why), now, code="no_robots")
                    result.replies.append((p.token, self.reply_for(self.tasks[t.id])))
                    continue
                if t.id in robot_of:
                    self.tasks[t.id] = TaskRec(t, TaskState.PLANNED, robot_of[t.id], planned, accepted_at=now,
                                               plan_id=rnd.plan_id)
                    self._dirty.add(t.id)
                    self.event(now, "task_accepted", robot_of[t.id], t.id,
                               f"planned for {robot_of[t.id]}, deliver at {t.delivery_time:g}", planned=planned)
                else:
                    r = rej.get(t.id) or Rejection(t.id, RejectCode.INFEASIBLE, "no plan could include it")
                    self._reject(t, r, now)
                result.replies.append((p.token, self.reply_for(self.tasks[t.id])))
                continue
            rec = self.tasks[t.id]
            if rec.state in COMMITTED:  # started its own first task meanwhile: spliced off below
                rec.planned = planned or rec.planned
                self._dirty.add(t.id)
                continue
            if t.id in robot_of:
                self._set(rec, TaskState.PLANNED, robot=robot_of[t.id], planned=planned, plan_id=rnd.plan_id,
                          reason="")
            else:
                r = rej.get(t.id)
                reason = r.reason if r else "no plan could include it"
                if missing and (self._retries < self.retry_limit or
                                  any(self._may_serve(rid, t) for rid in missing)):
                    # Maybe only because agents were missing (late, or their rows were for another map
                    # version; even all of them): keep it accepted. Retried at once a few times; after
                    # that the next trigger replans it, and check_overdue ends it if no plan ever can.
                    # An accepted task is never failed just because its robots answered late.
                    self._set(rec, TaskState.ACCEPTED, robot=None, planned={})
                    retry = True
                elif not problem.robots:  # no robot at all (e.g. just after a restart): wait for one
                    self._set(rec, TaskState.ACCEPTED, robot=None, planned={}, reason="waiting for a robot")
                else:
                    self._set(rec, TaskState.FAILED, robot=None, planned={}, code=r.code.value if r else "infeasible",
                              reason=f"no longer feasible: {reason}")
                    self.event(now, "task_failed", None, t.id, rec.reason)
        if retry and self._retries < self.retry_limit:
            self._retries += 1  # one retry round per round, however many tasks it kept
            self._trigger(Trigger.RETRY)
        if not missing:
            self._retries = 0
        # Robots: chains, modes.
        first, nxt = {}, {}
        for rid, rr in self.robots.items():
            if rid in rnd.robots and rid not in missing:
                rr.chain = []
        for rid, chain in plan.chains.items():
            rr = self.robots[rid]
            chain = [x for x in chain if self.tasks[x].state in OPEN]  # splice off the committed head
            rr.chain = list(chain)
            if chain:
                first[rid] = chain[0]
                for a, b in zip(chain, chain[1:]):
                    nxt[a] = b
            if rr.mode == Mode.REST:
                rr.mode = Mode.ACTIVE
                self.event(now, "woken", rid, detail=f"plan {rnd.plan_id}")
        rest = []
        for rid in plan.rest:
            rr = self.robots.get(rid)
            if rr is None or rid in missing or not rr.candidate:
                continue
            rest.append(rid)
            if rr.mode == Mode.ACTIVE and not rr.committed:
                rr.mode = Mode.REST
                self.event(now, "rested", rid, detail=f"plan {rnd.plan_id}")
        self._mark_util(now)
        named = set(first.values()) | set(nxt) | set(nxt.values())
        n_rej = len([r for r in plan.rejected if r.task not in deferred])
        more = f", {len(deferred)} deferred to the next round" if deferred else ""
        msgs = TaskTable.of([t for t in rnd.tasks if t.id in named])
        self.event(now, "plan", detail=f"plan {rnd.plan_id}: {len(rnd.tasks)} open task(s), "
                   f"{plan.robots_used} robot(s), {n_rej} rejected{more}, missing {missing or 'none'}",
                   plan_id=rnd.plan_id, robots_used=plan.robots_used, missing=missing, deferred=deferred,
                   solve_ms=round(plan.solve_ms, 3), rows_ms=round(result.rows_ms, 3))
        committed = {}  # what the ledger holds committed, and to whom: the winner of a raced start
        for rid, rr in self.robots.items():
            rec = self.tasks.get(rr.committed) if rr.committed else None
            if rec is not None and rec.state in COMMITTED and rec.robot == rid:
                committed[rid] = rec.task.id
        return Assignment(rnd.plan_id, rnd.request.t_ref, first, nxt, msgs,
                          [r for r in plan.activated if r in first], sorted(rest), missing, committed)

    # --- status ------------------------------------------------------------------------------------
    def status(self, now: float) -> dict[str, Any]:
        counts: dict[str, int] = {}
        for rec in self.tasks.values():
            counts[rec.state.value] = counts.get(rec.state.value, 0) + 1
        robots = {}
        for rid, r in sorted(self.robots.items()):
            robots[rid] = r.status()
            robots[rid]["working"] = r.active_at(now)  # counted active in the utilisation (RUF) now
        return {"t": now, "robots": robots,
                "tasks": {tid: rec.status() for tid, rec in self.tasks.items()},
                "last_plan": dict(self.last_plan, discarded_rounds=self.discarded_rounds,
                                  stale_rows=self.stale_rows, pending=len(self.pending),
                                  in_flight=self.round.plan_id if self.round else None),
                "events": dict(sorted(self.event_counts.items())),
                "utilisation": self._utilisation(now), "task_counts": counts}

    def _utilisation(self, now: float) -> dict[str, Any]:
        self._mark_util(now)
        return self.util.summary(now)


def _subproblem(p: Problem, cols: list[int]) -> Problem:
    """The same robots with a subset of the tasks (columns)."""
    ix = np.asarray(cols, dtype=np.int64)
    sub = [s[np.ix_(ix, ix)] for s in p.subsequent]
    return Problem(p.robots, [p.tasks[j] for j in cols], p.first[:, ix], sub, p.kappa, p.now, p.speed_factor,
                   None if p.first_distance is None else p.first_distance[:, ix],
                   None if p.first_late is None else p.first_late[:, ix], p.oracles)
