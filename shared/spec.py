"""The fleet spec: what every robot of a fleet is, in one typed home with one validator.

A fleet config (the TOML of `jitfleet up`, deploy/launcher.py) names robot classes and robots:

    [classes.std]  speed = 1.0, accel = 1.0, radius = 0.3, skills = []
    [[robots]]     id = "r1", class = "std", pose = [1.2, 3.0], mode = "active"   # charger = [x, y]
                   # speed/accel/radius/skills override the class

`FleetSpec.from_tables` turns those tables into frozen `RobotSpec`s (every error collected, each naming its
field), the launcher hands each agent the resolved spec as a file (`FleetSpec.to_dict`, JSON), the agent
registers it with the coordinator in its `Register` message (shared/msgs_fleet.py) and the coordinator
plans with `RobotSpec.robot()`. Adding a robot attribute touches this module and whatever consumes it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from shared.errors import SpecError, ValidationError
from shared.maps import OccupancyMap
from shared.model import Mode, Point, Robot, RobotClass

__all__ = ["ClassSpec", "FleetSpec", "RobotSpec", "NAME_FORBIDDEN", "check_name"]

NAME_FORBIDDEN = "/*$?# "  # characters a robot id or namespace may not hold (they are key chunks)
CLASS_FIELDS = ("speed", "accel", "radius", "skills")
ROBOT_FIELDS = ("id", "class", "pose", "mode", "charger", "speed", "accel", "radius", "skills")


def check_name(v: object, what: str) -> str:
    """A robot id (or other key chunk): a non-empty string without any of NAME_FORBIDDEN."""
    if not isinstance(v, str) or not v or any(c in v for c in NAME_FORBIDDEN):
        raise ValidationError(f"{what} must be a non-empty name without '/', '*', '$', '?', '#' or spaces, "
                              f"got {v!r}")
    return v


def _positive(v: object, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValidationError(f"{what} must be a finite number > 0, got {v!r}")
    return float(v)


def _pt(v: object, what: str) -> Point:
    if (not isinstance(v, (list, tuple)) or len(v) != 2
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in v)):
        raise ValidationError(f"{what} must be [x, y] (two finite numbers), got {v!r}")
    return (float(v[0]), float(v[1]))


def _skills(v: object, what: str) -> tuple[str, ...]:
    if v is None:
        return ()
    if isinstance(v, str) or not isinstance(v, Iterable):
        raise ValidationError(f"{what} must be a list of skill names, got {v!r}")
    items = list(v)
    if not all(isinstance(s, str) and s for s in items):
        raise ValidationError(f"{what} must be a list of non-empty skill names, got {v!r}")
    return tuple(sorted(set(items)))


@dataclass(frozen=True, slots=True)
class ClassSpec:
    """A named robot class of a fleet config: the defaults its robots inherit.

    Attributes:
        name: the class's name in the config (`[classes.<name>]`).
        speed: maximum speed, m/s.
        accel: maximum acceleration, m/s².
        radius: footprint radius, m.
        skills: what its robots can carry (a task needing skills S goes to robots whose skills hold S).
    """

    name: str
    speed: float = 1.0
    accel: float = 1.0
    radius: float = 0.3
    skills: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        what = f"classes.{self.name}"
        for k in ("speed", "accel", "radius"):
            object.__setattr__(self, k, _positive(getattr(self, k), f"{what}.{k}"))
        object.__setattr__(self, "skills", _skills(self.skills, f"{what}.skills"))


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """One robot: everything the agent drives with and the coordinator plans with. Validated on
    construction (so on decode from the wire and from a spec file too).

    Attributes:
        id: unique in the fleet; a key chunk (no '/', '*', '$', '?', '#', spaces).
        pose: spawn pose (x, y), m, in the map's frame.
        speed: maximum speed, m/s (plans use a fraction of it, the coordinator's speed factor).
        accel: maximum acceleration, m/s².
        radius: footprint radius, m: its own map inflation, hence its own path distances.
        skills: sorted skill names.
        mode: how it starts: ACTIVE, or REST (at its charger until woken). Never FAILED.
        charger: where it rests (x, y), m; None: the map's nearest charging station, chosen by the agent.
        cls: the name of its class in the fleet config ("" when it names none).
    """

    id: str
    pose: Point
    speed: float = 1.0
    accel: float = 1.0
    radius: float = 0.3
    skills: tuple[str, ...] = ()
    mode: Mode = Mode.ACTIVE
    charger: Point | None = None
    cls: str = ""

    def __post_init__(self) -> None:
        what = f"robot {self.id!r}"
        check_name(self.id, "robot id")
        object.__setattr__(self, "pose", _pt(self.pose, f"{what}: pose"))
        for k in ("speed", "accel", "radius"):
            object.__setattr__(self, k, _positive(getattr(self, k), f"{what}: {k}"))
        object.__setattr__(self, "skills", _skills(self.skills, f"{what}: skills"))
        try:
            mode = Mode(self.mode)
        except ValueError:
            raise ValidationError(f"{what}: mode must be 'active' or 'rest', got {self.mode!r}") from None
        if mode == Mode.FAILED:
            raise ValidationError(f"{what}: mode must be 'active' or 'rest', got 'failed'")
        object.__setattr__(self, "mode", mode)
        if self.charger is not None:
            object.__setattr__(self, "charger", _pt(self.charger, f"{what}: charger"))

    @property
    def robot_class(self) -> RobotClass:
        """Its planning class: robots of equal speed, radius and skills share subsequent-task costs."""
        return RobotClass(self.speed, self.radius, self.skills)

    def robot(self, pose: Point | None = None, available_at: float | None = None,
              mode: Mode | None = None) -> Robot:
        """The planning model's Robot, free at `pose` (default: its spawn pose) from `available_at`."""
        return Robot(self.id, tuple(pose) if pose is not None else self.pose, self.speed,  # type: ignore[arg-type]
                     self.radius, frozenset(self.skills), self.mode if mode is None else Mode(mode), available_at)

    def with_(self, **changes: Any) -> RobotSpec:
        """A copy with some fields changed, validated again."""
        return replace(self, **changes)

    def check_on(self, omap: OccupancyMap) -> None:
        """Its pose and charger must be free map cells with room for its footprint (ValidationError)."""
        omap.check_point(self.pose, f"robot {self.id!r}: pose", self.radius)
        if self.charger is not None:
            omap.check_point(self.charger, f"robot {self.id!r}: charger", self.radius)

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain data (JSON, TOML tables); `from_dict` reads it back."""
        d: dict[str, Any] = {"id": self.id, "pose": list(self.pose), "speed": self.speed, "accel": self.accel,
                             "radius": self.radius, "skills": list(self.skills), "mode": self.mode.value}
        if self.charger is not None:
            d["charger"] = list(self.charger)
        if self.cls:
            d["class"] = self.cls
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RobotSpec:
        """A spec from `to_dict`'s shape (every field but id and pose optional); unknown fields are errors."""
        what = f"robot {d.get('id', '?')!r}" if isinstance(d, Mapping) else "robot"
        if not isinstance(d, Mapping):
            raise ValidationError(f"{what} must be a table, got {type(d).__name__}")
        extra = sorted(set(d) - set(ROBOT_FIELDS))
        if extra:
            raise ValidationError(f"{what}: unknown field(s) {extra}; allowed: {sorted(ROBOT_FIELDS)}")
        for k in ("id", "pose"):
            if k not in d:
                raise ValidationError(f"{what}: missing field {k!r}")
        kw = {k: d[k] for k in ("speed", "accel", "radius", "skills", "mode", "charger") if k in d}
        return cls(id=d["id"], pose=d["pose"], cls=str(d.get("class", "")), **kw)


@dataclass(frozen=True, slots=True)
class FleetSpec:
    """Every robot of a fleet, in config order, and the classes they were made from.

    Attributes:
        robots: the robots, ids distinct.
        classes: the named classes of the config, by name.
    """

    robots: tuple[RobotSpec, ...]
    classes: Mapping[str, ClassSpec] = field(default_factory=dict)

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for r in self.robots:
            if r.id in seen:
                raise ValidationError(f"robot {r.id!r}: duplicate robot id")
            seen.add(r.id)

    def robot(self, rid: str) -> RobotSpec:
        """The robot named `rid` (ValidationError naming the fleet's ids when there is none)."""
        for r in self.robots:
            if r.id == rid:
                return r
        raise ValidationError(f"no robot {rid!r} in the fleet spec; robots: {[r.id for r in self.robots]}")

    @classmethod
    def from_tables(cls, classes: object, robots: object, omap: OccupancyMap | None) -> FleetSpec:
        """The fleet of a config's `[classes.*]` and `[[robots]]` tables (SpecError lists every error).

        A robot's pose or charger may be [x, y] or a station name of the map. With a map, poses and chargers
        are checked against it (free, with room for the footprint), and robots that name no charger get the
        nearest free charging station, each a different one while there are enough."""
        errors: list[str] = []
        named: dict[str, ClassSpec] = {}
        if not isinstance(classes, Mapping):
            errors.append("classes must be a table of named classes, e.g. [classes.std]")
            classes = {}
        for name, c in classes.items():
            if not isinstance(c, Mapping):
                errors.append(f"classes.{name} must be a table, got {type(c).__name__}")
                continue
            extra = sorted(set(c) - set(CLASS_FIELDS))
            if extra:
                errors.append(f"classes.{name}: unknown field(s) {extra}; allowed: {sorted(CLASS_FIELDS)}")
            try:
                named[name] = ClassSpec(name, **{k: c[k] for k in CLASS_FIELDS if k in c})
            except ValidationError as e:
                errors.append(str(e))
        if not isinstance(robots, list) or not robots:
            errors.append("robots: at least one [[robots]] entry is needed")
            robots = []
        specs: list[RobotSpec] = []
        seen: set[str] = set()
        for i, r in enumerate(robots):
            what = f"robots[{i}]"
            if not isinstance(r, Mapping):
                errors.append(f"{what} must be a table, got {type(r).__name__}")
                continue
            extra = sorted(set(r) - set(ROBOT_FIELDS))
            if extra:
                errors.append(f"{what}: unknown field(s) {extra}; allowed: {sorted(ROBOT_FIELDS)}")
                continue
            try:
                rid = check_name(r.get("id"), f"{what}: id")
            except ValidationError as e:
                errors.append(str(e))
                continue
            what = f"robot {rid!r}"
            if rid in seen:
                errors.append(f"{what}: duplicate robot id")
                continue
            seen.add(rid)
            base: dict[str, Any] = {}
            if "class" in r:
                if r["class"] not in named:
                    if r["class"] not in classes:
                        errors.append(f"{what}: unknown class {r['class']!r}; defined: {sorted(classes)}")
                    continue
                c = named[r["class"]]
                base = {"speed": c.speed, "accel": c.accel, "radius": c.radius, "skills": c.skills}
            base.update({k: r[k] for k in CLASS_FIELDS if k in r})
            if "pose" not in r:
                errors.append(f"{what}: missing field 'pose'")
                continue
            points = {}
            bad = False
            for k in ("pose", "charger"):
                if k in r:
                    try:
                        points[k] = _station_or_point(r[k], omap, f"{what}: {k}")
                    except ValidationError as e:
                        errors.append(str(e))
                        bad = True
            if bad:
                continue
            try:
                spec = RobotSpec(rid, points["pose"], mode=r.get("mode", Mode.ACTIVE), charger=points.get("charger"),
                                 cls=str(r.get("class", "")), **base)
                if omap is not None:
                    spec.check_on(omap)
            except ValidationError as e:
                errors.append(str(e))
                continue
            specs.append(spec)
        if errors:
            raise SpecError(errors)
        if omap is not None:
            specs = _assign_chargers(specs, omap)
        return cls(tuple(specs), named)

    def to_dict(self) -> dict[str, Any]:
        """The resolved fleet as plain data: every robot complete (classes already applied)."""
        return {"robots": [r.to_dict() for r in self.robots]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FleetSpec:
        """A fleet from `to_dict`'s shape."""
        if not isinstance(d, Mapping) or not isinstance(d.get("robots"), list):
            raise ValidationError("a fleet spec is a table with a list 'robots'")
        return cls(tuple(RobotSpec.from_dict(r) for r in d["robots"]))

    def save(self, path: str | Path) -> None:
        """Write the resolved fleet as JSON (the file `jitfleet agent --fleet FILE --id ID` reads)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> FleetSpec:
        """Read a fleet spec file written by `save` (ValidationError naming the file on any problem)."""
        p = Path(path)
        try:
            return cls.from_dict(json.loads(p.read_text()))
        except FileNotFoundError:
            raise ValidationError(f"{p}: no such fleet spec file") from None
        except (OSError, json.JSONDecodeError) as e:
            raise ValidationError(f"{p}: not a readable fleet spec: {e}") from None
        except ValidationError as e:
            raise ValidationError(f"{p}: {e}") from None


def _station_or_point(v: object, omap: OccupancyMap | None, what: str) -> Point:
    if isinstance(v, str):
        if omap is None:
            raise ValidationError(f"{what}: station {v!r} needs a map")
        for named in omap.stations.values():
            if v in named:
                x, y = named[v]
                return (float(x), float(y))
        raise ValidationError(f"{what}: no station named {v!r} on the map")
    return _pt(v, what)


def _assign_chargers(specs: list[RobotSpec], omap: OccupancyMap) -> list[RobotSpec]:
    """Robots without a charger get the nearest charging station no other robot has, in config order."""
    stations = list(omap.station_points("charging").values())
    taken = {r.charger for r in specs if r.charger is not None}
    out = []
    for r in specs:
        if r.charger is None:
            free = [s for s in stations if s not in taken]
            if free:
                pose = r.pose
                best = min(free, key=lambda s: math.hypot(s[0] - pose[0], s[1] - pose[1]))
                taken.add(best)
                r = r.with_(charger=best)
        out.append(r)
    return out
