"""The robot's executor: a pure state machine over its chain of tasks (no Zenoh, no Pymunk).

The agent process feeds it assignments (`apply`), map changes (`set_oracle`) and, every control period,
the body's pose and velocity, its neighbours and the world time (`step`), and applies the returned
velocity. It emits `ExecEvent`s the agent turns into `AgentReport`s.

Phases of one task: TO_PICKUP -> LOADING (load_time) -> TO_DELIVERY (aims to be there `margin` s
before the delivery time) -> WAITING -> deliver at the exact time (the event carries the actual time)
-> UNLOADING (unload_time) -> next task. With nothing left: TO_REST (to its charger) -> RESTING.

Commitment (DESIGN §1, shared.msgs_fleet): the current task is committed from the moment the robot starts
moving to its pick-up until it has unloaded. An assignment never takes it away: if the assignment gives
the committed task to another robot, the robot keeps it and emits a `conflict`; otherwise the committed
task stays first and the assignment's chain follows. Plan ids only grow: a repeated or older assignment
is ignored, so applying the same one twice changes nothing.

Motion is delegated to a follower made by `follower_factory(path, deadline, margin)`: any object with
`command(pose, velocity, neighbours, t) -> (vx, vy)` and a `done` flag (robot_agent.follower.Follower by
default). Paths come from the robot's own oracle (`path(a, b)`, on its own inflated map), recomputed from
the current pose when the map changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable, Iterable

from shared.model import Point, Task


class Phase(str, Enum):
    IDLE = "idle"
    TO_PICKUP = "to_pickup"
    LOADING = "loading"
    TO_DELIVERY = "to_delivery"
    WAITING = "waiting"
    UNLOADING = "unloading"
    TO_REST = "to_rest"
    RESTING = "resting"


COMMITTED_PHASES = (Phase.TO_PICKUP, Phase.LOADING, Phase.TO_DELIVERY, Phase.WAITING, Phase.UNLOADING)
LOADED_PHASES = (Phase.TO_DELIVERY, Phase.WAITING)


@dataclass(slots=True)
class ExecEvent:
    """kind: started | picked | delivered | failed | conflict | idle | resting (AgentReport kinds)."""

    kind: str
    t: float
    task: str | None = None
    detail: str = ""
    data: dict = field(default_factory=dict)


class _StoppedFollower:
    """Stands still (used when there is nowhere to go)."""

    done = True

    def command(self, pose, velocity, neighbours=(), t: float = 0.0):
        return (0.0, 0.0)


def default_follower_factory(speed: float, accel: float, radius: float, omap=None, tolerance: float = 0.1,
                             dt: float = 0.1):
    """Followers of robot_agent.follower with wall avoidance on `omap` (None: no wall field)."""
    from robot_agent.follower import Follower, WallField

    walls = WallField(omap) if omap is not None else None

    def make(path, deadline, margin):
        f = Follower(path, max_speed=speed, max_accel=accel, radius=radius, tolerance=tolerance, dt=dt,
                     walls=walls)
        if deadline is not None:
            f.arrive_by(deadline, margin)
        return f

    return make


class Executor:
    def __init__(self, robot: str, oracle, charger: Point, follower_factory: Callable, *,
                 margin: float = 2.0, pose: Point = (0.0, 0.0), rest: bool = False) -> None:
        self.robot = robot
        self.oracle = oracle
        self.charger = (float(charger[0]), float(charger[1]))
        self.make_follower = follower_factory
        self.margin = float(margin)
        self.pose: Point = (float(pose[0]), float(pose[1]))
        self.t = 0.0
        self.plan_id = 0
        self.phase = Phase.IDLE
        self.current: Task | None = None  # the committed task
        self.queue: list[Task] = []  # what follows it
        self.done_ids: set[str] = set()  # delivered or failed here: never started again
        self.events: list[ExecEvent] = []
        self.follower = None
        self._phase_until = 0.0  # end of LOADING / UNLOADING
        self._want_rest = rest
        self.delivered: list[tuple[str, float]] = []  # (task, actual delivery time)

    # --- inputs --------------------------------------------------------------------------------
    @property
    def committed(self) -> Task | None:
        return self.current if self.phase in COMMITTED_PHASES else None

    @property
    def loaded(self) -> bool:
        return self.phase in LOADED_PHASES

    def apply(self, plan_id: int, chain: list[Task], elsewhere: Iterable[str] = (), rest: bool = False) -> bool:
        """Apply an assignment's chain for this robot; `elsewhere`: task ids other robots were given.

        Returns False (and changes nothing) for a repeated or older plan id.
        """
        if plan_id <= self.plan_id:
            return False
        self.plan_id = plan_id
        elsewhere = set(elsewhere)
        cur = self.committed
        new = [t for t in chain if t.id not in self.done_ids and (cur is None or t.id != cur.id)]
        if cur is not None:
            if cur.id in elsewhere:
                self._emit("conflict", cur.id, f"task {cur.id} is committed to {self.robot} "
                                               f"({self.phase.value}); plan {plan_id} gives it to another robot",
                           phase=self.phase.value)
            elif chain and chain[0].id != cur.id and cur.id in {t.id for t in chain}:
                self._emit("conflict", cur.id, f"plan {plan_id} puts committed task {cur.id} after other tasks; "
                                               f"it stays first", phase=self.phase.value)
        self.queue = new
        self._want_rest = rest and not new
        if cur is None and self.phase in (Phase.IDLE, Phase.TO_REST, Phase.RESTING):
            if new:
                self._start_next()
            elif self._want_rest and self.phase == Phase.IDLE:
                self._go_rest()
        return True

    def set_oracle(self, oracle, omap=None, follower_factory: Callable | None = None) -> None:
        """A map change: new distances and paths; the current move is replanned from the current pose."""
        self.oracle = oracle
        if follower_factory is not None:
            self.make_follower = follower_factory
        if self.phase == Phase.TO_PICKUP:
            self._move(self.current.pickup, None, fail_reason="pick-up unreachable after map change")
        elif self.phase == Phase.TO_DELIVERY:
            self._move(self.current.delivery, self.current.delivery_time,
                       fail_reason="delivery point unreachable after map change")
        elif self.phase == Phase.TO_REST:
            self._go_rest()

    def go_rest(self) -> None:
        """Told to rest with nothing to do (an assignment's rest list, or rest mode at start)."""
        self._want_rest = True
        if self.committed is None and not self.queue:
            self._go_rest()

    # --- the control step ------------------------------------------------------------------------
    def step(self, pose: Point, velocity=(0.0, 0.0), neighbours=(), t: float = 0.0) -> tuple[float, float]:
        self.pose = (float(pose[0]), float(pose[1]))
        self.t = float(t)
        for _ in range(4):  # a few phase changes may happen within one instant (zero load time, ...)
            if not self._advance():
                break
        if self.follower is None:
            return (0.0, 0.0)
        return self.follower.command(self.pose, velocity, neighbours, self.t)

    def next_deadline(self) -> float | None:
        """The next world time at which something happens without motion (load/unload end, delivery)."""
        if self.phase in (Phase.LOADING, Phase.UNLOADING):
            return self._phase_until
        if self.phase == Phase.WAITING:
            return self.current.delivery_time
        return None

    def drain(self) -> list[ExecEvent]:
        out, self.events = self.events, []
        return out

    # --- availability and status -------------------------------------------------------------------
    def availability(self, now: float) -> tuple[Point, float, str | None]:
        """Where and from when the robot is free of its commitment, and the committed task id."""
        cur = self.committed
        if cur is None:
            return self.pose, now, None
        # unloading: the task is done (delivered), only its unload time still binds the robot
        tid = None if self.phase == Phase.UNLOADING else cur.id
        return tuple(cur.delivery), max(now, cur.finish_time), tid

    def chain_ids(self) -> list[str]:
        head = [self.current.id] if self.committed is not None else []
        return head + [t.id for t in self.queue]

    def status(self) -> dict:
        cur = self.committed
        return {
            "robot": self.robot,
            "phase": self.phase.value,
            "task": cur.id if cur else None,
            "loaded": self.loaded,
            "chain": self.chain_ids(),
            "plan_id": self.plan_id,
            "pose": list(self.pose),
            "t": self.t,
        }

    # --- internals -----------------------------------------------------------------------------
    def _emit(self, kind: str, task: str | None = None, detail: str = "", **data) -> None:
        self.events.append(ExecEvent(kind, self.t, task, detail, data))

    def _move(self, goal: Point, deadline: float | None, fail_reason: str) -> bool:
        path = self.oracle.path(self.pose, tuple(goal))
        if path is None:
            self.follower = _StoppedFollower()
            self._fail_current(f"{fail_reason}: no path from ({self.pose[0]:.2f}, {self.pose[1]:.2f}) "
                               f"to ({goal[0]:.2f}, {goal[1]:.2f}) on map version "
                               f"{getattr(getattr(self.oracle, 'map', None), 'version', '?')}")
            return False
        self.follower = self.make_follower(path, deadline, self.margin)
        return True

    def _fail_current(self, reason: str) -> None:
        cur = self.current
        if cur is not None:
            self.done_ids.add(cur.id)
            self._emit("failed", cur.id, reason, loaded=self.loaded)
        self.current = None
        self.phase = Phase.IDLE

    def _start_next(self) -> None:
        while self.queue:
            task = self.queue.pop(0)
            if task.id in self.done_ids:
                continue
            self.current = task
            self.phase = Phase.TO_PICKUP
            self._emit("started", task.id, f"to pick-up ({task.pickup[0]:g}, {task.pickup[1]:g})")
            if self._move(task.pickup, None, "pick-up unreachable"):
                return
        self._idle()

    def _idle(self) -> None:
        self.current = None
        self.phase = Phase.IDLE
        self._emit("idle", None, "no task left")
        self._go_rest()

    def _go_rest(self) -> None:
        self.current = None
        if math.hypot(self.pose[0] - self.charger[0], self.pose[1] - self.charger[1]) < 0.15:
            self.follower = self.make_follower([self.pose, self.charger], None, 0.0)
            self._arrive_rest()
            return
        path = self.oracle.path(self.pose, self.charger)
        if path is None:
            self.phase = Phase.IDLE
            self.follower = _StoppedFollower()
            self._emit("idle", None, f"charger ({self.charger[0]:g}, {self.charger[1]:g}) unreachable; waiting here")
            return
        self.phase = Phase.TO_REST
        self.follower = self.make_follower(path, None, 0.0)

    def _arrive_rest(self) -> None:
        self.phase = Phase.RESTING
        self._emit("resting", None, f"at charger ({self.charger[0]:g}, {self.charger[1]:g})")

    def _advance(self) -> bool:
        """One phase transition if its condition holds; True if the phase changed."""
        ph, t, cur = self.phase, self.t, self.current
        f = self.follower
        if ph == Phase.IDLE:
            if self.queue:
                self._start_next()
                return True
            return False
        if ph in (Phase.TO_REST, Phase.RESTING):
            if self.queue:
                self._start_next()
                return True
            if ph == Phase.TO_REST and f is not None and f.done:
                self._arrive_rest()
                return True
            return False
        if ph == Phase.TO_PICKUP and f is not None and f.done:
            self.phase = Phase.LOADING
            self._phase_until = t + cur.load_time
            return True
        if ph == Phase.LOADING and t >= self._phase_until - 1e-9:
            self.phase = Phase.TO_DELIVERY
            self._emit("picked", cur.id, f"loaded at {t:.2f}")
            self._move(cur.delivery, cur.delivery_time, "delivery point unreachable")
            return True
        if ph == Phase.TO_DELIVERY and f is not None and f.done:
            self.phase = Phase.WAITING
            return True
        if ph == Phase.WAITING and t >= cur.delivery_time - 1e-9:
            late = t - cur.delivery_time
            self.done_ids.add(cur.id)
            self.delivered.append((cur.id, t))
            detail = f"late by {late:.2f} s" if late > 0.5 else "on time"
            self._emit("delivered", cur.id, detail, actual=t, planned=cur.delivery_time, late=late)
            self.phase = Phase.UNLOADING
            self._phase_until = t + cur.unload_time
            return True
        if ph == Phase.UNLOADING and t >= self._phase_until - 1e-9:
            self.current = None
            self.phase = Phase.IDLE
            if self.queue:
                self._start_next()
            else:
                self._idle()
            return True
        return False
