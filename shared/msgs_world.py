"""Messages between the world (sim2d) and everyone who drives or watches it. Pure: no Zenoh, no Pymunk.

Keys (shared.keys.Keys):
  world_cmd(robot)   agent -> world   VelocityCmd
  world_poses        world -> all     WorldPoses (fixed rate, simulated time)
  world_clock        world -> all     WorldClock
  world_contacts     world -> all     ContactEvent
  world_map          world -> all     MapChange
  world_status       queryable        payload: StatusRequest (or empty) -> WorldStatus
  world_control      queryable        payload: SpawnRobot | FailRobot | RemoveRobot | CloseRoad | OpenRoad
                                      -> ControlReply (ok False + reason on a refused request)
Speeds are m/s, times simulated seconds. A configured time-scale factor is 0.0 for "as fast as possible".
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.wire import message


@message("world.cmd")
@dataclass(slots=True)
class VelocityCmd:
    robot: str
    vx: float
    vy: float
    t: float = 0.0  # the world time the command was computed for (informational)


@message("world.robot_state")
@dataclass(slots=True)
class RobotState:
    id: str
    x: float
    y: float
    vx: float
    vy: float
    radius: float
    failed: bool = False


@message("world.poses")
@dataclass(slots=True)
class WorldPoses:
    t: float
    robots: list[RobotState] = field(default_factory=list)


@message("world.clock")
@dataclass(slots=True)
class WorldClock:
    t: float
    speed: float  # measured world seconds per wall second (what shared.clock.WorldClock extrapolates with)
    target: float = 1.0  # the configured time-scale factor; 0.0 = as fast as possible


@message("world.contact")
@dataclass(slots=True)
class ContactEvent:
    t: float
    kind: str  # "robot-robot" | "robot-wall" | "robot-failed"
    a: str  # robot id
    b: str  # robot id, or "" for a wall
    x: float
    y: float


@message("world.map")
@dataclass(slots=True)
class MapChange:
    t: float
    version: int
    closures: list[list[float]] = field(default_factory=list)  # each [x0, y0, x1, y1]


@message("world.status_request")
@dataclass(slots=True)
class StatusRequest:
    pass


@message("world.status")
@dataclass(slots=True)
class WorldStatus:
    t: float
    speed: float  # configured time-scale factor; 0.0 = as fast as possible
    robots: list[RobotState]
    contacts_robot_robot: int
    contacts_robot_wall: int
    contacts_robot_failed: int
    map_version: int
    closures: list[list[float]] = field(default_factory=list)
    measured_speed: float = 0.0  # world seconds per wall second, recent


@message("world.spawn")
@dataclass(slots=True)
class SpawnRobot:
    id: str
    x: float
    y: float
    radius: float = 0.3
    max_speed: float = 1.0
    max_accel: float = 1.0
    mass: float = 50.0


@message("world.fail")
@dataclass(slots=True)
class FailRobot:
    id: str


@message("world.remove")
@dataclass(slots=True)
class RemoveRobot:
    id: str


@message("world.close_road")
@dataclass(slots=True)
class CloseRoad:
    x0: float
    y0: float
    x1: float
    y1: float
    id: str = ""  # optional name; the reply's `closure` is the id to open it with


@message("world.open_road")
@dataclass(slots=True)
class OpenRoad:
    id: str


@message("world.control_reply")
@dataclass(slots=True)
class ControlReply:
    ok: bool
    reason: str = ""
    t: float = 0.0
    closure: str = ""
    map_version: int = 0


CONTROL_TYPES = (SpawnRobot, FailRobot, RemoveRobot, CloseRoad, OpenRoad)
