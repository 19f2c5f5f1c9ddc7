"""PJITD domain types: tasks, robots, robot classes (docs/design.md §1). Pure: no transport, physics or storage."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

from shared.errors import ValidationError

Point = tuple[float, float]


class Mode(str, Enum):  # noqa: UP042 (a StrEnum would change what str() and logs print for a mode)
    """A robot's mode: active (may work), rest (at its charger until woken), failed (out of the fleet)."""

    ACTIVE = "active"
    REST = "rest"
    FAILED = "failed"


def _point(value: Any, what: str) -> Point:
    try:
        x, y = value
        x, y = float(x), float(y)
    except (TypeError, ValueError):
        raise ValidationError(f"{what} must be a pair [x, y] of numbers, got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValidationError(f"{what} must be finite, got {value!r}")
    return (x, y)


def _number(value: Any, what: str, *, minimum: float | None = 0.0, positive: bool = False) -> float:
    if isinstance(value, bool):
        raise ValidationError(f"{what} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValidationError(f"{what} must be finite, got {value!r}")
    if positive and v <= 0:
        raise ValidationError(f"{what} must be > 0, got {v:g}")
    if minimum is not None and v < minimum:
        raise ValidationError(f"{what} must be >= {minimum:g}, got {v:g}")
    return v


def _skills(value: Any, what: str) -> frozenset[str]:
    if value is None:
        return frozenset()
    if isinstance(value, str) or not isinstance(value, Iterable):
        raise ValidationError(f"{what} must be a list of skill names, got {value!r}")
    out = []
    for s in value:
        if not isinstance(s, str) or not s:
            raise ValidationError(f"{what} must hold non-empty strings, got {s!r}")
        out.append(s)
    return frozenset(out)


def _check_keys(data: Any, allowed: set[str], required: set[str], what: str) -> None:
    if not isinstance(data, dict):
        raise ValidationError(f"{what} must be a table/object, got {type(data).__name__}")
    unknown = set(data) - allowed
    if unknown:
        raise ValidationError(f"{what}: unknown field(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    missing = required - set(data)
    if missing:
        raise ValidationError(f"{what}: missing field(s) {sorted(missing)}")


@dataclass(frozen=True, slots=True)
class Task:
    """T_j = (P_j, τl_j, D_j, tD_j, τu_j, Q(T_j)): deliver at exactly `delivery_time`, busy until `finish_time`."""

    id: str
    pickup: Point
    delivery: Point
    delivery_time: float
    load_time: float = 0.0
    unload_time: float = 0.0
    skills: frozenset[str] = frozenset()

    @property
    def finish_time(self) -> float:
        """World time the robot is free again: the delivery time plus the unloading time, s."""
        return self.delivery_time + self.unload_time

    FIELDS = ("id", "pickup", "delivery", "delivery_time", "load_time", "unload_time", "skills")

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, now: float | None = None) -> Task:
        """A validated task from its dict form; with `now`, its delivery time must be after it."""
        what = f"task {d.get('id', '?')!r}" if isinstance(d, dict) else "task"
        _check_keys(d, set(cls.FIELDS), {"id", "pickup", "delivery", "delivery_time"}, what)
        if not isinstance(d["id"], str) or not d["id"]:
            raise ValidationError(f"{what}: id must be a non-empty string")
        t = cls(
            id=d["id"],
            pickup=_point(d["pickup"], f"{what}: pickup"),
            delivery=_point(d["delivery"], f"{what}: delivery"),
            delivery_time=_number(d["delivery_time"], f"{what}: delivery_time", minimum=None),
            load_time=_number(d.get("load_time", 0.0), f"{what}: load_time"),
            unload_time=_number(d.get("unload_time", 0.0), f"{what}: unload_time"),
            skills=_skills(d.get("skills"), f"{what}: skills"),
        )
        if now is not None and t.delivery_time <= now:
            raise ValidationError(
                f"{what}: delivery_time {t.delivery_time:g} s is not after now ({now:g} s)"
            )
        return t

    def to_dict(self) -> dict[str, Any]:
        """The task as plain data (`from_dict` reads it back)."""
        return {
            "id": self.id,
            "pickup": list(self.pickup),
            "delivery": list(self.delivery),
            "delivery_time": self.delivery_time,
            "load_time": self.load_time,
            "unload_time": self.unload_time,
            "skills": sorted(self.skills),
        }


@dataclass(frozen=True, slots=True, order=True)
class RobotClass:
    """Robots of one class share speed, radius and skills, hence subsequent-task costs (docs/design.md §1)."""

    speed: float
    radius: float
    skills: tuple[str, ...]

    def can_do(self, task: Task) -> bool:
        """The class has every skill the task needs."""
        return task.skills <= set(self.skills)

    @property
    def label(self) -> str:
        """A short name: speed, radius and skills, e.g. v1/r0.3/cold."""
        sk = "+".join(self.skills) if self.skills else "-"
        return f"v{self.speed:g}/r{self.radius:g}/{sk}"


@dataclass(frozen=True, slots=True)
class Robot:
    """A robot and its availability: it is free at `pose` from time `available_at` (None = now)."""

    id: str
    pose: Point
    speed: float
    radius: float = 0.3
    skills: frozenset[str] = frozenset()
    mode: Mode = Mode.ACTIVE
    available_at: float | None = None

    FIELDS = ("id", "pose", "speed", "radius", "skills", "mode", "available_at")

    @property
    def robot_class(self) -> RobotClass:
        """Its class: robots of equal speed, radius and skills share subsequent-task costs."""
        return RobotClass(self.speed, self.radius, tuple(sorted(self.skills)))

    def can_do(self, task: Task) -> bool:
        """The robot has every skill the task needs."""
        return task.skills <= self.skills

    def available(self, now: float) -> float:
        """World time it can start new work: now, or later when it is busy until `available_at`."""
        return now if self.available_at is None else max(now, self.available_at)

    def with_(self, **changes: Any) -> Robot:
        """A copy with some fields changed."""
        return replace(self, **changes)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Robot:
        """A validated robot from its dict form."""
        what = f"robot {d.get('id', '?')!r}" if isinstance(d, dict) else "robot"
        _check_keys(d, set(cls.FIELDS), {"id", "pose", "speed"}, what)
        if not isinstance(d["id"], str) or not d["id"]:
            raise ValidationError(f"{what}: id must be a non-empty string")
        raw_mode = d.get("mode", "active")
        try:
            mode = Mode(raw_mode)
        except ValueError:
            raise ValidationError(
                f"{what}: mode must be one of {[m.value for m in Mode]}, got {raw_mode!r}"
            ) from None
        avail = d.get("available_at")
        return cls(
            id=d["id"],
            pose=_point(d["pose"], f"{what}: pose"),
            speed=_number(d["speed"], f"{what}: speed", positive=True),
            radius=_number(d.get("radius", 0.3), f"{what}: radius", positive=True),
            skills=_skills(d.get("skills"), f"{what}: skills"),
            mode=mode,
            available_at=None if avail is None else _number(avail, f"{what}: available_at", minimum=None),
        )

    def to_dict(self) -> dict[str, Any]:
        """The robot as plain data (`from_dict` reads it back)."""
        d: dict[str, Any] = {
            "id": self.id,
            "pose": list(self.pose),
            "speed": self.speed,
            "radius": self.radius,
            "skills": sorted(self.skills),
            "mode": self.mode.value,
        }
        if self.available_at is not None:
            d["available_at"] = self.available_at
        return d


def unique_ids(items: Iterable[Task | Robot], what: str) -> None:
    """ValidationError naming the first id that appears twice."""
    seen: set[str] = set()
    for it in items:
        if it.id in seen:
            raise ValidationError(f"duplicate {what} id {it.id!r}")
        seen.add(it.id)


@dataclass(slots=True)
class Fleet:
    """Robots grouped by class, in a stable order (classes sorted, robots in given order)."""

    robots: list[Robot]
    classes: list[RobotClass] = field(init=False)
    class_of: dict[str, int] = field(init=False)

    def __post_init__(self) -> None:
        self.classes = sorted({r.robot_class for r in self.robots})
        index = {c: i for i, c in enumerate(self.classes)}
        self.class_of = {r.id: index[r.robot_class] for r in self.robots}
