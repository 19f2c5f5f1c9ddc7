"""The robot's executor: a pure state machine over its chain of tasks (no Zenoh, no Pymunk).

The agent process feeds it assignments (`apply`), map changes (`set_oracle`) and, every control period,
the body's pose and velocity, its neighbours and the world time (`step`), and applies the returned
velocity. It emits `ExecEvent`s the agent turns into `AgentReport`s.

Phases of one task: TO_PICKUP -> LOADING (load_time) -> TO_DELIVERY (aims to be there `margin` s
before the delivery time) -> WAITING -> deliver at the exact time (the event carries the actual time)
-> UNLOADING (unload_time) -> next task. With nothing left: TO_REST (to its charger) -> RESTING.

Early robots do not wait on the station point (they would block a robot due there earlier): with time to
spare after loading, the robot drives to a waiting spot 0.8-1.2 m off the station (robot_agent.waiting)
-> HOLDING there -> leaves at delivery_time - (approach travel time + margin) -> TO_DELIVERY. If the
station is taken at that moment it keeps approaching; the follower's avoidance does the rest.

Giving up: while driving to the pick-up or the delivery point, a task whose delivery can no longer be
met (now > delivery_time + `give_up_slack`, or now + the remaining path at maximum speed, plus loading
and the delivery leg when still going to the pick-up, is later than that) is reported `failed` with a
reason a person understands (path blocked when the robot made no progress, else by how much it would be
late), and the robot moves on to its next task.

Commitment (docs/design.md §1, shared.msgs_fleet): the current task is committed from the moment the robot
starts moving to its pick-up until it has unloaded. An assignment never takes it away: if the assignment gives
the committed task to another robot, the robot keeps it and emits a `conflict`; otherwise the committed
task stays first and the assignment's chain follows. The one exception is a race: two robots started the
same task, each under the plan it held, and the coordinator took the other's claim (the assignment's
`committed` map names the other robot): a robot that has not loaded the item gives it up (`released`).
Plan ids only grow: a repeated or older assignment is ignored, so applying the same one twice changes nothing.

Motion is delegated to a follower made by `follower_factory(path, deadline, margin)`: any object with
`command(pose, velocity, neighbours, t) -> (vx, vy)` and a `done` flag (robot_agent.follower.Follower by
default). Paths come from the robot's own oracle (`path(a, b)`, on its own inflated map), recomputed from
the current pose when the map changes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

from robot_agent.follower import Follower, WallField, travel_time
from robot_agent.waiting import waiting_spot
from shared.model import Point, Task


class Phase(StrEnum):
    IDLE = "idle"
    TO_PICKUP = "to_pickup"
    LOADING = "loading"
    TO_SPOT = "to_wait_spot"  # loaded, early: to the waiting spot beside the delivery station
    HOLDING = "holding"  # loaded, early: waiting beside the delivery station
    TO_DELIVERY = "to_delivery"
    WAITING = "waiting"
    UNLOADING = "unloading"
    TO_REST = "to_rest"
    RESTING = "resting"


COMMITTED_PHASES = (Phase.TO_PICKUP, Phase.LOADING, Phase.TO_SPOT, Phase.HOLDING, Phase.TO_DELIVERY, Phase.WAITING,
                    Phase.UNLOADING)
LOADED_PHASES = (Phase.TO_SPOT, Phase.HOLDING, Phase.TO_DELIVERY, Phase.WAITING)
MOVING_PHASES = (Phase.TO_PICKUP, Phase.TO_SPOT, Phase.TO_DELIVERY)


@dataclass(slots=True)
class ExecEvent:
    """kind: started | picked | delivered | failed | conflict | idle | resting (AgentReport kinds)."""

    kind: str
    t: float
    task: str | None = None
    detail: str = ""
    data: dict = field(default_factory=dict)


class Motion(Protocol):
    """What the executor needs of a follower (see the module doc)."""

    @property
    def done(self) -> bool: ...

    def command(self, pose, velocity, neighbours=(), t: float = 0.0) -> tuple[float, float]: ...


class _StoppedFollower:
    """Stands still (used when there is nowhere to go)."""

    done = True

    def command(self, pose, velocity, neighbours=(), t: float = 0.0) -> tuple[float, float]:
        return (0.0, 0.0)


def default_follower_factory(speed: float, accel: float, radius: float, omap=None, tolerance: float = 0.1,
                             dt: float = 0.1):
    """Followers of robot_agent.follower with wall avoidance on `omap` (None: no wall field)."""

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
                 margin: float = 2.0, pose: Point = (0.0, 0.0), rest: bool = False, speed: float | None = None,
                 accel: float | None = None, give_up_slack: float = 1.0, stuck_time: float = 3.0,
                 hold_early: bool = True, hold_min: float = 4.0, stations: Iterable[Point] = (),
                 check_period: float = 0.5) -> None:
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
        self.follower: Motion | None = None
        self._phase_until = 0.0  # end of LOADING / UNLOADING
        self._want_rest = rest
        self.delivered: list[tuple[str, float]] = []  # (task, actual delivery time)
        self.speed = speed  # max speed (None: no path-time check, only the delivery time itself)
        self.accel = accel
        self.give_up_slack = float(give_up_slack)
        self.stuck_time = float(stuck_time)
        self.hold_early = hold_early
        self.hold_min = float(hold_min)  # world seconds of slack below which it drives straight onto the station
        self.stations = [(float(p[0]), float(p[1])) for p in stations]  # never wait on one of these
        self.check_period = float(check_period)
        self.neighbours: list = []
        self.spot: Point | None = None  # the current waiting spot
        self._leave_at = 0.0  # HOLDING: when to leave the spot for the station
        self._goal: Point | None = None  # goal of the current move
        self._next_check = -math.inf
        self._best_rem = math.inf
        self._progress_t = 0.0
        self._leg: dict = {}  # measured leg to the pick-up: start time, pose, plan distance, path length

    # --- inputs --------------------------------------------------------------------------------
    @property
    def committed(self) -> Task | None:
        return self.current if self.phase in COMMITTED_PHASES else None

    @property
    def loaded(self) -> bool:
        return self.phase in LOADED_PHASES

    @property
    def _task(self) -> Task:
        """The current task, in a phase that has one (every committed phase: see the module doc)."""
        assert self.current is not None, f"phase {self.phase.value} without a current task"
        return self.current

    def apply(self, plan_id: int, chain: list[Task], elsewhere: Iterable[str] = (), rest: bool = False,
              committed: dict[str, str] | None = None, release: dict[str, str] | None = None) -> bool:
        """Apply an assignment's chain for this robot; `elsewhere`: task ids other robots were given;
        `committed`: robot -> task the coordinator held committed to it when it made the plan.

        Returns False (and changes nothing) for a repeated or older plan id.
        """
        if plan_id <= self.plan_id:
            return False
        self.plan_id = plan_id
        elsewhere = set(elsewhere)
        cur = self.committed
        owner = next((r for r, t in (committed or {}).items()
                      if cur is not None and t == cur.id and r != self.robot), None)
        if cur is not None and not self.loaded and (release or {}).get(self.robot) == cur.id:
            # cancelled before its pick-up, or this robot was decommissioned: give it up before loading
            self._emit("released", cur.id, f"plan {plan_id} releases {cur.id} (cancelled or decommissioned); "
                                           f"{self.robot} gives it up before loading")
            self.current = None
            self.phase = Phase.IDLE
            self.follower = _StoppedFollower()
            cur = None
        if owner is not None and cur is not None and not self.loaded:
            # Two robots started this task in a race (each under the plan it held) and the coordinator
            # took the other one's claim: give it up, so that one robot, not two, goes for the item.
            self._emit("released", cur.id, f"task {cur.id} is committed to {owner} (plan {plan_id}); "
                                           f"{self.robot} gives it up before loading", owner=owner)
            self.current = None
            self.phase = Phase.IDLE
            self.follower = _StoppedFollower()
            cur = None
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
            self._move(self._task.pickup, None, fail_reason="pick-up unreachable after map change")
        elif self.phase == Phase.TO_DELIVERY:
            self._move(self._task.delivery, self._task.delivery_time,
                       fail_reason="delivery point unreachable after map change")
        elif self.phase in (Phase.TO_SPOT, Phase.HOLDING):
            self.phase = Phase.TO_DELIVERY  # straight to the station: the spot may be cut off now
            self._move(self._task.delivery, self._task.delivery_time,
                       fail_reason="delivery point unreachable after map change")
        elif self.phase == Phase.TO_REST:
            self._go_rest()

    def go_rest(self) -> None:
        """Told to rest with nothing to do (an assignment's rest list, or rest mode at start). A robot
        already resting or on its way stays as it is: every plan repeats the rest list, and re-arriving
        made each resting robot report `resting` once per plan (a report storm at 20 plans a second)."""
        self._want_rest = True
        if self.committed is None and not self.queue and self.phase not in (Phase.RESTING, Phase.TO_REST):
            self._go_rest()

    # --- the control step ------------------------------------------------------------------------
    def step(self, pose: Point, velocity=(0.0, 0.0), neighbours=(), t: float = 0.0) -> tuple[float, float]:
        self.pose = (float(pose[0]), float(pose[1]))
        self.t = float(t)
        self.neighbours = list(neighbours)
        if self.phase in MOVING_PHASES and self.t >= self._next_check:
            self._next_check = self.t + self.check_period
            self._check_deliverable()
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
            return self._task.delivery_time
        if self.phase == Phase.HOLDING:
            return self._leave_at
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
        return (cur.delivery[0], cur.delivery[1]), max(now, cur.finish_time), tid

    def chain_ids(self) -> list[str]:
        cur = self.committed
        head = [cur.id] if cur is not None else []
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

    def _follow(self, path, goal: Point, deadline: float | None, margin: float) -> None:
        self.follower = self.make_follower(path, deadline, margin)
        self._goal = (float(goal[0]), float(goal[1]))
        self._best_rem = math.inf
        self._progress_t = self.t

    def _move(self, goal: Point, deadline: float | None, fail_reason: str) -> bool:
        path = self.oracle.path(self.pose, tuple(goal))
        if path is None:
            self.follower = _StoppedFollower()
            self._fail_current(f"{fail_reason}: no path from ({self.pose[0]:.2f}, {self.pose[1]:.2f}) "
                               f"to ({goal[0]:.2f}, {goal[1]:.2f}) on map version "
                               f"{getattr(getattr(self.oracle, 'map', None), 'version', '?')}")
            return False
        self._follow(path, goal, deadline, self.margin)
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
                self._leg = {"t": self.t, "pose": self.pose, "plan": self._distance(self.pose, task.pickup),
                             "path": float(getattr(self.follower, "length", math.nan))}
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

    def _distance(self, a: Point, b: Point) -> float:
        try:
            d = float(self.oracle.distance(tuple(a), tuple(b)))
        except Exception:
            d = math.inf
        return d if math.isfinite(d) else math.hypot(b[0] - a[0], b[1] - a[1])

    def _travel(self, length: float) -> float:
        """Time to drive `length` from rest to rest at full speed (0 without a known speed)."""
        if not self.speed:
            return 0.0

        return travel_time(length, self.speed, self.accel or self.speed)

    def _to_delivery(self) -> None:
        """After loading: straight to the station, or to a waiting spot beside it when early."""
        cur = self._task
        spot = self._waiting_spot(cur) if self.hold_early and self.speed else None
        if spot is not None:
            lead = self._travel(self._distance(spot, cur.delivery)) * 1.25 + self.margin + 0.5
            leave = cur.delivery_time - lead
            eta = self.t + self._travel(self._distance(self.pose, spot))
            path = self.oracle.path(self.pose, spot) if leave - eta >= self.hold_min else None
            if path is not None:  # (no path to the spot: straight to the station)
                self.phase = Phase.TO_SPOT
                self.spot, self._leave_at = spot, leave
                self._follow(path, spot, leave, 0.0)
                return
        self.phase = Phase.TO_DELIVERY
        self._move(cur.delivery, cur.delivery_time, "delivery point unreachable")

    def _approach(self) -> None:
        """Leave the waiting spot for the station point (occupied or not: avoidance handles a follower)."""
        self.phase = Phase.TO_DELIVERY
        self.spot = None
        self._move(self._task.delivery, self._task.delivery_time, "delivery point unreachable")

    def _waiting_spot(self, task: Task) -> Point | None:

        st = (task.delivery[0], task.delivery[1])
        avoid = [p for p in self.stations if math.hypot(p[0] - st[0], p[1] - st[1]) > 0.05]
        avoid += [(n.x, n.y) for n in self.neighbours if hasattr(n, "x")]
        try:
            return waiting_spot(self.oracle, st, avoid=avoid)
        except Exception:
            return None

    def _remaining(self) -> float:
        f, goal = self.follower, self._goal
        rem = getattr(f, "remaining", None)
        if callable(rem):
            try:
                return float(rem(self.pose))
            except Exception:
                pass
        if goal is None:
            return 0.0
        return math.hypot(goal[0] - self.pose[0], goal[1] - self.pose[1])

    def _check_deliverable(self) -> None:
        """Give the current task up when its delivery can no longer be met (see the module doc)."""
        cur, t = self.current, self.t
        if cur is None:
            return
        rem = self._remaining()
        if rem < self._best_rem - 0.2:
            self._best_rem, self._progress_t = rem, t
        extra_m, extra_s = 0.0, 0.0
        if self.phase == Phase.TO_PICKUP:
            extra_m, extra_s = self._distance(cur.pickup, cur.delivery), cur.load_time
            where = "the pick-up"
        else:
            if self.phase == Phase.TO_SPOT and self.spot is not None:
                extra_m = self._distance(self.spot, cur.delivery)
            where = "the delivery point"
        eta = t + ((rem + extra_m) / self.speed if self.speed else 0.0) + extra_s
        limit = cur.delivery_time + self.give_up_slack
        if eta <= limit and t <= limit:
            return
        stuck = t - self._progress_t
        if stuck >= self.stuck_time and rem > 0.3:
            reason = (f"could not reach {where}: path blocked (no progress for {stuck:.0f} s at "
                      f"({self.pose[0]:.1f}, {self.pose[1]:.1f}), {rem:.1f} m from it)")
        else:
            reason = (f"would arrive {max(eta, t) - cur.delivery_time:.0f} s after the delivery time "
                      f"({cur.delivery_time:g} s): {rem:.1f} m to {where} at t={t:.1f}")
        self._fail_current(reason)
        self.follower = _StoppedFollower()
        if self.queue:
            self._start_next()
        else:
            self._idle()

    def _advance(self) -> bool:
        """One phase transition if its condition holds; True if the phase changed."""
        ph, t = self.phase, self.t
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
            self._phase_until = t + self._task.load_time
            if self._leg:
                self._leg["arrived"] = t
            return True
        if ph == Phase.LOADING and t >= self._phase_until - 1e-9:
            leg = self._leg
            detail = f"loaded at {t:.2f}"
            data = {}
            if "arrived" in leg:
                dt = leg["arrived"] - leg["t"]
                detail += (f"; leg to the pick-up {leg['plan']:.2f} m (path {leg['path']:.2f} m) "
                           f"in {dt:.2f} s")
                data = {"leg_plan_m": round(leg["plan"], 3), "leg_path_m": round(leg["path"], 3),
                        "leg_s": round(dt, 3)}
            self._leg = {}
            self._emit("picked", self._task.id, detail, **data)
            self._to_delivery()
            return True
        if ph == Phase.TO_SPOT and (t >= self._leave_at or (f is not None and f.done)):
            if t >= self._leave_at:
                self._approach()
            else:
                self.phase = Phase.HOLDING
                self.follower = _StoppedFollower()
            return True
        if ph == Phase.HOLDING and t >= self._leave_at - 1e-9:
            self._approach()
            return True
        if ph == Phase.TO_DELIVERY and f is not None and f.done:
            self.phase = Phase.WAITING
            return True
        if ph == Phase.WAITING and t >= self._task.delivery_time - 1e-9:
            cur = self._task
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
