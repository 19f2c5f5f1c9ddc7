"""Messages between the world (sim2d) and everyone who drives or watches it. Pure: no Zenoh, no Pymunk.

Keys (shared.keys.Keys):
  world_cmd(robot)   agent -> world   VelocityCmd (in lockstep: `step` = the WorldPoses.seq it answers)
  world_poses        world -> all     WorldPoses (fixed rate, simulated time; `seq` numbers them)
  world_clock        world -> all     WorldClock (speed 0.0 in lockstep: do not extrapolate)
  world_hold         anyone -> world  WorldHold (lockstep only: do not advance past a world time)
  world_contacts     world -> all     ContactEvent
  world_map          world -> all     MapChange
  world_status       queryable        payload: StatusRequest (or empty) -> WorldStatus
  world_control      queryable        payload: SpawnRobot | FailRobot | RemoveRobot | CloseRoad | OpenRoad
                                      -> ControlReply (ok False + reason on a refused request)
Speeds are m/s, times simulated seconds. A configured time-scale factor is 0.0 for "as fast as possible".

Lockstep (the world's `--lockstep`, implied by `--speed max`): the world publishes WorldPoses(seq=k,
lockstep=True) and advances to seq k+1 only when every robot that has answered a poses message before
has sent a VelocityCmd with step >= k, or after the world's wall-clock timeout (that robot is stepped with
a zero command and counted in WorldStatus.missed); robots whose liveliness token goes, that are failed or
removed are no longer waited for. While any WorldHold is in force the world does not advance at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from shared.wire import message


def _finite(what: str, *values: float) -> None:
    """ValueError (a WireError on decode) unless every value is a finite number."""
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite, got {', '.join(repr(v) for v in values)}")


def _positive(what: str, *values: float) -> None:
    """ValueError unless every value is finite and > 0."""
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{what} must be finite and > 0, got {', '.join(repr(v) for v in values)}")


@message("world.cmd")
@dataclass(slots=True)
class VelocityCmd:
    """An agent's velocity command for its body, m/s in the map frame (agent -> world)."""

    robot: str
    vx: float
    vy: float
    t: float = 0.0  # the world time the command was computed for (informational)
    step: int = -1  # the WorldPoses.seq this command answers; -1: none (not a lockstep participant)

    def __post_init__(self) -> None:
        _finite("velocity command vx, vy, t", self.vx, self.vy, self.t)


@message("world.robot_state")
@dataclass(slots=True)
class RobotState:
    """One body in the world: position (m), velocity (m/s), footprint radius (m); failed bodies are obstacles."""

    id: str
    x: float
    y: float
    vx: float
    vy: float
    radius: float
    failed: bool = False

    def __post_init__(self) -> None:
        _finite(f"robot {self.id} x, y, vx, vy", self.x, self.y, self.vx, self.vy)
        _positive(f"robot {self.id} radius", self.radius)


@message("world.poses")
@dataclass(slots=True)
class WorldPoses:
    """Every body's state at world time `t` (world -> all), published at the world's rate."""

    t: float
    robots: list[RobotState] = field(default_factory=list)
    seq: int = 0  # numbers the poses messages; in lockstep each robot answers with VelocityCmd(step=seq)
    lockstep: bool = False  # the world waits for an answer to this message before it advances

    def __post_init__(self) -> None:
        _finite("poses t", self.t)


@message("world.clock")
@dataclass(slots=True)
class WorldClock:
    """The world's clock: world time `t` (s) and how fast it runs against the wall (world -> all)."""

    t: float
    speed: float  # measured world seconds per wall second (what shared.clock.WorldClock extrapolates with);
    #               0.0 in lockstep: world time moves only from one sample to the next, never in between
    target: float = 1.0  # the configured time-scale factor; 0.0 = as fast as possible

    def __post_init__(self) -> None:
        _finite("clock t, speed, target", self.t, self.speed, self.target)
        if self.speed < 0 or self.target < 0:
            raise ValueError(f"clock speed and target must be >= 0, got {self.speed!r}, {self.target!r}")


@message("world.contact")
@dataclass(slots=True)
class ContactEvent:
    """A contact the physics saw begin, at world time `t` and point (x, y), m."""

    t: float
    kind: str  # "robot-robot" | "robot-wall" | "robot-failed"
    a: str  # robot id
    b: str  # robot id, or "" for a wall
    x: float
    y: float


@message("world.map")
@dataclass(slots=True)
class MapChange:
    """The planning map's road closures changed: a new `version` with every closure in force."""

    t: float
    version: int
    closures: list[list[float]] = field(default_factory=list)  # each [x0, y0, x1, y1]
    ids: list[str] = field(default_factory=list)  # the road id of each closure (OpenRoad takes it)

    def __post_init__(self) -> None:
        _finite("map change t", self.t)
        for c in self.closures:
            if len(c) != 4:
                raise ValueError(f"a closure is [x0, y0, x1, y1], got {c!r}")
            _finite("a closure's corners", *c)


@message("world.status_request")
@dataclass(slots=True)
class StatusRequest:
    """Ask the world for its status."""

    pass


@message("world.status")
@dataclass(slots=True)
class WorldStatus:
    """The world's status: bodies, contact counts, map version and closures, lockstep bookkeeping."""

    t: float
    speed: float  # configured time-scale factor; 0.0 = as fast as possible
    robots: list[RobotState]
    contacts_robot_robot: int
    contacts_robot_wall: int
    contacts_robot_failed: int
    map_version: int
    closures: list[list[float]] = field(default_factory=list)
    measured_speed: float = 0.0  # world seconds per wall second, recent
    lockstep: bool = False
    seq: int = 0  # the last poses message published
    waited: list[str] = field(default_factory=list)  # lockstep participants the world waits for
    stale: list[str] = field(default_factory=list)  # participants that missed a step and are not waited for
    #                                                  until they answer again
    missed: dict[str, int] = field(default_factory=dict)  # steps each robot did not answer in time
    dropped: dict[str, str] = field(default_factory=dict)  # robot -> why it is no longer waited for
    held_by: list[str] = field(default_factory=list)  # holders of a WorldHold in force
    lockstep_wait_s: float = 0.0  # wall seconds spent waiting past the timeout for robots that did not answer
    closure_ids: list[str] = field(default_factory=list)  # the road id of each of `closures`
    # robot (the key's) -> velocity commands refused because the message named another robot
    refused_cmds: dict[str, int] = field(default_factory=dict)
    # key -> messages on it the world could not use (undecodable, naming no body, another robot's): counted
    bad_messages: dict[str, int] = field(default_factory=dict)


@message("world.hold")
@dataclass(slots=True)
class WorldHold:
    """Lockstep only: the world starts no step at or after world time `until` while this holds.

    One hold per `holder`; a new message replaces the holder's previous one; `until` = inf releases it.
    A hold lapses `lease` wall seconds after its last message, so a holder that dies cannot stop the
    world for good. The coordinator holds the world (until = now) while a plan is in flight; the scenario
    runner holds it at the time of its next submission or event; the world starts held by "start" when
    run with --paused.
    """

    holder: str
    until: float
    lease: float = 5.0

    def __post_init__(self) -> None:
        if math.isnan(self.until):
            raise ValueError("hold until must be a time or +-inf, got nan")
        _positive("hold lease", self.lease)


@message("world.spawn")
@dataclass(slots=True)
class SpawnRobot:
    """Add a body (control request): position (m), radius (m), limits (m/s, m/s²), mass (kg)."""

    id: str
    x: float
    y: float
    radius: float = 0.3
    max_speed: float = 1.0
    max_accel: float = 1.0
    mass: float = 50.0

    def __post_init__(self) -> None:
        _finite(f"spawn {self.id} x, y", self.x, self.y)
        _positive(f"spawn {self.id} radius, max_speed, max_accel, mass", self.radius, self.max_speed,
                  self.max_accel, self.mass)


@message("world.fail")
@dataclass(slots=True)
class FailRobot:
    """Freeze a body where it stands: a failed robot stays as an obstacle (control request)."""

    id: str


@message("world.remove")
@dataclass(slots=True)
class RemoveRobot:
    """Remove a body from the world (control request)."""

    id: str


@message("world.close_road")
@dataclass(slots=True)
class CloseRoad:
    """Close a rectangle [x0, x1] x [y0, y1], m, to every robot (control request)."""

    x0: float
    y0: float
    x1: float
    y1: float
    id: str = ""  # optional name; the reply's `closure` is the id to open it with


@message("world.open_road")
@dataclass(slots=True)
class OpenRoad:
    """Reopen the closure named `id` (control request)."""

    id: str


@message("world.control_reply")
@dataclass(slots=True)
class ControlReply:
    """The world's answer to a control request: ok, or refused with a reason."""

    ok: bool
    reason: str = ""
    t: float = 0.0
    closure: str = ""
    map_version: int = 0


CONTROL_TYPES = (SpawnRobot, FailRobot, RemoveRobot, CloseRoad, OpenRoad)
