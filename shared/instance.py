"""Instance files for offline planning (`jitfleet plan`): JSON or TOML, one schema.

    map = "maps/warehouse.yaml"   # optional, relative to the file; absent: the open plane (Euclidean)
    now = 0.0                     # optional
    speed_factor = 1.0            # optional planning fraction of each robot's maximum speed
    [[robots]]  id, pose [x, y], speed, radius, skills, mode (active|rest|failed), available_at
    [[tasks]]   id, pickup [x, y], delivery [x, y], delivery_time, load_time, unload_time, skills
    [costs]     optional explicit matrices replacing path distances:
                kappa = 1000            the value that means "infeasible"
                first = [[...], ...]    one row per robot (file order), one column per task; null = inf
                subsequent = [[...]]    one task x task matrix when all robots share a class, otherwise a
                                        table {robot id: matrix} giving each robot class's matrix
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.costs import KAPPA, Problem, build_problem
from shared.errors import ValidationError
from shared.maps import OccupancyMap
from shared.model import Fleet, Mode, Robot, Task, _check_keys, _number, unique_ids

TOP_FIELDS = {"map", "now", "speed_factor", "robots", "tasks", "costs", "name", "description"}


@dataclass(slots=True)
class Instance:
    """A validated offline planning instance (`now` in world seconds; see the module docstring)."""

    robots: list[Robot]
    tasks: list[Task]
    now: float = 0.0
    speed_factor: float = 1.0
    map: OccupancyMap | None = None
    costs: dict[str, Any] | None = None  # the file's [costs] table, checked by parse_instance
    name: str = "instance"

    def problem(self) -> Problem:
        """The assignment problem: path distances on `map` (or the open plane), or the explicit `costs`."""
        if self.costs is None:
            return build_problem(self.robots, self.tasks, self.now, self.map, self.speed_factor)
        return _explicit_problem(self, self.costs)


def load_instance(path: str | Path, speed_factor: float | None = None) -> Instance:
    """Read and validate an instance file; every error is a ValidationError with one clear line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValidationError(f"cannot read {path}: {e.strerror}") from None
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValidationError(f"{path} is not valid {path.suffix.lstrip('.').upper() or 'JSON'}: {e}") from None
    return parse_instance(data, base=path.parent, name=path.stem, speed_factor=speed_factor)


def parse_instance(data: dict[str, Any], base: Path = Path("."), name: str = "instance",
                   speed_factor: float | None = None) -> Instance:
    """Validate decoded instance data (JSON/TOML, not yet checked); a relative `map` is read from `base`.

    `speed_factor` overrides the file's. Every error is a ValidationError with one clear line.
    """
    _check_keys(data, TOP_FIELDS, {"robots", "tasks"}, "instance")
    now = _number(data.get("now", 0.0), "now", minimum=None)
    sf = _number(data.get("speed_factor", 1.0) if speed_factor is None else speed_factor,
                 "speed_factor", positive=True)
    if sf > 1.0:
        raise ValidationError(f"speed_factor must be in (0, 1] (a fraction of the maximum speed), got {sf:g}")
    if not isinstance(data["robots"], list) or not data["robots"]:
        raise ValidationError("instance: 'robots' must be a non-empty list")
    if not isinstance(data["tasks"], list):
        raise ValidationError("instance: 'tasks' must be a list")
    robots = [Robot.from_dict(r) for r in data["robots"]]
    tasks = [Task.from_dict(t, now=now) for t in data["tasks"]]
    unique_ids(robots, "robot")
    unique_ids(tasks, "task")
    omap = None
    if data.get("map"):
        mp = Path(data["map"])
        omap = OccupancyMap.load(mp if mp.is_absolute() else base / mp)
        for r in robots:
            omap.check_point(r.pose, f"robot {r.id}: pose")
        for t in tasks:
            omap.check_point(t.pickup, f"task {t.id}: pickup")
            omap.check_point(t.delivery, f"task {t.id}: delivery")
    inst = Instance(robots, tasks, now, sf, omap, data.get("costs"), name)
    if inst.costs is not None:
        _explicit_problem(inst, inst.costs)  # validate now, so that errors surface at load time
    return inst


def _matrix(value: Any, shape: tuple[int, int], what: str) -> npt.NDArray[np.float64]:
    if not isinstance(value, list) or len(value) != shape[0]:
        raise ValidationError(f"costs.{what} must have {shape[0]} rows, got "
                              f"{len(value) if isinstance(value, list) else type(value).__name__}")
    out = np.empty(shape)
    for i, row in enumerate(value):
        if not isinstance(row, list) or len(row) != shape[1]:
            raise ValidationError(f"costs.{what} row {i} must have {shape[1]} entries")
        for j, v in enumerate(row):
            out[i, j] = np.inf if v is None else _number(v, f"costs.{what}[{i}][{j}]")
    return out


def _explicit_problem(inst: Instance, costs: dict[str, Any]) -> Problem:
    _check_keys(costs, {"kappa", "first", "subsequent"}, {"first", "subsequent"}, "costs")
    kappa = _number(costs.get("kappa", KAPPA), "costs.kappa", positive=True)
    robots = [r for r in inst.robots if r.mode != Mode.FAILED]
    keep = [k for k, r in enumerate(inst.robots) if r.mode != Mode.FAILED]
    N, M = len(inst.robots), len(inst.tasks)
    first = _matrix(costs["first"], (N, M), "first")[keep]
    fleet = Fleet(robots)
    sub = costs["subsequent"]
    if isinstance(sub, list):
        if len(fleet.classes) != 1:
            raise ValidationError(
                f"costs.subsequent: the robots form {len(fleet.classes)} classes (speed, radius, skills); "
                "give a table {robot id: matrix} with one matrix per class")
        subsequent = [_matrix(sub, (M, M), "subsequent")]
    elif isinstance(sub, dict):
        by_class: dict[int, np.ndarray] = {}
        for rid, m in sub.items():
            if rid not in fleet.class_of:
                raise ValidationError(f"costs.subsequent: unknown robot id {rid!r}")
            by_class[fleet.class_of[rid]] = _matrix(m, (M, M), f"subsequent[{rid!r}]")
        missing = [c.label for i, c in enumerate(fleet.classes) if i not in by_class]
        if missing:
            raise ValidationError(f"costs.subsequent: no matrix for robot class(es) {missing}")
        subsequent = [by_class[i] for i in range(len(fleet.classes))]
    else:
        raise ValidationError("costs.subsequent must be a matrix or a table {robot id: matrix}")
    return Problem(robots, inst.tasks, first, subsequent, kappa, inst.now, inst.speed_factor)
