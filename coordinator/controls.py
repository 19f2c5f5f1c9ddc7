"""An operator's controls on the coordinator's state: cancel a task, decommission / recommission a robot,
clear a failed robot. Pure (no Zenoh, no SQLite); `now` is fleet (world) seconds.

The rule for cancel, the same everywhere (CLI, HTTP API, page): a task is cancelled only BEFORE its pick-up
(accepted, planned, or started = its robot is on its way to the pick-up). It is dropped from the plan and a
replan follows; a robot on its way to it is told to give it up (`Assignment.release`). Once the item is on
board (picked) the request is refused with code `picked`: a loaded item is always delivered. A task that has
ended (delivered, late, failed, rejected, cancelled) is refused with code `ended`.

Decommission: the robot stops taking work. Its planned tasks and a task it started but has not loaded are
planned again for the others (it is told to give the started one up); an item already on board it still
delivers. It is no planning candidate until recommissioned, and is sent to rest. Clear: a failed robot's
record is forgotten (the service also removes its body from the world); refused for a robot not failed.
"""

from __future__ import annotations

from coordinator.outbox import Outbox
from coordinator.records import COMMITTED, OPEN, TERMINAL, Pending, TaskState, Trigger
from coordinator.registry import Registry
from coordinator.taskbook import TaskBook
from shared.model import Mode
from shared.msgs_fleet import ControlAction, ControlCode, ControlResult, EventKind

__all__ = ["cancel", "clear", "decommission", "recommission"]


def _refuse(action: ControlAction, target: str, code: ControlCode, reason: str, now: float,
            out: Outbox) -> ControlResult:
    out.event(now, EventKind.CONTROL_REFUSED, detail=f"{action.value} {target}: {reason}", action=action.value,
              target=target, code=code.value)
    return ControlResult(False, action, target, reason, code, now)


def cancel(tid: str, now: float, book: TaskBook, registry: Registry, out: Outbox,
           in_round: list[Pending]) -> ControlResult:
    """Cancel task `tid` before its pick-up (see the module docstring)."""
    a = ControlAction.CANCEL
    rec = book.tasks.get(tid)
    if rec is None:
        if any(p.task.id == tid for p in [*book.pending, *in_round]):
            return _refuse(a, tid, ControlCode.PENDING, f"task {tid} is still being decided (its submission waits "
                           "for a plan); cancel it once it is accepted", now, out)
        return _refuse(a, tid, ControlCode.NOT_FOUND, f"no task {tid!r}", now, out)
    if rec.state == TaskState.PICKED:
        return _refuse(a, tid, ControlCode.PICKED, f"task {tid} is on board {rec.robot}: a loaded item is "
                       "delivered, it cannot be cancelled", now, out)
    if rec.state in TERMINAL:
        return _refuse(a, tid, ControlCode.ENDED, f"task {tid} has ended already ({rec.state.value})", now, out)
    rid = rec.robot
    was = rec.state
    book.change(rec, TaskState.CANCELLED, reason="cancelled by an operator before its pick-up", code="cancelled")
    detail: dict[str, object] = {"was": was.value}
    r = registry.robots.get(rid) if rid else None
    if r is not None:
        if (was in COMMITTED and r.committed == tid) or (was in OPEN and r.chain[:1] == [tid]):
            # on its way to the pick-up, or about to be (its "started" report may be on the wire): it gives the
            # task up if it holds it
            registry.releases[r.id] = tid
            detail["released"] = r.id
        r.let_go(tid)
    out.event(now, EventKind.TASK_CANCELLED, rid, tid, f"cancelled ({was.value})", was=was.value)
    out.trigger(Trigger.OPERATOR)
    return ControlResult(True, a, tid, f"task {tid} cancelled ({was.value}); its robot is replanned"
                         if rid else f"task {tid} cancelled ({was.value})", ControlCode.NONE, now, detail)


def decommission(rid: str, now: float, book: TaskBook, registry: Registry, out: Outbox) -> ControlResult:
    """Take robot `rid` out of service (see the module docstring)."""
    a = ControlAction.DECOMMISSION
    r = registry.robots.get(rid)
    if r is None:
        return _refuse(a, rid, ControlCode.NOT_FOUND, f"no robot {rid!r}", now, out)
    if r.decommissioned:
        return _refuse(a, rid, ControlCode.ALREADY, f"robot {rid} is decommissioned already", now, out)
    registry.mark_util(now)
    r.decommissioned = True
    replanned: list[str] = []
    keeps = ""
    head = r.committed or (r.chain[0] if r.chain else None)
    for rec in book.tasks.values():
        if rec.robot != rid:
            continue
        if rec.state == TaskState.PICKED or rec.task.id == r.loaded:
            keeps = rec.task.id
        elif rec.state in OPEN or rec.state == TaskState.STARTED:
            if rec.task.id == head:  # started, or about to be: it gives it up if it holds it
                registry.releases[rid] = rec.task.id
            book.change(rec, TaskState.ACCEPTED, robot=None, planned={})
            out.event(now, EventKind.TASK_REOPENED, rid, rec.task.id, f"robot {rid} was decommissioned")
            replanned.append(rec.task.id)
    if r.committed and r.committed != keeps:
        r.committed = None
    r.chain = []
    if r.mode == Mode.ACTIVE and not keeps:
        r.mode = Mode.REST
    registry.mark_util(now)
    more = f"; it delivers {keeps}, which it carries, first" if keeps else ""
    out.event(now, EventKind.ROBOT_DECOMMISSIONED, rid, detail=f"{len(replanned)} task(s) replanned{more}",
              replanned=replanned, keeps=keeps)
    out.trigger(Trigger.OPERATOR)
    return ControlResult(True, a, rid, f"robot {rid} takes no more work; {len(replanned)} task(s) replanned{more}",
                         ControlCode.NONE, now, {"replanned": replanned, "keeps": keeps})


def recommission(rid: str, now: float, registry: Registry, out: Outbox) -> ControlResult:
    """Put robot `rid` back in service."""
    a = ControlAction.RECOMMISSION
    r = registry.robots.get(rid)
    if r is None:
        return _refuse(a, rid, ControlCode.NOT_FOUND, f"no robot {rid!r}", now, out)
    if not r.decommissioned:
        return _refuse(a, rid, ControlCode.ALREADY, f"robot {rid} is in service already", now, out)
    r.decommissioned = False
    out.event(now, EventKind.ROBOT_RECOMMISSIONED, rid, detail="takes work again")
    out.trigger(Trigger.OPERATOR)
    return ControlResult(True, a, rid, f"robot {rid} takes work again", ControlCode.NONE, now)


def clear(rid: str, now: float, registry: Registry, out: Outbox) -> ControlResult:
    """Forget failed robot `rid` (a person removed its body); the service removes the body from the world."""
    a = ControlAction.CLEAR
    r = registry.robots.get(rid)
    if r is None:
        return _refuse(a, rid, ControlCode.NOT_FOUND, f"no robot {rid!r}", now, out)
    if r.mode != Mode.FAILED:
        return _refuse(a, rid, ControlCode.NOT_FAILED, f"robot {rid} is {r.mode.value}, not failed: only a failed "
                       "robot's body can be cleared", now, out)
    registry.mark_util(now)
    del registry.robots[rid]
    registry.releases.pop(rid, None)
    registry.mark_util(now)
    out.event(now, EventKind.ROBOT_CLEARED, rid, detail="its body was removed; a restarted agent joins anew")
    return ControlResult(True, a, rid, f"robot {rid}'s body is cleared from the world and the fleet",
                         ControlCode.NONE, now)
