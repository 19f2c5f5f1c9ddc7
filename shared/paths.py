"""Shortest paths on an inflated occupancy grid: distance fields, path extraction, smoothing.

`Euclidean` and `GridPaths` share one small interface, the distance oracle, used by the cost builder,
the verifier and the agents:

    distances(source, targets) -> np.ndarray   # inf where unreachable
    distance(a, b) -> float
    matrix(sources, targets) -> np.ndarray     # [len(sources), len(targets)]
    path(a, b) -> list[Point] | None             # smoothed, from a to b

Every distance is in metres.

Grid graph: 8-connected over the free cells of the map inflated by the robot radius, diagonal moves only
where both orthogonal neighbours are free (no corner cutting). Distance fields are computed with
`scipy.sparse.csgraph.dijkstra` and cached per (map version, radius, source cell) in `FIELDS`, a
byte-bounded LRU shared by every planner in the process; a new map version gets new planners and the
old fields age out.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from typing import Any, Protocol, cast

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from shared.maps import OccupancyMap
from shared.model import Point

SQRT2 = math.sqrt(2.0)

Distances = npt.NDArray[np.float64]
Field = npt.NDArray[np.float32]
FieldKey = tuple[str, int, float, int]  # (map name, map version, radius rounded to 1e-6 m, source node)


def _as_point(p: Point) -> Point:
    # tuple() of a Point is a Point; mypy types it tuple[float, ...]. Callers also pass numpy rows.
    return cast(Point, tuple(p))


class DistanceOracle(Protocol):
    """Distances (metres) and paths for one robot footprint: `Euclidean` or `GridPaths`."""

    def distances(self, source: Point, targets: npt.ArrayLike) -> Distances:
        """Distance from `source` to each of `targets` [K, 2]; inf where unreachable."""
        ...

    def distance(self, a: Point, b: Point) -> float:
        """Distance from a to b; inf where unreachable."""
        ...

    def matrix(self, sources: npt.ArrayLike, targets: npt.ArrayLike) -> Distances:
        """Distances [len(sources), len(targets)]; inf where unreachable."""
        ...

    def path(self, a: Point, b: Point) -> list[Point] | None:
        """A polyline from a to b, or None if b is unreachable from a."""
        ...


class Euclidean:
    """The open plane: straight-line distances and paths."""

    def distances(self, source: Point, targets: npt.ArrayLike) -> Distances:
        """Straight-line distance from `source` to each of `targets` [K, 2]."""
        t = np.asarray(targets, dtype=float).reshape(-1, 2)
        return np.hypot(t[:, 0] - source[0], t[:, 1] - source[1])

    def distance(self, a: Point, b: Point) -> float:
        """Straight-line distance from a to b."""
        return math.hypot(a[0] - b[0], a[1] - b[1])

    def matrix(self, sources: npt.ArrayLike, targets: npt.ArrayLike) -> Distances:
        """Straight-line distances [len(sources), len(targets)]."""
        s = np.asarray(sources, dtype=float).reshape(-1, 2)
        t = np.asarray(targets, dtype=float).reshape(-1, 2)
        d: Distances = np.hypot(s[:, None, 0] - t[None, :, 0], s[:, None, 1] - t[None, :, 1])  # [S, T]
        return d

    def path(self, a: Point, b: Point) -> list[Point]:
        """The segment [a, b]."""
        return [_as_point(a), _as_point(b)]


class FieldCache:
    """Byte-bounded LRU of distance fields keyed by (map name, map version, radius, source cell)."""

    def __init__(self, max_bytes: int = 512 * 2**20) -> None:
        self.max_bytes = max_bytes
        self._d: OrderedDict[FieldKey, Field] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: FieldKey) -> Field | None:
        """The cached field for `key` (and mark it recently used), or None; counted as a hit or a miss."""
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
                self.hits += 1
            else:
                self.misses += 1
            return v

    def put(self, key: FieldKey, value: Field) -> None:
        """Cache `value` under `key` (a key already present keeps its field), evicting the least recently
        used fields while over `max_bytes` (the newest one always stays)."""
        with self._lock:
            if key in self._d:
                return
            self._d[key] = value
            self._bytes += value.nbytes
            while self._bytes > self.max_bytes and len(self._d) > 1:
                _, old = self._d.popitem(last=False)
                self._bytes -= old.nbytes

    def drop_map(self, name: str, keep_version: int) -> None:
        """Invalidate fields of other versions of map `name` (called when the map changes)."""
        with self._lock:
            for k in [k for k in self._d if k[0] == name and k[1] != keep_version]:
                self._bytes -= self._d.pop(k).nbytes

    def __contains__(self, key: object) -> bool:  # a probe: not counted as a hit or a miss
        with self._lock:
            return key in self._d

    def __len__(self) -> int:
        return len(self._d)


FIELDS = FieldCache()


class GridPaths:
    """Distances and paths for one robot footprint on one map version."""

    def __init__(self, omap: OccupancyMap, radius: float, cache: FieldCache = FIELDS) -> None:
        """Build the grid graph of `omap` inflated by `radius` metres; fields go to and from `cache`."""
        self.map = omap
        self.radius = float(radius)
        self.cache = cache
        self.blocked = omap.inflated(radius)
        free = ~self.blocked
        self.node: npt.NDArray[np.int64] = np.full(free.shape, -1, dtype=np.int64)
        self.node[free] = np.arange(int(free.sum()))
        self.n_nodes = int(free.sum())
        self._flat = np.flatnonzero(free.ravel())  # node index -> flat cell index
        self.graph = self._build_graph(free)
        cache.drop_map(omap.name, omap.version)

    def _build_graph(self, free: npt.NDArray[np.bool_]) -> Any:  # a scipy CSR matrix (scipy has no stubs)
        res = self.map.resolution
        srcs: list[npt.NDArray[np.int64]] = []
        dsts: list[npt.NDArray[np.int64]] = []
        ws: list[npt.NDArray[np.float64]] = []
        H, W = free.shape
        # Four directions suffice for an undirected graph: E, N, NE, NW.
        for dr, dc, cost in ((0, 1, res), (1, 0, res), (1, 1, res * SQRT2), (1, -1, res * SQRT2)):
            r0, r1 = 0, H - dr
            c0, c1 = max(0, -dc), W - max(0, dc)
            a = free[r0:r1, c0:c1]
            b = free[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
            ok = a & b
            if dr and dc:  # no corner cutting: both orthogonal neighbours must be free
                ok &= free[r0 + dr:r1 + dr, c0:c1] & free[r0:r1, c0 + dc:c1 + dc]
            rr, cc = np.nonzero(ok)
            srcs.append(self.node[rr + r0, cc + c0])
            dsts.append(self.node[rr + r0 + dr, cc + c0 + dc])
            ws.append(np.full(rr.size, cost))
        src, dst, w = np.concatenate(srcs), np.concatenate(dsts), np.concatenate(ws)
        # Stored symmetric (both directions), so that each field is a directed search: scipy's
        # undirected mode would symmetrise the graph again on every call (about 1.5 ms on 100k nodes).
        g = coo_matrix((np.concatenate([w, w]), (np.concatenate([src, dst]), np.concatenate([dst, src]))),
                       shape=(self.n_nodes, self.n_nodes)).tocsr()
        g.sort_indices()
        return g

    # --- snapping points to graph nodes --------------------------------------------------------
    def node_of(self, p: Point) -> int:
        """The free node for p: its own cell, else the nearest free cell within one cell; -1 if none."""
        r, c = self.map.cell_of(p)
        H, W = self.node.shape
        if 0 <= r < H and 0 <= c < W and self.node[r, c] >= 0:
            return int(self.node[r, c])
        best, best_d = -1, math.inf
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if 0 <= rr < H and 0 <= cc < W and self.node[rr, cc] >= 0:
                    d = math.hypot(dr, dc)
                    if d < best_d:
                        best, best_d = int(self.node[rr, cc]), d
        return best

    def nodes_of(self, pts: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """`node_of` for each of the points [K, 2] (metres)."""
        xy = np.asarray(pts, dtype=float).reshape(-1, 2)
        rows, cols = self.map.cells_of(xy)
        H, W = self.node.shape
        inside = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
        out = np.full(len(xy), -1, dtype=np.int64)
        out[inside] = self.node[rows[inside], cols[inside]]
        for i in np.nonzero(out < 0)[0]:
            out[i] = self.node_of(_as_point(xy[i]))
        return out

    # --- distances -----------------------------------------------------------------------------
    def field(self, source: Point) -> Field | None:
        """Distance from `source` to every free node (float32, inf = unreachable); None if off-graph."""
        s = self.node_of(source)
        if s < 0:
            return None
        return self.field_of_node(s)

    def field_of_node(self, s: int) -> Field:
        """Distance from node `s` to every free node (float32, inf = unreachable), cached in `cache`."""
        key = (self.map.name, self.map.version, round(self.radius, 6), s)
        f = self.cache.get(key)
        if f is None:
            f = dijkstra(self.graph, directed=True, indices=s, min_only=True).astype(np.float32)
            f.flags.writeable = False
            self.cache.put(key, f)
        return f

    def distances(self, source: Point, targets: npt.ArrayLike) -> Distances:
        """Shortest-path distance from `source` to each of `targets` [K, 2]; inf where unreachable."""
        tn = self.nodes_of(targets)
        out = np.full(len(tn), np.inf)
        f = self.field(source)
        if f is None:
            return out
        ok = tn >= 0
        out[ok] = f[tn[ok]]
        return out

    def distance(self, a: Point, b: Point) -> float:
        """d(a, b) = d(b, a) on this undirected graph: read whichever endpoint's field is cached."""
        sa, sb = self.node_of(a), self.node_of(b)
        if sa < 0 or sb < 0:
            return math.inf
        key = (self.map.name, self.map.version, round(self.radius, 6))
        if key + (sb,) in self.cache and key + (sa,) not in self.cache:
            return float(self.field_of_node(sb)[sa])
        return float(self.field_of_node(sa)[sb])

    def matrix(self, sources: npt.ArrayLike, targets: npt.ArrayLike) -> Distances:
        """Distances from each source to each target: one (cached) field per distinct source cell."""
        tn = self.nodes_of(targets)
        sn = self.nodes_of(sources)
        out = np.full((len(sn), len(tn)), np.inf)
        ok = tn >= 0
        rows_of: dict[int, Distances] = {}
        for i, s in enumerate(sn):
            if s < 0:
                continue
            row = rows_of.get(int(s))
            if row is None:
                row = np.full(len(tn), np.inf)
                row[ok] = self.field_of_node(int(s))[tn[ok]]
                rows_of[int(s)] = row
            out[i] = row
        return out

    # --- paths -----------------------------------------------------------------------------------
    def path(self, a: Point, b: Point) -> list[Point] | None:
        """A smoothed collision-free polyline from a to b, or None if b is unreachable from a."""
        sa, sb = self.node_of(a), self.node_of(b)
        if sa < 0 or sb < 0:
            return None
        if sa == sb:
            return [_as_point(a), _as_point(b)]
        # Descend whichever endpoint's field is cached (the graph is undirected): a robot that starts a
        # move usually has its own pose's field from costing its rows, and a new goal's would cost a search.
        key = (self.map.name, self.map.version, round(self.radius, 6))
        if key + (sb,) not in self.cache and key + (sa,) in self.cache:
            f = self.field_of_node(sa)
            if not np.isfinite(f[sb]):
                return None
            cells = self._descend(f, sb, sa)[::-1]
        else:
            f = self.field_of_node(sb)
            if not np.isfinite(f[sa]):
                return None
            cells = self._descend(f, sa, sb)
        W = self.node.shape[1]
        pts = [_as_point(a)]
        for n in cells[1:-1]:
            rc = self._flat[n]
            pts.append(self.map.center_of(int(rc // W), int(rc % W)))
        pts.append(_as_point(b))
        return self.smooth(pts)

    def _descend(self, f: Field, start: int, goal: int) -> list[int]:
        """Walk from start to goal along decreasing distance (the field is from goal)."""
        Gt = self.graph  # symmetric: row n lists n's neighbours
        out = [start]
        n = start
        for _ in range(self.n_nodes):
            if n == goal:
                break
            lo, hi = Gt.indptr[n], Gt.indptr[n + 1]
            nbrs = Gt.indices[lo:hi]
            tot = f[nbrs] + Gt.data[lo:hi]
            n = int(nbrs[int(np.argmin(tot))])
            out.append(n)
        return out

    def segment_free(self, a: Point, b: Point) -> bool:
        """True if the straight segment a-b stays in free cells of the inflated grid."""
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        n = max(2, int(length / (0.5 * self.map.resolution)) + 2)
        t = np.linspace(0.0, 1.0, n)
        pts = np.column_stack((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
        rows, cols = self.map.cells_of(pts)
        H, W = self.blocked.shape
        if rows.min() < 0 or cols.min() < 0 or rows.max() >= H or cols.max() >= W:
            return False
        return not self.blocked[rows, cols][1:-1].any()

    def smooth(self, pts: list[Point]) -> list[Point]:
        """Greedy line-of-sight shortcutting: from each kept point jump to the farthest visible one."""
        out = [pts[0]]
        i = 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self.segment_free(pts[i], pts[j]):
                j -= 1
            out.append(pts[j])
            i = j
        return out


def path_length(pts: Sequence[Point]) -> float:
    """Length of the polyline `pts` in metres (0 for fewer than two points)."""
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:], strict=False)))


# (id(map), map name, map version, radius rounded to 1e-6 m) -> planner; the 16 most recent.
_PLANNERS: OrderedDict[tuple[int, str, int, float], GridPaths] = OrderedDict()
_PLANNERS_LOCK = threading.Lock()


def oracle_for(omap: OccupancyMap | None, radius: float) -> DistanceOracle:
    """The distance oracle for a footprint: Euclidean without a map, else a (cached) GridPaths."""
    if omap is None:
        return Euclidean()
    key = (id(omap), omap.name, omap.version, round(float(radius), 6))
    with _PLANNERS_LOCK:
        p = _PLANNERS.get(key)
        if p is None:
            p = GridPaths(omap, radius)
            _PLANNERS[key] = p
            while len(_PLANNERS) > 16:
                _PLANNERS.popitem(last=False)
        return p


STATION_KINDS = ("pickup", "packing", "charging")


class StopFlag(Protocol):
    """An Event-like flag (e.g. `threading.Event`)."""

    def is_set(self) -> bool:
        """True once the caller wants the work to stop."""
        ...


def warm_fields(oracle: DistanceOracle, omap: OccupancyMap | None, points: Iterable[Point] = (),
                stop: StopFlag | None = None) -> int:
    """Compute (and cache) the distance field of every station of `omap` and of `points`, so that the
    first plan rounds read fields instead of computing them (about 10 ms each on the bundled map).
    `stop`: an Event-like flag that ends it early. Returns the fields it has; 0 for the open plane."""
    field = getattr(oracle, "field", None)
    if field is None or omap is None:
        return 0
    pts = [_as_point(p) for p in points]
    for kind in STATION_KINDS:
        pts += list(omap.station_points(kind).values())
    n = 0
    for p in pts:
        if stop is not None and stop.is_set():
            break
        if field(p) is not None:
            n += 1
    return n
