"""Shortest paths on an inflated occupancy grid: distance fields, path extraction, smoothing.

`Euclidean` and `GridPaths` share one small interface, the distance oracle, used by the cost builder,
the verifier and the agents:

    distances(source, targets) -> np.ndarray   # inf where unreachable
    distance(a, b) -> float
    path(a, b) -> list[Point] | None             # smoothed, from a to b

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
from typing import Protocol

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from shared.maps import OccupancyMap
from shared.model import Point

SQRT2 = math.sqrt(2.0)


class DistanceOracle(Protocol):
    def distances(self, source: Point, targets) -> np.ndarray: ...
    def distance(self, a: Point, b: Point) -> float: ...
    def matrix(self, sources, targets) -> np.ndarray: ...
    def path(self, a: Point, b: Point) -> list[Point] | None: ...


class Euclidean:
    """The open plane: straight-line distances and paths."""

    def distances(self, source: Point, targets) -> np.ndarray:
        t = np.asarray(targets, dtype=float).reshape(-1, 2)
        return np.hypot(t[:, 0] - source[0], t[:, 1] - source[1])

    def distance(self, a: Point, b: Point) -> float:
        return math.hypot(a[0] - b[0], a[1] - b[1])

    def matrix(self, sources, targets) -> np.ndarray:
        s = np.asarray(sources, dtype=float).reshape(-1, 2)
        t = np.asarray(targets, dtype=float).reshape(-1, 2)
        return np.hypot(s[:, None, 0] - t[None, :, 0], s[:, None, 1] - t[None, :, 1])

    def path(self, a: Point, b: Point) -> list[Point]:
        return [tuple(a), tuple(b)]


class FieldCache:
    """Byte-bounded LRU of distance fields keyed by (map name, map version, radius, source cell)."""

    def __init__(self, max_bytes: int = 512 * 2**20) -> None:
        self.max_bytes = max_bytes
        self._d: OrderedDict = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key):
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
                self.hits += 1
            else:
                self.misses += 1
            return v

    def put(self, key, value: np.ndarray) -> None:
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

    def __contains__(self, key) -> bool:  # a probe: not counted as a hit or a miss
        with self._lock:
            return key in self._d

    def __len__(self) -> int:
        return len(self._d)


FIELDS = FieldCache()


class GridPaths:
    """Distances and paths for one robot footprint on one map version."""

    def __init__(self, omap: OccupancyMap, radius: float, cache: FieldCache = FIELDS) -> None:
        self.map = omap
        self.radius = float(radius)
        self.cache = cache
        self.blocked = omap.inflated(radius)
        free = ~self.blocked
        rows, cols = free.shape
        self.node = np.full(free.shape, -1, dtype=np.int64)
        self.node[free] = np.arange(int(free.sum()))
        self.n_nodes = int(free.sum())
        self._flat = np.flatnonzero(free.ravel())  # node index -> flat cell index
        self.graph = self._build_graph(free)
        cache.drop_map(omap.name, omap.version)

    def _build_graph(self, free: np.ndarray):
        res = self.map.resolution
        src, dst, w = [], [], []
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
            src.append(self.node[rr + r0, cc + c0])
            dst.append(self.node[rr + r0 + dr, cc + c0 + dc])
            w.append(np.full(rr.size, cost))
        src, dst, w = np.concatenate(src), np.concatenate(dst), np.concatenate(w)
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

    def nodes_of(self, pts) -> np.ndarray:
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        rows, cols = self.map.cells_of(pts)
        H, W = self.node.shape
        inside = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
        out = np.full(len(pts), -1, dtype=np.int64)
        out[inside] = self.node[rows[inside], cols[inside]]
        for i in np.nonzero(out < 0)[0]:
            out[i] = self.node_of(tuple(pts[i]))
        return out

    # --- distances -----------------------------------------------------------------------------
    def field(self, source: Point) -> np.ndarray | None:
        """Distance from `source` to every free node (float32, inf = unreachable); None if off-graph."""
        s = self.node_of(source)
        if s < 0:
            return None
        return self.field_of_node(s)

    def field_of_node(self, s: int) -> np.ndarray:
        key = (self.map.name, self.map.version, round(self.radius, 6), s)
        f = self.cache.get(key)
        if f is None:
            f = dijkstra(self.graph, directed=True, indices=s, min_only=True).astype(np.float32)
            f.flags.writeable = False
            self.cache.put(key, f)
        return f

    def distances(self, source: Point, targets) -> np.ndarray:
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

    def matrix(self, sources, targets) -> np.ndarray:
        """Distances from each source to each target: one (cached) field per distinct source cell."""
        tn = self.nodes_of(targets)
        sn = self.nodes_of(sources)
        out = np.full((len(sn), len(tn)), np.inf)
        ok = tn >= 0
        rows_of: dict[int, np.ndarray] = {}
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
            return [tuple(a), tuple(b)]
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
        pts = [tuple(a)]
        for n in cells[1:-1]:
            rc = self._flat[n]
            pts.append(self.map.center_of(int(rc // W), int(rc % W)))
        pts.append(tuple(b))
        return self.smooth(pts)

    def _descend(self, f: np.ndarray, start: int, goal: int) -> list[int]:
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


def path_length(pts) -> float:
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:])))


_PLANNERS: "OrderedDict[tuple, GridPaths]" = OrderedDict()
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


def warm_fields(oracle: DistanceOracle, omap: OccupancyMap | None, points=(), stop=None) -> int:
    """Compute (and cache) the distance field of every station of `omap` and of `points`, so that the
    first plan rounds read fields instead of computing them (about 10 ms each on the bundled map).
    `stop`: an Event-like flag that ends it early. Returns the fields it has; 0 for the open plane."""
    field = getattr(oracle, "field", None)
    if field is None or omap is None:
        return 0
    pts = [tuple(p) for p in points]
    for kind in STATION_KINDS:
        pts += list(omap.station_points(kind).values())
    n = 0
    for p in pts:
        if stop is not None and stop.is_set():
            break
        if field(p) is not None:
            n += 1
    return n
