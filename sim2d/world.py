"""The warehouse world in Pymunk: pure physics, no transport.

- Static geometry: occupied cells merged greedily into rectangles (a few dozen boxes for the bundled
  map), plus four boxes just outside the map bounds so the world is closed even where the map has no wall.
- Robots: one dynamic circle each (moment = inf, never rotates), driven holonomically by a PivotJoint to a
  kinematic control body whose velocity is the commanded velocity clipped to the robot's max speed; the
  joint's max_force = mass * max_accel makes Chipmunk enforce the acceleration limit (notes/pymunk.md §1).
- Time: `step()` advances one fixed control period `dt` in `substeps` Pymunk steps. `time` is simulated
  seconds, the fleet's clock.
- Contacts: `space.on_collision` begin callbacks count robot-robot, robot-wall and robot-failed-robot
  contacts and keep them as `Contact` events (time, robots, place).
- Events: `fail_robot` turns a robot into a static obstacle (joint removed first, body type changed in a
  post-step callback); `remove_robot`; road closures (rectangles) become static boxes at `t_close` and go at
  `t_open`, each change bumping `map_version` and queueing a `MapEvent`.
- `PoseRecorder` writes one JSON line per sample at a fixed simulated rate (format in sim2d/README.md).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import IO

import pymunk

from shared.maps import OccupancyMap, Rect, merge_rects
from sim2d.errors import WorldError

ROBOT, WALL, FAILED = 1, 2, 3  # collision types; 0 is Pymunk's default and is not used for robots


@dataclass(frozen=True, slots=True)
class RobotSpec:
    id: str
    radius: float = 0.3
    max_speed: float = 1.0
    max_accel: float = 1.0
    mass: float = 50.0

    def __post_init__(self) -> None:
        if not self.id:
            raise ValueError("a robot needs a non-empty id")
        for name in ("radius", "max_speed", "max_accel", "mass"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"robot {self.id}: {name} must be a finite number > 0, got {v!r}")


@dataclass(frozen=True, slots=True)
class Contact:
    t: float
    kind: str  # "robot-robot" | "robot-wall" | "robot-failed"
    a: str
    b: str  # "" for a wall
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class MapEvent:
    t: float
    version: int
    closures: tuple[Rect, ...]
    ids: tuple[str, ...] = ()  # the road id of each closure


@dataclass
class _Robot:
    spec: RobotSpec
    body: pymunk.Body
    shape: pymunk.Circle
    ctrl: pymunk.Body
    joint: pymunk.PivotJoint | None
    failed: bool = False


@dataclass
class _Closure:
    id: str
    rect: Rect
    t_close: float
    t_open: float  # inf = until opened
    shape: pymunk.Poly | None = None


class World:
    def __init__(self, omap: OccupancyMap, dt: float = 0.05, substeps: int = 4,
                 collision_slop: float = 0.005, iterations: int = 10) -> None:
        if not (dt > 0) or substeps < 1:
            raise ValueError("dt must be > 0 and substeps >= 1")
        self.base_map = omap.with_closures((), version=omap.version) if omap.closures else omap
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.t0 = 0.0  # world time at step 0 (`start_at`): a restarted world, or one on the wall's epoch
        self.time = 0.0
        self.steps = 0
        self.map_version = omap.version
        self.space = pymunk.Space()
        self.space.collision_slop = collision_slop
        self.space.iterations = iterations
        self.robots: dict[str, _Robot] = {}
        self._by_shape: dict[pymunk.Shape, str] = {}
        self.contacts: list[Contact] = []  # every contact so far, in order
        self.counts = {"robot-robot": 0, "robot-wall": 0, "robot-failed": 0}
        self._new_contacts: list[Contact] = []
        self._map_events: list[MapEvent] = []
        self._closures: dict[str, _Closure] = {}
        self._bodies: dict[str, Rect] = {}  # failed robots' footprints: closures in the planning map
        self._closure_seq = 0
        self.recorders: list[PoseRecorder] = []
        self._build_static(omap)
        self.space.on_collision(ROBOT, ROBOT, begin=self._begin, data="robot-robot")
        self.space.on_collision(ROBOT, WALL, begin=self._begin, data="robot-wall")
        self.space.on_collision(ROBOT, FAILED, begin=self._begin, data="robot-failed")
        for c in omap.closures:
            self.close_road(c)

    # --- geometry ---------------------------------------------------------------------------------
    def _build_static(self, omap: OccupancyMap) -> None:
        sb = self.space.static_body
        res = omap.resolution
        ox, oy = omap.origin
        shapes = []
        for c0, r0, c1, r1 in merge_rects(omap.occupied):
            shapes.append(pymunk.Poly.create_box_bb(sb, pymunk.BB(ox + c0 * res, oy + r0 * res,
                                                                   ox + c1 * res, oy + r1 * res)))
        x0, y0, x1, y1 = omap.bounds()
        t = 1.0  # walls just outside the map: the world is closed even if the map's border is free
        for bb in ((x0 - t, y0 - t, x1 + t, y0), (x0 - t, y1, x1 + t, y1 + t),
                   (x0 - t, y0, x0, y1), (x1, y0, x1 + t, y1)):
            shapes.append(pymunk.Poly.create_box_bb(sb, pymunk.BB(*bb)))
        for s in shapes:
            s.collision_type = WALL
            s.friction = 0.0
        self.static_shapes = shapes
        self.space.add(*shapes)

    @property
    def map(self) -> OccupancyMap:
        """The occupancy map as it is now: the static map plus the closed roads, under map_version."""
        return self.base_map.with_closures(self.closures, version=self.map_version)

    @property
    def closures(self) -> tuple[Rect, ...]:
        """Closed roads, then failed bodies' footprints (obstacles in every planning map until removed)."""
        return tuple(c.rect for c in self._closures.values() if c.shape is not None) + \
            tuple(self._failed_bodies().values())

    def closure_ids(self) -> dict[str, Rect]:
        return {**{c.id: c.rect for c in self._closures.values() if c.shape is not None},
                **{f"body:{rid}": r for rid, r in self._failed_bodies().items()}}

    def _failed_bodies(self) -> dict[str, Rect]:
        return self._bodies

    def _body_changed(self) -> None:
        """A failed body appeared or was removed: a new map version for every planner (a MapEvent)."""
        self.map_version += 1
        self._map_events.append(MapEvent(self.time, self.map_version, self.closures, tuple(self.closure_ids())))

    # --- robots -----------------------------------------------------------------------------------
    def add_robot(self, spec: RobotSpec, pos: tuple[float, float]) -> None:
        if spec.id in self.robots:
            raise WorldError(f"robot {spec.id} already exists")
        x, y = float(pos[0]), float(pos[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise WorldError(f"robot {spec.id}: spawn pose must be finite")
        q = self.space.point_query_nearest((x, y), spec.radius, pymunk.ShapeFilter())
        if q is not None and q.distance < 0:
            what = self._by_shape.get(q.shape, "an obstacle")
            raise WorldError(f"robot {spec.id}: spawn point ({x:g}, {y:g}) overlaps {what}")
        body = pymunk.Body(spec.mass, float("inf"))
        body.position = (x, y)
        shape = pymunk.Circle(body, spec.radius)
        shape.collision_type = ROBOT
        shape.friction = 0.0
        ctrl = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        ctrl.position = (x, y)
        joint = pymunk.PivotJoint(ctrl, body, (0, 0), (0, 0))
        joint.max_bias = 0.0
        joint.max_force = spec.mass * spec.max_accel
        self.space.add(body, shape, ctrl, joint)
        self.robots[spec.id] = _Robot(spec, body, shape, ctrl, joint)
        self._by_shape[shape] = spec.id

    def set_velocity(self, rid: str, vx: float, vy: float) -> None:
        r = self._robot(rid)
        if r.failed:
            return
        if not (math.isfinite(vx) and math.isfinite(vy)):
            vx = vy = 0.0
        v = pymunk.Vec2d(vx, vy)
        if v.length > r.spec.max_speed:
            v = v.scale_to_length(r.spec.max_speed)
        r.ctrl.velocity = v

    def fail_robot(self, rid: str) -> None:
        """The robot stops where it is and stays there as a static obstacle."""
        r = self._robot(rid)
        if r.failed:
            return
        r.failed = True
        p, rad = r.body.position, r.spec.radius
        self._bodies[rid] = Rect(p.x - rad, p.y - rad, p.x + rad, p.y + rad)
        self._body_changed()
        # Remove the joint first (a joint on a static body gives NaN velocities), then change the body
        # type after the step (changing it inside a callback aborts the process).
        if r.joint is not None:
            self.space.remove(r.joint)
            r.joint = None
        self.space.remove(r.ctrl)
        r.body.velocity = (0, 0)

        def freeze(space, key):
            r.body.body_type = pymunk.Body.STATIC
            r.shape.collision_type = FAILED
            space.reindex_shapes_for_body(r.body)

        self.space.add_post_step_callback(freeze, ("freeze", rid))

    def remove_robot(self, rid: str) -> None:
        r = self._robot(rid)
        items: list[pymunk.Body | pymunk.Shape | pymunk.Constraint] = [r.body, r.shape]
        if r.joint is not None:
            items.append(r.joint)
        if not r.failed:
            items.append(r.ctrl)
        self.space.remove(*items)
        del self.robots[rid]
        self._by_shape.pop(r.shape, None)
        if self._failed_bodies().pop(rid, None) is not None:
            self._body_changed()  # the body is gone: its footprint leaves the planning maps

    def _robot(self, rid: str) -> _Robot:
        r = self.robots.get(rid)
        if r is None:
            raise WorldError(f"no robot {rid!r} in the world")
        return r

    def poses(self) -> dict[str, tuple[float, float, float, float]]:
        out = {}
        for rid, r in self.robots.items():
            p, v = r.body.position, r.body.velocity
            out[rid] = (p.x, p.y, v.x, v.y)
        return out

    def pose(self, rid: str) -> tuple[float, float, float, float]:
        r = self._robot(rid)
        p, v = r.body.position, r.body.velocity
        return (p.x, p.y, v.x, v.y)

    # --- road closures ----------------------------------------------------------------------------
    def schedule_closure(self, rect: Rect, t_close: float, t_open: float = math.inf, cid: str = "") -> str:
        if not t_open > t_close:
            raise WorldError(f"closure opens at {t_open:g} s, not after it closes at {t_close:g} s")
        cid = cid or self._next_closure_id()
        if cid in self._closures:
            raise WorldError(f"closure {cid!r} already exists")
        self._closures[cid] = _Closure(cid, rect, float(t_close), float(t_open))
        self._apply_closures()
        return cid

    def close_road(self, rect: Rect, cid: str = "") -> str:
        """Close a rectangle now (until open_road)."""
        return self.schedule_closure(rect, self.time, math.inf, cid)

    def open_road(self, cid: str) -> None:
        c = self._closures.get(cid)
        if c is None:
            raise WorldError(f"no closure {cid!r}")
        c.t_open = min(c.t_open, self.time)
        self._apply_closures()

    def _next_closure_id(self) -> str:
        self._closure_seq += 1
        return f"c{self._closure_seq}"

    def _apply_closures(self) -> None:
        changed = False
        for cid, c in list(self._closures.items()):
            want = c.t_close <= self.time + 1e-9 < c.t_open
            if want and c.shape is None:
                r = c.rect
                c.shape = pymunk.Poly.create_box_bb(self.space.static_body, pymunk.BB(r.x0, r.y0, r.x1, r.y1))
                c.shape.collision_type = WALL
                c.shape.friction = 0.0
                self.space.add(c.shape)
                changed = True
            elif not want and c.shape is not None:
                self.space.remove(c.shape)
                c.shape = None
                changed = True
            if c.shape is None and self.time >= c.t_open:
                del self._closures[cid]
        if changed:
            self.map_version += 1
            self._map_events.append(MapEvent(self.time, self.map_version, self.closures,
                                             tuple(self.closure_ids())))

    # --- stepping ---------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        h = self.dt / self.substeps
        for _ in range(n):
            self._apply_closures()
            for _ in range(self.substeps):
                self.space.step(h)
            self.steps += 1
            self.time = self.t0 + self.steps * self.dt
            for rec in self.recorders:
                rec.maybe_record(self)

    def run_until(self, t: float) -> None:
        while self.time < t - 1e-9:
            self.step()

    def _begin(self, arb: pymunk.Arbiter, space: pymunk.Space, kind: str) -> None:
        sa, sb = arb.shapes
        a, b = self._by_shape.get(sa, ""), self._by_shape.get(sb, "")
        if sa.collision_type != ROBOT:
            a, b = b, a
        pts = arb.contact_point_set.points
        if pts:
            x, y = pts[0].point_a
        else:
            ba, bb = sa.body, sb.body
            assert ba is not None and bb is not None  # shapes in the space are attached to bodies
            x, y = (ba.position + bb.position) / 2
        # The step being integrated ends at self.time + dt; report the contact within it.
        c = Contact(round(self.time + self.dt, 9), kind, a, b, float(x), float(y))
        self.counts[kind] += 1
        self.contacts.append(c)
        self._new_contacts.append(c)

    def drain_contacts(self) -> list[Contact]:
        out, self._new_contacts = self._new_contacts, []
        return out

    def drain_map_events(self) -> list[MapEvent]:
        out, self._map_events = self._map_events, []
        return out

    def start_at(self, t0: float) -> None:
        """Make the clock read `t0` now (before the first step): a world restarted where its record ended, or
        one whose time is the wall's Unix epoch (speed 1, as a real site's clocks)."""
        if self.steps:
            raise ValueError("start_at is for a world that has not stepped yet")
        self.t0 = self.time = float(t0)

    def record_to(self, fp: IO[str], rate: float) -> PoseRecorder:
        rec = PoseRecorder(fp, rate)
        rec.next_t = self.time
        rec.record(self)
        self.recorders.append(rec)
        return rec


class PoseRecorder:
    """One JSON line per sample: {"t": s, "v": map_version, "poses": {id: [x, y, vx, vy]}, "failed": [ids]}."""

    def __init__(self, fp: IO[str], rate: float) -> None:
        if not rate > 0:
            raise ValueError("record rate must be > 0")
        self.fp = fp
        self.period = 1.0 / rate
        self.next_t = 0.0
        self.samples = 0
        self._flushed = time.monotonic()

    def maybe_record(self, world: World) -> None:
        if world.time + 1e-9 >= self.next_t:
            self.record(world)

    def record(self, world: World) -> None:
        poses = {rid: [round(v, 4) for v in p] for rid, p in world.poses().items()}
        line = {"t": round(world.time, 6), "v": world.map_version, "poses": poses,
                "failed": sorted(rid for rid, r in world.robots.items() if r.failed)}
        self.fp.write(json.dumps(line, separators=(",", ":")) + "\n")
        self.samples += 1
        if time.monotonic() - self._flushed >= 1.0:  # a killed world loses at most a second of its record
            self.fp.flush()
            self._flushed = time.monotonic()
        while self.next_t <= world.time + 1e-9:
            self.next_t += self.period
