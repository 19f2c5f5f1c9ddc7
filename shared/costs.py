"""Cost rows of the paper's Eq. 2-5, per robot (first task) and per class (subsequent tasks).

Robots of one class (equal speed, radius and skills) share their subsequent-task costs. Distances are
path lengths in metres on the map inflated by the robot's radius (or the open plane), times in seconds
of world time, speeds in m/s.

Values in a cost matrix: a finite distance where the move is feasible, `kappa` where it is infeasible
(late or missing skills), `inf` where T_j is not after T_k. A `Problem` bundles what the solvers need:
robots, tasks, classes and the matrices, plus the raw first-task distances and lateness used to explain
rejections.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, TypeAlias, TypeVar

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from shared.maps import OccupancyMap
from shared.model import Fleet, Mode, Robot, RobotClass, Task
from shared.paths import DistanceOracle, oracle_for

KAPPA = 1.0e6  # the finite "infeasible" cost; any entry >= kappa is infeasible

FloatArray = npt.NDArray[np.float64]
# A class's subsequent costs: a dense FloatArray [M, M], or for large instances a scipy.sparse CSR array of
# candidate edges (`sparse_subsequent`). scipy has no type stubs, so the union can only be spelled Any.
SubsequentMatrix: TypeAlias = Any

_G = TypeVar("_G", bound=np.generic)


def _task_arrays(tasks: list[Task]) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    P = np.array([t.pickup for t in tasks], dtype=float).reshape(-1, 2)
    D = np.array([t.delivery for t in tasks], dtype=float).reshape(-1, 2)
    tD = np.array([t.delivery_time for t in tasks], dtype=float)
    tl = np.array([t.load_time for t in tasks], dtype=float)
    tu = np.array([t.unload_time for t in tasks], dtype=float)
    return P, D, tD, tl, tu


def task_legs(tasks: list[Task], oracle: DistanceOracle) -> FloatArray:
    """d(P_j, D_j) in metres for every task, read from D_j's field when neither end's is cached (the graph is
    undirected): the subsequent rows need D_j's field anyway, so a task with two new points costs one
    field, not two."""
    return np.array([oracle.distance(t.delivery, t.pickup) for t in tasks], dtype=float)


def skills_mask(skills: Iterable[str], tasks: list[Task]) -> npt.NDArray[np.bool_]:
    """Per task: True if `skills` cover every skill the task needs."""
    s = set(skills)
    return np.array([t.skills <= s for t in tasks], dtype=bool)


@dataclass(slots=True)
class FirstRow:
    """One robot's first-task row over the M tasks (see `first_row`)."""

    cost: FloatArray  # [M] d1, or kappa
    distance: FloatArray  # [M] raw d1 in metres (inf = unreachable)
    late: FloatArray  # [M] seconds by which the robot would miss tD_j going there first (<= 0: on time)


def first_row(robot: Robot, tasks: list[Task], oracle: DistanceOracle, now: float,
              speed_factor: float = 1.0, kappa: float = KAPPA, legs: FloatArray | None = None) -> FirstRow:
    """Robot i's first-task row: d1 = d(p_i, P_j) + d(P_j, D_j); kappa if late or missing skills.

    Late means robot.available(now) + d1 / (speed * speed_factor) + tl_j > tD_j (world time, seconds;
    speed in m/s, distances in metres). `legs`: precomputed `task_legs`.
    """
    if not tasks:
        z = np.zeros(0)
        return FirstRow(z, z, z)
    P, D, tD, tl, _ = _task_arrays(tasks)
    legs = task_legs(tasks, oracle) if legs is None else legs
    d1 = oracle.distances(robot.pose, P) + legs
    v = robot.speed * speed_factor
    with np.errstate(invalid="ignore"):
        late = robot.available(now) + d1 / v + tl - tD
    ok = skills_mask(robot.skills, tasks) & np.isfinite(d1) & (late <= 1e-9)
    return FirstRow(np.where(ok, d1, kappa), d1, late)


def subsequent_rows(cls: RobotClass, tasks: list[Task], rows: Iterable[int], oracle: DistanceOracle,
                    speed_factor: float = 1.0, kappa: float = KAPPA,
                    legs: FloatArray | None = None) -> FloatArray:
    """Class rows C^s[k, :] for k in `rows`: d2 = d(D_k, P_j) + d(P_j, D_j).

    inf where slack = tD_j - (tD_k + tu_k + tl_j) <= 0 or the class cannot do T_k at all (the row can
    never be used); kappa where d2 / V > slack or the class lacks T_j's skills; d2 otherwise
    (V = cls.speed * speed_factor in m/s, slack in seconds, d2 in metres).
    """
    rows = np.asarray(list(rows), dtype=np.int64)
    M = len(tasks)
    if M == 0 or rows.size == 0:
        return np.zeros((rows.size, M))
    P, D, tD, tl, tu = _task_arrays(tasks)
    legs = task_legs(tasks, oracle) if legs is None else legs
    if hasattr(oracle, "matrix"):
        dd = oracle.matrix(D[rows], P)
    else:
        dd = np.vstack([oracle.distances(tuple(D[k]), P) for k in rows])
    d2 = dd + legs[None, :]
    slack = tD[None, :] - (tD[rows, None] + tu[rows, None] + tl[None, :])
    v = cls.speed * speed_factor
    can = skills_mask(cls.skills, tasks)
    with np.errstate(invalid="ignore"):
        feasible = can[None, :] & np.isfinite(d2) & (d2 / v <= slack + 1e-9)
    out = np.where(feasible, d2, kappa)
    out[slack <= 0] = np.inf
    out[~can[rows], :] = np.inf
    return out


@dataclass(slots=True)
class Problem:
    """One assignment problem: who can do what, at what cost.

    Every task gets one predecessor: a robot's start (its row of `first`) or another task (a row of the
    subsequent matrix of the class of the robot doing that task), or it is rejected. Costs are metres
    (or `kappa` / inf, see the module docstring); `now` is world time in seconds.
    """

    robots: list[Robot]  # candidates: active and rest robots (failed ones are left out)
    tasks: list[Task]
    first: FloatArray  # [N, M]
    subsequent: list[SubsequentMatrix]  # per class: [M, M], dense or sparse candidates
    kappa: float = KAPPA
    now: float = 0.0
    speed_factor: float = 1.0  # the planning fraction of each robot's maximum speed
    first_distance: FloatArray | None = None  # raw d1 for explanations (None when costs were given)
    first_late: FloatArray | None = None  # seconds late going first (None when costs were given)
    oracles: list[DistanceOracle] | None = None  # per class, for the verifier (None: verify against the matrices)
    fleet: Fleet = field(init=False)
    _class_index: npt.NDArray[np.int64] | None = field(init=False, default=None, repr=False, compare=False)
    _rest: npt.NDArray[np.bool_] | None = field(init=False, default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.fleet = Fleet(self.robots)
        N, M = len(self.robots), len(self.tasks)
        if self.first.shape != (N, M):
            raise ValueError(f"first-task matrix must be {N}x{M}, got {self.first.shape}")
        if len(self.subsequent) != len(self.fleet.classes):
            raise ValueError(
                f"need one subsequent matrix per robot class ({len(self.fleet.classes)}), got {len(self.subsequent)}"
            )
        for s in self.subsequent:
            if s.shape != (M, M):
                raise ValueError(f"subsequent matrices must be {M}x{M}, got {s.shape}")

    @property
    def classes(self) -> list[RobotClass]:
        """The fleet's robot classes, in the order of `subsequent`."""
        return self.fleet.classes

    # Both are read-only arrays built once: the robots (and their fleet) are fixed at construction,
    # and the heterogeneous label search asks for them on every score.
    def robot_class_index(self) -> npt.NDArray[np.int64]:
        """Per robot (in `robots` order): the index of its class (read-only)."""
        if self._class_index is None:
            self._class_index = _frozen(np.array([self.fleet.class_of[r.id] for r in self.robots], dtype=np.int64))
        return self._class_index

    def is_rest(self) -> npt.NDArray[np.bool_]:
        """Per robot (in `robots` order): True if it is at rest (read-only)."""
        if self._rest is None:
            self._rest = _frozen(np.array([r.mode == Mode.REST for r in self.robots], dtype=bool))
        return self._rest


def _frozen(a: npt.NDArray[_G]) -> npt.NDArray[_G]:
    a.flags.writeable = False
    return a


DENSE_LIMIT = 300  # above this many tasks, subsequent costs are sparse candidates (rolling horizon)
DENSE_LIMIT_CLASSES = 1000  # the same with several robot classes: the label search re-solves per-class
#                             subsets many times, exact on dense matrices and small enough to stay cheap


def build_problem(robots: list[Robot], tasks: list[Task], now: float = 0.0,
                  omap: OccupancyMap | None = None, speed_factor: float = 1.0,
                  kappa: float = KAPPA, sparse: bool | None = None, candidates: int = 24) -> Problem:
    """All matrices from path distances on `omap` (inflated per class radius) or the open plane.

    Large instances (more than DENSE_LIMIT tasks, or sparse=True) get sparse subsequent matrices of
    candidate edges (`sparse_subsequent`), with the tasks sorted by delivery time. Failed robots are
    left out. `now` is world time in seconds; `speed_factor` the planning fraction of each robot's speed.
    """
    robots = [r for r in robots if r.mode != Mode.FAILED]
    fleet = Fleet(robots)
    limit = DENSE_LIMIT if len(fleet.classes) <= 1 else DENSE_LIMIT_CLASSES
    sparse = len(tasks) > limit if sparse is None else sparse
    if sparse:
        tasks = sorted(tasks, key=lambda t: t.delivery_time)
    oracles = [oracle_for(omap, c.radius) for c in fleet.classes]
    legs = [task_legs(tasks, o) for o in oracles]
    N, M = len(robots), len(tasks)
    first = np.empty((N, M))
    dist = np.empty((N, M))
    late = np.empty((N, M))
    for i, r in enumerate(robots):
        c = fleet.class_of[r.id]
        row = first_row(r, tasks, oracles[c], now, speed_factor, kappa, legs[c])
        first[i], dist[i], late[i] = row.cost, row.distance, row.late
    subsequent: list[SubsequentMatrix]
    if sparse:
        subsequent = [sparse_subsequent(c, tasks, oracles[ci], speed_factor, kappa, candidates, legs=legs[ci])
                      for ci, c in enumerate(fleet.classes)]
    else:
        subsequent = [subsequent_rows(c, tasks, range(M), oracles[ci], speed_factor, kappa, legs[ci])
                      for ci, c in enumerate(fleet.classes)]
    return Problem(robots, tasks, first, subsequent, kappa, now, speed_factor, dist, late, oracles)


def sparse_subsequent(cls: RobotClass, tasks: list[Task], oracle: DistanceOracle, speed_factor: float = 1.0,
                      kappa: float = KAPPA, k: int = 24, window: int | None = None, block: int = 512,
                      legs: FloatArray | None = None) -> SubsequentMatrix:
    """Candidate subsequent costs for large instances, without the M x M matrix (rolling horizon).

    For every task j, among the `window` tasks due last before it (default 8k), keep the feasible
    predecessors that are the k latest and the k cheapest. Returns a scipy CSR array [M, M] holding
    feasible d2 values only (absent = infeasible or pruned); tasks must be sorted by delivery time.
    """
    M = len(tasks)
    window = window or 8 * k
    P, D, tD, tl, tu = _task_arrays(tasks)
    if np.any(np.diff(tD) < 0):
        raise ValueError("sparse_subsequent needs tasks sorted by delivery time")
    legs = task_legs(tasks, oracle) if legs is None else legs
    can = skills_mask(cls.skills, tasks)
    v = cls.speed * speed_factor
    rows: list[npt.NDArray[np.int64]] = []
    cols: list[npt.NDArray[np.int64]] = []
    vals: list[FloatArray] = []
    for j0 in range(0, M, block):
        j1 = min(M, j0 + block)
        k0 = max(0, j0 - window)
        ks = np.arange(k0, j1)
        js = np.arange(j0, j1)
        dd = oracle.matrix(D[ks], P[js]) if hasattr(oracle, "matrix") else np.vstack(
            [oracle.distances(tuple(D[a]), P[js]) for a in ks])
        d2 = dd + legs[None, js]
        slack = tD[None, js] - (tD[ks, None] + tu[ks, None] + tl[None, js])
        with np.errstate(invalid="ignore"):
            ok = (slack > 0) & (d2 / v <= slack + 1e-9) & can[None, js] & can[ks, None] & np.isfinite(d2)
        # Only the `window` predecessors due last before each j.
        ok &= (ks[:, None] >= js[None, :] - window) & (ks[:, None] < js[None, :])
        cheap = np.where(ok, d2, np.inf)
        late = np.where(ok, -ks[:, None].astype(float), np.inf)
        keep = np.zeros(ok.shape, dtype=bool)
        kk = min(k, len(ks))
        for score in (cheap, late):
            idx = np.argpartition(score, kk - 1, axis=0)[:kk]
            keep[idx, np.broadcast_to(np.arange(len(js)), idx.shape)] = True
        keep &= ok
        r, c = np.nonzero(keep)
        rows.append(ks[r])
        cols.append(js[c])
        vals.append(d2[r, c])
    r, c, d = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    return sp.csr_array((d, (r, c)), shape=(M, M))
