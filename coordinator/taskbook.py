"""The task book: every task the coordinator knows, submissions waiting for a plan, and agents' reports.

`now` is fleet (world) seconds, `wall` monotonic wall seconds. Tasks changed since the last
`drain_dirty()` are the ones to persist. Reports move tasks through their states (TaskState) and update
the reporting robot's record (committed, loaded, chain, pose); the robots themselves are the registry's.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from coordinator.outbox import Outbox
from coordinator.records import (
    COMMITTED,
    OPEN,
    PRESUMED,
    TERMINAL,
    Pending,
    RobotRec,
    Settings,
    TaskRec,
    TaskState,
    Trigger,
    as_point,
)
from coordinator.registry import Registry
from shared.errors import ValidationError
from shared.maps import OccupancyMap
from shared.model import Mode, Task
from shared.msgs_fleet import AgentReport, Availability, EventKind, ReplyCode, SubmitReply, SubmitTask
from shared.paths import FieldCache, GridPaths
from shared.plan import RejectCode, Rejection

__all__ = ["TaskBook", "station_name"]

BLOCKED = "unreachable"  # the code of a task failed because a failed robot's body blocks its point


def station_name(omap: OccupancyMap | None, p: tuple[float, float]) -> str:
    """'station K0 (x, y)' for a point on (within 0.3 m of) a named station of `omap`, else '(x, y)'."""
    where = f"({p[0]:g}, {p[1]:g})"
    if omap is not None:
        for kind, named in omap.stations.items():
            for name, q in named.items():
                if (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 <= 0.09:
                    return f"{kind} station {name} {where}"
    return where


class TaskBook:
    """Tasks by id (`tasks`, in acceptance order) and `pending` submissions, oldest first."""

    def __init__(self, cfg: Settings, registry: Registry, out: Outbox) -> None:
        self.cfg = cfg
        self.registry = registry
        self.out = out
        self.tasks: dict[str, TaskRec] = {}
        self.pending: list[Pending] = []
        self.dirty: set[str] = set()  # ids of tasks changed since the last drain_dirty()
        self._task_seq = 0

    # --- records -----------------------------------------------------------------------------------------
    def change(self, rec: TaskRec, state: TaskState, **changes: Any) -> None:
        """Set `rec`'s state and other fields; it is persisted with the next drain."""
        rec.state = state
        for k, v in changes.items():
            setattr(rec, k, v)
        self.dirty.add(rec.task.id)

    def drain_dirty(self) -> list[TaskRec]:
        """The records changed since the last drain, by id."""
        out = [self.tasks[t] for t in sorted(self.dirty) if t in self.tasks]
        self.dirty.clear()
        return out

    def accept(self, task: Task, robot: str, planned: dict[str, float], now: float, plan_id: int) -> TaskRec:
        """A submission the plan `plan_id` gives to `robot` (planned times in world seconds)."""
        rec = self.tasks[task.id] = TaskRec(task, TaskState.PLANNED, robot, planned, accepted_at=now,
                                            plan_id=plan_id)
        self.dirty.add(task.id)
        self.out.event(now, EventKind.TASK_ACCEPTED, robot, task.id,
                       f"planned for {robot}, deliver at {task.delivery_time:g}", planned=planned)
        return rec

    def reject(self, task: Task, rej: Rejection, now: float, code: str | None = None) -> None:
        """Record `task` as rejected (a task_rejected event); `code` overrides the rejection's."""
        code = code or rej.code.value
        self.tasks[task.id] = TaskRec(task, TaskState.REJECTED, rej.robot, reason=rej.reason, code=code,
                                      accepted_at=now)
        self.dirty.add(task.id)
        self.out.event(now, EventKind.TASK_REJECTED, rej.robot, task.id, rej.reason, code=code)

    def reply_for(self, rec: TaskRec) -> SubmitReply:
        """The submitter's answer for a decided task."""
        if rec.state == TaskState.REJECTED:
            return SubmitReply(False, rec.task.id, rec.reason, ReplyCode(rec.code))
        return SubmitReply(True, rec.task.id, rec.reason, ReplyCode(rec.code), rec.robot, dict(rec.planned))

    def open_tasks(self) -> list[Task]:
        """Accepted or planned tasks that no robot has started, in acceptance order."""
        return [rec.task for rec in self.tasks.values() if rec.state in OPEN]

    def task_of(self, tid: str | None) -> Task | None:
        """The task `tid`, if known."""
        rec = self.tasks.get(tid) if tid else None
        return rec.task if rec is not None else None

    def held(self) -> dict[str, str]:
        """Robot -> the task committed to it, as the book holds it (the winner of a raced start)."""
        out: dict[str, str] = {}
        for rid, rr in self.registry.robots.items():
            rec = self.tasks.get(rr.committed) if rr.committed else None
            if rec is not None and rec.state in COMMITTED and rec.robot == rid:
                out[rid] = rec.task.id
        return out

    # --- restart and robot failure ---------------------------------------------------------------------
    def restore(self, recs: list[TaskRec]) -> None:
        """Reload tasks after a restart: planned ones are open again; committed ones keep their robot."""
        for rec in recs:
            self.tasks[rec.task.id] = rec
            if rec.robot and (rec.state in OPEN or rec.state in COMMITTED):
                self.registry.expected.add(rec.robot)
            if rec.state == TaskState.PLANNED:
                rec.state, rec.robot = TaskState.ACCEPTED, None
            if rec.state in COMMITTED and rec.robot:
                r = self.registry.ensure(rec.robot)
                r.committed = rec.task.id
                if rec.state == TaskState.PICKED:
                    r.loaded = rec.task.id
        if any(r.state in OPEN for r in self.tasks.values()):
            self.out.trigger(Trigger.STARTUP)

    def robot_unreachable(self, r: RobotRec, now: float) -> float | None:
        """`r` is not heard from: its tasks not on board are open again at once (someone else does them; the
        agent drops them too when it finds its link down); the one on board stays its, in doubt. Returns the
        fleet time the doubt ends (that task's delivery time + tolerance + grace), None if nothing is on board."""
        rid, until = r.id, None
        for rec in self.tasks.values():
            if rec.robot != rid:
                continue
            if rec.state == TaskState.PICKED or rec.task.id == r.loaded:
                until = rec.task.delivery_time + self.cfg.tolerance + self.cfg.overdue_grace
                self.out.event(now, EventKind.ROBOT_UNREACHABLE, rid, rec.task.id,
                               f"{rec.task.id} on board of unreachable {rid}: in doubt until {until:.2f} s")
            elif rec.state in OPEN or rec.state == TaskState.STARTED:
                self.change(rec, TaskState.ACCEPTED, robot=None, planned={})
                rec.lost_from = rid
                self.out.event(now, EventKind.TASK_REOPENED, rid, rec.task.id,
                               f"robot {rid} unreachable before loading it")
        if r.committed and r.committed != r.loaded:
            r.committed = None
        r.chain = []
        return until

    # --- failed bodies block points ------------------------------------------------------------------------
    def blocked(self, task: Task, omap: OccupancyMap | None, points: tuple[str, ...] = ("pick-up", "delivery")) -> str:
        """Why `task`'s pick-up or delivery (those of `points`) cannot be reached because a failed robot's body
        stands on it (its footprint plus the widest registered robot's), naming the station; "" if not."""
        bodies = [r for r in self.registry.robots.values() if r.mode == Mode.FAILED and r.spec is not None]
        if not bodies:
            return ""
        widest = max((r.spec.radius for r in self.registry.robots.values() if r.spec is not None), default=0.3)
        for p, what in ((task.pickup, "pick-up"), (task.delivery, "delivery")):
            if what not in points:
                continue
            for r in bodies:
                assert r.spec is not None
                d = ((p[0] - r.pose[0]) ** 2 + (p[1] - r.pose[1]) ** 2) ** 0.5
                if d < r.spec.radius + widest + 0.05:
                    return (f"{what} {station_name(omap, p)} is blocked by failed robot {r.id}'s body at "
                            f"({r.pose[0]:.2f}, {r.pose[1]:.2f}), {d:.2f} m from it, until an operator clears it")
        return ""

    def explain_cut(self, task: Task, rej: Rejection, omap: OccupancyMap | None) -> Rejection:
        """An `unreachable` rejection while failed bodies stand in the map: when the map without their
        footprints joins `task`'s pick-up and delivery and the map with them does not, its path runs
        through them (an aisle they close, not only a point they stand on): say so, naming each body.
        Otherwise `rej` as it is. With another way around, nothing is rejected: the agents' fields route
        around the bodies (every map change is a new version of every field)."""
        if rej.code != RejectCode.UNREACHABLE or omap is None or not omap.closures:
            return rej
        bodies = [r for r in self.registry.robots.values() if r.mode == Mode.FAILED and r.spec is not None]
        hits = [(c, r) for c in omap.closures for r in bodies if c.contains(r.pose)]
        if not hits:
            return rej
        radius = min((r.spec.radius for r in self.registry.robots.values()
                      if r.spec is not None and r.mode != Mode.FAILED), default=0.3)
        cut = {id(c) for c, _ in hits}
        # fresh field caches: the map without the bodies shares its name and version with the real one
        opened = omap.with_closures([c for c in omap.closures if id(c) not in cut], omap.version)
        if not (math.isinf(GridPaths(omap, radius, FieldCache()).distance(task.pickup, task.delivery))
                and math.isfinite(GridPaths(opened, radius, FieldCache()).distance(task.pickup, task.delivery))):
            return rej
        names = ", ".join(f"failed robot {r.id}'s body at ({r.pose[0]:.2f}, {r.pose[1]:.2f})" for _, r in hits)
        return Rejection(task.id, RejectCode.UNREACHABLE,
                         f"the way from pick-up {station_name(omap, task.pickup)} to delivery "
                         f"{station_name(omap, task.delivery)} is closed by {names}, with no way around for a "
                         f"{radius:g} m footprint, until an operator clears it", robot=rej.robot,
                         short_by=rej.short_by)

    def fail_blocked(self, now: float, omap: OccupancyMap | None) -> list[str]:
        """Tasks whose pick-up or delivery a failed body now blocks fail at once, with the reason naming the
        point (no robot can do them until an operator clears the body): open ones; a started one, whose robot
        is told to give it up before loading (`Assignment.release`, as for a cancel) and is planned again;
        and a loaded one whose delivery point is blocked (its robot keeps the item and stays committed until
        its agent reports the task ended: that report is then taken quietly). Returns the ids failed."""
        out = []
        for rec in self.tasks.values():
            if rec.state in OPEN:
                why = self.blocked(rec.task, omap)
                robot = None
            elif rec.state == TaskState.STARTED:
                why = self.blocked(rec.task, omap)
                robot = rec.robot
            elif rec.state == TaskState.PICKED:
                why = self.blocked(rec.task, omap, ("delivery",))
                robot = rec.robot
            else:
                continue
            if not why:
                continue
            r = self.registry.robots.get(robot) if robot else None
            if rec.state == TaskState.STARTED and r is not None:
                self.registry.releases[r.id] = rec.task.id
                r.let_go(rec.task.id)
                why = f"{why}; {r.id}, on its way to it, gives it up"
            self.change(rec, TaskState.FAILED, robot=robot, planned={}, reason=why, code=BLOCKED)
            self.out.event(now, EventKind.TASK_FAILED, robot, rec.task.id, why)
            out.append(rec.task.id)
        if out:
            self.out.trigger(Trigger.CONFLICT)
        return out

    def robot_failed(self, r: RobotRec, now: float) -> None:
        """`r` just failed: its loaded task fails, its other unfinished tasks are open again."""
        rid = r.id
        for rec in self.tasks.values():
            if rec.robot != rid:
                continue
            if rec.state == TaskState.PICKED or rec.task.id == r.loaded:
                reason = f"robot {rid} failed with the item on board"
                self.change(rec, TaskState.FAILED, reason=reason, code="robot_failed")
                self.out.event(now, EventKind.TASK_FAILED, rid, rec.task.id, reason)
            elif rec.state in OPEN or rec.state == TaskState.STARTED:
                self.change(rec, TaskState.ACCEPTED, robot=None, planned={})
                rec.lost_from = rid
                self.out.event(now, EventKind.TASK_REOPENED, rid, rec.task.id, f"robot {rid} failed before loading it")

    # --- intake ------------------------------------------------------------------------------------------
    def new_task_id(self, in_flight: Iterable[Pending] = ()) -> str:
        """A fresh id T<n> for a submission that named none (none of the book's, the waiting or `in_flight`)."""
        taken = {p.task.id for p in in_flight}
        while True:
            self._task_seq += 1
            tid = f"T{self._task_seq}"
            if tid not in self.tasks and tid not in taken and all(p.task.id != tid for p in self.pending):
                return tid

    def submit(self, msg: SubmitTask, now: float, wall: float, token: Any,
               omap: OccupancyMap | None, in_flight: Iterable[Pending] = ()) -> SubmitReply | None:
        """Validate a submission; a reply now (invalid, duplicate, unreachable on `omap`), or None: it waits.
        `in_flight` are the submissions of the planning round in flight (taken out of `pending`): an id of
        theirs is a duplicate too (it reached the next round's task table twice, which refuses it)."""
        in_flight = list(in_flight)
        tid = msg.id or self.new_task_id(in_flight)
        t_abs = now + msg.delivery_time if msg.relative else msg.delivery_time
        fields = {"id": tid, "pickup": list(msg.pickup), "delivery": list(msg.delivery), "delivery_time": t_abs,
                  "load_time": msg.load_time, "unload_time": msg.unload_time, "skills": list(msg.skills)}
        old = self.tasks.get(tid)
        if old is not None and not msg.relative:
            # An identical retry gets the original answer for the life of the record (also after its
            # delivery time, and for a rejection): checked before the time checks that would call it invalid.
            try:
                same = Task.from_dict(fields) == old.task
            except ValidationError:
                same = False
            if same:
                return self.reply_for(old)
        try:
            task = Task.from_dict(fields, now=now)
        except ValidationError as e:
            return SubmitReply(False, tid, str(e), ReplyCode.INVALID)
        if task.delivery_time - now > self.cfg.horizon:
            return SubmitReply(False, tid, f"delivery time {task.delivery_time:g} s is {task.delivery_time - now:g} s "
                               f"ahead, beyond the planning horizon of {self.cfg.horizon:g} s", ReplyCode.INVALID)
        if old is not None or any(p.task.id == tid for p in [*self.pending, *in_flight]):
            if old is not None and old.task == task:
                return self.reply_for(old)  # an identical retry: the same answer again
            state = old.state.value if old is not None else "pending"
            return SubmitReply(False, tid, f"task id {tid!r} already exists (state {state})", ReplyCode.DUPLICATE_ID)
        why = self.blocked(task, omap)  # first: the map has the body as a closure, this names the station
        if why:
            self.reject(task, Rejection(tid, RejectCode.UNREACHABLE, why), now)
            return self.reply_for(self.tasks[tid])
        if omap is not None:
            for p, what in ((task.pickup, "pick-up"), (task.delivery, "delivery")):
                try:
                    omap.check_point(p, what)
                except ValidationError as e:
                    self.reject(task, Rejection(tid, RejectCode.UNREACHABLE, str(e)), now)
                    return self.reply_for(self.tasks[tid])
        self.pending.append(Pending(task, token, wall))
        self.out.trigger(Trigger.NEW_TASK)
        return None

    def expire_pending(self, wall: float) -> list[tuple[Any, SubmitReply]]:
        """Submissions that waited too long for a plan (no round could start) are answered 'busy'."""
        out, keep = [], []
        for p in self.pending:
            if wall - p.wall > self.cfg.submit_timeout:
                out.append((p.token, SubmitReply(False, p.task.id, "the coordinator could not plan it within "
                                                 f"{self.cfg.submit_timeout:g} s; try again", ReplyCode.BUSY)))
            else:
                keep.append(p)
        self.pending = keep
        return out

    def take_pending(self) -> list[Pending]:
        """All waiting submissions, for the round that begins now."""
        out, self.pending = self.pending, []
        return out

    def requeue(self, p: Pending) -> None:
        """`p` waits for the next round, after those waiting already."""
        self.pending.append(p)

    def requeue_first(self, ps: list[Pending]) -> None:
        """`ps` (a discarded round's) wait for the next round, before those that arrived meanwhile."""
        self.pending = ps + self.pending

    # --- agent reports -----------------------------------------------------------------------------------
    def on_report(self, rep: AgentReport, now: float) -> str | None:
        """An agent's report. Returns an error text for one that contradicts the book (nothing changes then)."""
        self.registry.mark_util(now)  # close the intervals up to now with the state before the report
        err = self._on_report(rep, now)
        self.registry.mark_util(now)
        return err

    def _on_report(self, rep: AgentReport, now: float) -> str | None:
        r = self.registry.robots.get(rep.robot)
        if r is None or r.spec is None:
            return f"report from unknown robot {rep.robot!r}"
        if r.mode == Mode.FAILED:
            return f"report from failed robot {rep.robot!r} (it must restart and register)"
        r.distance += ((rep.pose[0] - r.pose[0]) ** 2 + (rep.pose[1] - r.pose[1]) ** 2) ** 0.5 if r.last_seen else 0.0
        r.pose, r.last_seen, r.last_report = as_point(rep.pose), now, rep.kind
        if rep.availability is not None:
            r.reported = rep.availability
        rec = self.tasks.get(rep.task) if rep.task else None
        if rep.replay and rec is not None and rep.due is not None and abs(rep.due - rec.task.delivery_time) > 1e-6:
            rec = None  # the journal's task of that id is another one (an earlier run's): not this record's
        if rep.replay and rec is None:
            self.registry.heard_from(r, now)
            return None  # history of tasks this ledger does not hold: nothing to reconcile
        if rep.kind in ("started", "picked", "delivered") and rec is None:
            return f"{rep.robot} reported {rep.kind} for unknown task {rep.task!r}"
        if rep.replay:
            err = self._replayed(r, rep, rec, now)
        else:
            err = self._live_report(r, rep, rec, now)
        self.registry.heard_from(r, now)
        return err

    def _replayed(self, r: RobotRec, rep: AgentReport, rec: TaskRec | None, now: float) -> str | None:
        """A report re-sent from the agent's journal: what it did while we could not hear it. Facts we
        already hold (the same outcome, by the same robot) change nothing; history that a later record
        overrides (a start of a task another robot then did) is dropped quietly; the rest is taken as new."""
        if rec is None:
            return None  # a failure of its own, or a task this ledger never had (another fleet's run)
        if rep.kind == "delivered" and _presumed(rec, r.id):
            return self._live_report(r, rep, rec, now)  # the robot's own report wins over a presumed failure
        if rec.state in TERMINAL or rep.kind == "released":
            return None
        if rec.state in COMMITTED and rec.robot not in (None, r.id):
            return None
        if rep.kind == "started" and rec.state == TaskState.PICKED:
            return None
        self.out.event(now, EventKind.RECONCILED, r.id, rec.task.id,
                       f"{r.id}'s journal: {rep.kind} at {rep.t:.2f} s (the record said {rec.state.value})")
        return self._live_report(r, rep, rec, now)

    def _live_report(self, r: RobotRec, rep: AgentReport, rec: TaskRec | None, now: float) -> str | None:
        if rep.kind == "started":
            assert rec is not None
            return self._commit(r, rec, TaskState.STARTED, now)
        if rep.kind == "picked":
            assert rec is not None
            err = self._commit(r, rec, TaskState.PICKED, now)
            if err is None:
                r.loaded = rec.task.id
                self.out.event(now, EventKind.PICKED, r.id, rec.task.id)
            return err
        if rep.kind == "delivered":
            assert rec is not None
            return self._delivered(r, rec, rep.t, now)
        if rep.kind == "failed":
            if rec is None:
                return None  # the robot reports a failure of its own; liveliness decides about the robot
            if rec.state == TaskState.FAILED and rec.code == BLOCKED:
                r.let_go(rec.task.id)  # its point was blocked: we failed it first, the robot now agrees
                return None
            if rec.state in TERMINAL:
                return f"{r.id} reported {rec.task.id} failed, already {rec.state.value}"
            reason = rep.detail or f"{r.id} reported the task failed"
            self.change(rec, TaskState.FAILED, robot=r.id, reason=reason, code="agent_failed")
            self.out.event(now, EventKind.TASK_FAILED, r.id, rec.task.id, reason)
            r.let_go(rec.task.id)
            self.out.trigger(Trigger.CONFLICT)
            return None
        if rep.kind == "released":
            # The agent gave up a task it had started because the plan holds it committed to another
            # robot (both started it in a race; the other claim came first). Nothing changes here.
            self.out.event(now, EventKind.RELEASED, r.id, rep.task, rep.detail)
            if r.refused == rep.task:
                r.refused = None
            if rep.task and self.registry.releases.get(r.id) == rep.task:
                del self.registry.releases[r.id]
            return None
        if rep.kind in ("conflict", "state", "idle", "resting"):
            return self._state_report(r, rep, now)
        return f"{r.id}: unknown report kind {rep.kind!r}"

    def _delivered(self, r: RobotRec, rec: TaskRec, t: float, now: float) -> str | None:
        """`r` delivered `rec` at world time `t`: delivered or late, and the robot is free after unloading."""
        if rec.robot not in (None, r.id) and rec.state in COMMITTED:
            return f"{r.id} reported delivering {rec.task.id}, committed to {rec.robot}"
        if rec.state in TERMINAL and not _presumed(rec, r.id):
            return f"{r.id} reported delivering {rec.task.id}, already {rec.state.value}"
        off = t - rec.task.delivery_time
        late = off > self.cfg.tolerance
        self.change(rec, TaskState.LATE if late else TaskState.DELIVERED, robot=r.id, actual=t,
                    reason=f"delivered {off:.2f} s late" if late else "", code="")
        self.out.event(now, EventKind.LATE if late else EventKind.DELIVERED, r.id, rec.task.id,
                       f"at {t:.2f} s ({off:+.2f} s vs {rec.task.delivery_time:g})", offset=round(off, 3))
        r.let_go(rec.task.id)
        r.busy_until = max(r.busy_until, t + rec.task.unload_time)
        r.reported = Availability(as_point(rec.task.delivery), max(t, rec.task.delivery_time) +
                                  rec.task.unload_time, r.mode)
        if abs(off) > self.cfg.tolerance:
            self.out.trigger(Trigger.DELIVERY_OFF_PLAN)
        return None

    def _state_report(self, r: RobotRec, rep: AgentReport, now: float) -> str | None:
        """conflict / state / idle / resting: what the agent holds, which may contradict the book."""
        claimed = rep.availability.committed if rep.availability is not None else None
        if rep.kind == "conflict":
            self.out.event(now, EventKind.CONFLICT, r.id, claimed or rep.task,
                           rep.detail or "agent contradicts the plan")
            self.out.trigger(Trigger.CONFLICT)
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
                self.out.trigger(Trigger.CONFLICT)
            r.refused = claimed if err else None
            return err
        if rep.kind in ("idle", "resting") and r.committed:
            old = self.tasks.get(r.committed)
            if old is not None and old.state in COMMITTED:
                self.out.event(now, EventKind.CONFLICT, r.id, old.task.id,
                               f"{r.id} is {rep.kind} but held {old.task.id}")
                if old.state == TaskState.PICKED:
                    self.change(old, TaskState.FAILED, reason=f"{r.id} went {rep.kind} with the item on board",
                                code="agent_failed")
                    self.out.event(now, EventKind.TASK_FAILED, r.id, old.task.id, old.reason)
                else:
                    self.change(old, TaskState.ACCEPTED, robot=None, planned={})
                r.committed = r.loaded = None
                self.out.trigger(Trigger.CONFLICT)
        if rep.kind == "resting" and not r.committed and r.mode == Mode.ACTIVE:
            r.mode = Mode.REST
            self.registry.mark_util(now)
        return None

    def _commit(self, r: RobotRec, rec: TaskRec, state: TaskState, now: float) -> str | None:
        """`r` started (or picked) `rec`: it is committed to `r`, unless it ended or another robot holds it."""
        if rec.state in TERMINAL:
            return f"{r.id} reported {state.value} for {rec.task.id}, already {rec.state.value}"
        if rec.state in COMMITTED and rec.robot != r.id:
            self.out.event(now, EventKind.CONFLICT, r.id, rec.task.id,
                           f"{rec.task.id} is already committed to {rec.robot}")
            return f"{r.id} reported {state.value} for {rec.task.id}, committed to {rec.robot}"
        if rec.robot is not None and rec.robot != r.id:  # planned for another robot: the agent is the truth
            other = self.registry.robots.get(rec.robot)
            if other is not None:
                other.chain = [x for x in other.chain if x != rec.task.id]
            self.out.trigger(Trigger.CONFLICT)
        if r.decommissioned and state == TaskState.STARTED and r.committed != rec.task.id:
            return f"{r.id} reported started for {rec.task.id}, but it is decommissioned: it takes no work"
        if r.committed and r.committed != rec.task.id:
            prev = self.tasks.get(r.committed)
            if prev is not None and prev.state in COMMITTED:
                return f"{r.id} reported {state.value} for {rec.task.id} while committed to {prev.task.id}"
        self.change(rec, state, robot=r.id)
        r.committed = rec.task.id
        r.chain = [x for x in r.chain if x != rec.task.id]
        if r.mode == Mode.REST:
            r.mode = Mode.ACTIVE
            self.registry.mark_util(now)
        return None

    # --- overdue tasks -----------------------------------------------------------------------------------
    def check_overdue(self, now: float) -> list[str]:
        """Fail every accepted task past delivery_time + tolerance + grace (world s) without a delivery report.

        Nothing stays silently stuck: a robot blocked on its way (or an agent that lost the task) would
        otherwise keep it "started" forever. Returns the ids failed; a replan follows.
        """
        out = []
        self.registry.mark_util(now)
        for rec in self.tasks.values():
            if rec.state not in OPEN and rec.state not in COMMITTED:
                continue
            due = rec.task.delivery_time + self.cfg.tolerance + self.cfg.overdue_grace
            if now <= due:
                continue
            rid = rec.robot
            where = f" (robot {rid}, {rec.state.value})" if rid else f" ({rec.state.value})"
            reason = f"no delivery report by {due:.1f} s (delivery time {rec.task.delivery_time:g} s){where}"
            self.change(rec, TaskState.FAILED, reason=reason, code="overdue")
            self.out.event(now, EventKind.TASK_FAILED, rid, rec.task.id, reason)
            r = self.registry.robots.get(rid) if rid else None
            if r is not None:
                r.let_go(rec.task.id)
            out.append(rec.task.id)
        if out:
            self.out.trigger(Trigger.OVERDUE)
            self.registry.mark_util(now)
        return out


def _presumed(rec: TaskRec, rid: str) -> bool:
    """`rec` failed without robot `rid`'s word: a presumed failure (it was lost, no report came in time), or
    any failure after the task was taken from `rid` when it became unreachable (`TaskRec.lost_from`)."""
    return rec.state == TaskState.FAILED and (rec.code in PRESUMED or rec.lost_from == rid)
