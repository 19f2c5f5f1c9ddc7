"""Random PJITD instances and Poisson task streams, for tests, benchmarks, the demo and the RUF study."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np
import numpy.typing as npt

from shared.maps import OccupancyMap
from shared.model import Mode, Point, Robot, Task

ClassSpec = tuple[float, float, tuple[str, ...]]  # (speed m/s, radius m, skills)
Points = Sequence[Point] | npt.NDArray[np.float64]  # [K, 2], metres

# Robot classes used by the heterogeneous generators: (speed m/s, radius m, skills).
CLASSES: tuple[ClassSpec, ...] = (
    (1.0, 0.30, ()),
    (0.7, 0.45, ("heavy",)),
    (1.3, 0.25, ("cold",)),
)


def poisson_times(rate: float, duration: float, rng: np.random.Generator,
                  start: float = 0.0) -> npt.NDArray[np.float64]:
    """Sorted arrival times (seconds) of a Poisson process of `rate` per second on [start, start + duration)."""
    if rate <= 0 or duration <= 0:
        return np.zeros(0)
    n = rng.poisson(rate * duration)
    return np.sort(start + rng.uniform(0.0, duration, n))


def random_robots(n: int, rng: np.random.Generator, size: tuple[float, float] = (40.0, 25.0),
                  classes: Sequence[ClassSpec] = CLASSES[:1], rest_share: float = 0.0,
                  points: Points | None = None) -> list[Robot]:
    """n robots R0..R{n-1} cycling through `classes`, at uniform poses on [0, size] (metres) or cycling
    through `points`; each at rest with probability `rest_share`, else active."""
    robots = []
    for i in range(n):
        speed, radius, skills = classes[i % len(classes)]
        pose = cast(Point, tuple(points[i % len(points)])) if points is not None else (
            float(rng.uniform(0, size[0])), float(rng.uniform(0, size[1])))
        mode = Mode.REST if rng.random() < rest_share else Mode.ACTIVE
        robots.append(Robot(f"R{i}", pose, speed, radius, frozenset(skills), mode))
    return robots


def random_tasks(n: int, rng: np.random.Generator, size: tuple[float, float] = (40.0, 25.0), rate: float = 0.5,
                 now: float = 0.0, lead: tuple[float, float] = (30.0, 120.0), skills: Sequence[str] = (),
                 skill_share: float = 0.0, pickups: Points | None = None, deliveries: Points | None = None,
                 load: tuple[float, float] = (1.0, 3.0), unload: tuple[float, float] = (1.0, 3.0)) -> list[Task]:
    """n tasks whose delivery times form a Poisson stream of `rate`, each due `lead` seconds after it
    appears. Points are uniform on the plane, or drawn from `pickups`/`deliveries` (e.g. map stations).

    Times are seconds from `now`; a share `skill_share` of tasks needs one of `skills`; load and unload
    times are uniform in `load` and `unload` (seconds); `size` is the plane in metres.
    """
    appear = now + np.cumsum(rng.exponential(1.0 / rate, n)) if n else np.zeros(0)
    tasks = []
    for j in range(n):
        if pickups is not None:
            if deliveries is None:  # the TypeError len(None) raised here before; now it says why
                raise TypeError("random_tasks: pickups need deliveries")
            P = cast(Point, tuple(pickups[int(rng.integers(len(pickups)))]))
            D = cast(Point, tuple(deliveries[int(rng.integers(len(deliveries)))]))
        else:
            P = (float(rng.uniform(0, size[0])), float(rng.uniform(0, size[1])))
            D = (float(rng.uniform(0, size[0])), float(rng.uniform(0, size[1])))
        sk: frozenset[str] = frozenset()
        if skills and rng.random() < skill_share:
            sk = frozenset([skills[int(rng.integers(len(skills)))]])
        tD = float(appear[j] + rng.uniform(*lead))
        tasks.append(Task(f"T{j}", P, D, round(tD, 3), round(float(rng.uniform(*load)), 3),
                          round(float(rng.uniform(*unload)), 3), sk))
    return tasks


def station_points(omap: OccupancyMap, kind: str) -> list[Point]:
    """The (x, y) of every station of `kind` on `omap` (metres), sorted."""
    return sorted(omap.station_points(kind).values())


def heterogeneous(n_tasks: int, n_robots: int, seed: int, rate: float = 0.5, n_classes: int = 3,
                  skill_share: float = 0.4,
                  size: tuple[float, float] = (40.0, 25.0)) -> tuple[list[Robot], list[Task]]:
    """Robots of `n_classes` classes (different speed, radius, skills) and tasks of which a share needs a
    class's skill; the open plane. Returns (robots, tasks)."""
    rng = np.random.default_rng(seed)
    classes = CLASSES[:n_classes]
    skills = tuple(s for c in classes for s in c[2])
    robots = random_robots(n_robots, rng, size, classes)
    tasks = random_tasks(n_tasks, rng, size, rate=rate, skills=skills, skill_share=skill_share)
    return robots, tasks


def expected_busy_robots(rate: float, mean_task_s: float) -> int:
    """Little's law: robots busy on average for a stream of `rate` tasks of `mean_task_s` seconds each."""
    return max(1, math.ceil(rate * mean_task_s))
