"""The robot registry: which robots exist, their specs, liveness, modes and utilisation.

`now` is fleet (world) seconds throughout. The registry owns the RobotRec objects; the task book updates
a record's task fields (committed, loaded, chain, pose, reported availability) as reports arrive, and the
rounds set chains and modes from a plan through `take_plan`.
"""

from __future__ import annotations

from collections.abc import Container
from itertools import pairwise

from coordinator.outbox import Outbox
from coordinator.records import RobotRec, Trigger, Utilisation, as_point
from shared.model import Mode, Task
from shared.msgs_fleet import Availability, EventKind, Register

__all__ = ["Registry"]


class Registry:
    """Robots by id (`robots`) and the fleet's utilisation (`util`); events and triggers go to `out`."""

    def __init__(self, out: Outbox) -> None:
        self.out = out
        self.robots: dict[str, RobotRec] = {}
        self.util = Utilisation()
        # robot -> a task it started and must give up before loading (cancelled, or it was decommissioned);
        # sent in every assignment until the agent reports it released (or the robot is gone)
        self.releases: dict[str, str] = {}

    def ensure(self, rid: str) -> RobotRec:
        """The record of `rid`, created (unregistered, not live) if unknown."""
        r = self.robots.get(rid)
        if r is None:
            r = self.robots[rid] = RobotRec(rid)
        return r

    # --- utilisation ---------------------------------------------------------------------------------
    def active(self, t: float) -> list[str]:
        """Robots counted active at world time `t`."""
        return [r.id for r in self.robots.values() if r.active_at(t)]

    def mark_util(self, now: float) -> None:
        """Bring the utilisation up to `now`, marking each unloading end passed since the last mark."""
        last = self.util.last
        if last is not None:
            for end in sorted({r.busy_until for r in self.robots.values() if last < r.busy_until <= now}):
                self.util.mark(end, self.active(end))
        self.util.mark(now, self.active(now))

    # --- liveness and registration ---------------------------------------------------------------------
    def on_alive(self, rid: str, alive: bool, now: float) -> bool:
        """Liveliness PUT (alive) or DELETE. True if a live robot's token vanished: the caller fails it."""
        self.mark_util(now)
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
            return False
        return r is not None and r.live

    def _joined(self, r: RobotRec, was: bool, now: float, rejoin: bool) -> None:
        if r.candidate and not was:
            detail = "restarted agent rejoins as rest" if rejoin else f"mode {r.mode.value}"
            self.out.event(now, EventKind.ROBOT_JOINED, r.id, detail=detail)
            self.out.trigger(Trigger.ROBOT_JOINED)
        self.mark_util(now)

    def needs_register(self, rid: str) -> bool:
        r = self.robots.get(rid)
        return r is None or r.spec is None

    def on_register(self, reg: Register, now: float) -> str | None:
        """An agent's spec (validated when the message was built: shared/spec.py). Returns an error text for
        a register that cannot be taken, or None."""
        spec = reg.spec
        r = self.ensure(spec.id)
        was = r.candidate
        first_spec = r.spec is None
        changed = r.spec is None or r.spec.robot_class != spec.robot_class
        r.spec = spec
        rejoin = r.mode == Mode.FAILED
        if rejoin:
            r.mode, r.failed_reason = Mode.REST, ""  # a restarted agent rejoins as rest
        elif first_spec:
            r.mode = spec.mode
        if first_spec and not r.committed:
            r.pose = spec.pose
        r.last_seen = now
        if was and changed:
            self.out.trigger(Trigger.ROBOT_JOINED)
        self._joined(r, was, now, rejoin)
        return None

    def fail(self, rid: str, now: float, why: str) -> RobotRec | None:
        """Mark `rid` failed (not live, mode failed, a robot_failed event).

        Returns its record if it failed just now, None if it is unknown or had failed already. The caller
        then settles its tasks (the record still names them) and calls `forget_work` on it.
        """
        r = self.robots.get(rid)
        if r is None:
            return None
        self.mark_util(now)
        r.live = False
        if r.mode == Mode.FAILED:
            return None
        r.mode = Mode.FAILED
        r.failed_reason = why
        self.out.event(now, EventKind.ROBOT_FAILED, rid, detail=why)
        return r

    def absent_holding_work(self) -> list[str]:
        """Robots not live (nor failed) that hold a committed or loaded task: after a restart, gone."""
        return [r.id for r in self.robots.values()
                if not r.live and r.mode != Mode.FAILED and (r.committed or r.loaded)]

    # --- planning inputs -------------------------------------------------------------------------------
    def candidates(self) -> list[RobotRec]:
        """Plannable robots, sorted by id."""
        return [r for r in sorted(self.robots.values(), key=lambda r: r.id) if r.candidate]

    def may_serve(self, rid: str, task: Task) -> bool:
        """`rid` is a candidate with every skill `task` needs."""
        r = self.robots.get(rid)
        return r is not None and r.candidate and r.spec is not None and task.skills <= frozenset(r.spec.skills)

    @staticmethod
    def availability(r: RobotRec, t_ref: float, committed: Task | None) -> Availability:
        """Where and from when (world seconds) `r` is free for a plan at `t_ref`.

        `committed` is the task it is committed to, if the task book knows it: then it is free at that
        task's delivery point once it has unloaded. Otherwise at its pose (or its own reported availability).
        """
        if committed is not None:
            t = committed
            return Availability(as_point(t.delivery), max(t.finish_time, t_ref), Mode.ACTIVE, t.id)
        pose, at = r.pose, t_ref
        if r.reported is not None and r.reported.committed is None:
            pose, at = as_point(r.reported.pose), max(t_ref, r.reported.time)
        return Availability(pose, at, r.mode if r.mode != Mode.FAILED else Mode.REST, None)

    # --- a plan's effect on the robots ---------------------------------------------------------------------
    def take_plan(self, chains: dict[str, list[str]], rest: list[str], planned: Container[str],
                  missing: list[str], plan_id: int, now: float) -> tuple[dict[str, str], dict[str, str], list[str]]:
        """Set chains and modes from a plan; wake (rest -> active) robots with work, rest idle active ones.

        `chains` are the plan's chains without committed heads; `planned` the round's candidates. Returns
        (first task by robot, next task by task, robots sent to rest).
        """
        first: dict[str, str] = {}
        nxt: dict[str, str] = {}
        for rid, rr in self.robots.items():
            if rid in planned and rid not in missing:
                rr.chain = []
        for rid, chain in chains.items():
            rr = self.robots[rid]
            rr.chain = list(chain)
            if chain:
                first[rid] = chain[0]
                for a, b in pairwise(chain):
                    nxt[a] = b
            if rr.mode == Mode.REST:
                rr.mode = Mode.ACTIVE
                self.out.event(now, EventKind.WOKEN, rid, detail=f"plan {plan_id}")
        resting: list[str] = []
        for rid in rest:
            rec = self.robots.get(rid)
            if rec is None or rid in missing or not rec.candidate:
                continue
            resting.append(rid)
            if rec.mode == Mode.ACTIVE and not rec.committed:
                rec.mode = Mode.REST
                self.out.event(now, EventKind.RESTED, rid, detail=f"plan {plan_id}")
        self.mark_util(now)
        return first, nxt, resting
