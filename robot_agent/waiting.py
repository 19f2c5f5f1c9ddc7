"""Where a robot that is early waits near its delivery station (pure: no Zenoh, no world).

A robot that waits ON the station point blocks any other robot due there before it. So an early robot
waits at a free cell `r_min`..`r_max` metres from the station, in its own inflated grid (shared.paths
GridPaths: `.map`, `.blocked`, `.segment_free`), in plain sight of the station (a straight free segment,
so it is not behind a shelf), away from other stations and other robots, and preferably hugging an
obstacle rather than on the lane centre so that others can pass.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from scipy import ndimage

Point = tuple[float, float]


def waiting_spot(paths, station: Point, *, r_min: float = 0.8, r_max: float = 1.2,
                 avoid: Iterable[Point] = (), clear: float = 0.7, min_clear: float = 0.3) -> Point | None:
    """The waiting spot near `station` for the footprint of `paths`, or None if no cell qualifies.

    Candidates: free cells of `paths.blocked` whose centre is r_min..r_max from the station, with a free
    straight segment to it, at least `clear` metres from every point of `avoid` (other stations, other
    robots), and `min_clear` metres from the inflated obstacles (room for the follower's wall margin).
    Among them the one with the least clearance (off the lane centre), then the one closest to the middle
    of the ring.
    """
    omap = getattr(paths, "map", None)
    blocked = getattr(paths, "blocked", None)
    if omap is None or blocked is None:
        return None
    res = omap.resolution
    sx, sy = float(station[0]), float(station[1])
    r0, c0 = omap.cell_of((sx, sy))
    H, W = blocked.shape
    k = int(math.ceil(r_max / res)) + 1
    pad = int(math.ceil(1.0 / res))  # clearance is measured up to ~1 m beyond the ring
    ra, rb = max(0, r0 - k - pad), min(H, r0 + k + pad + 1)
    ca, cb = max(0, c0 - k - pad), min(W, c0 + k + pad + 1)
    if ra >= rb or ca >= cb:
        return None
    win = blocked[ra:rb, ca:cb]
    clearance = ndimage.distance_transform_edt(~win) * res  # to the nearest inflated-blocked cell
    avoid = [(float(a[0]), float(a[1])) for a in avoid]
    mid = 0.5 * (r_min + r_max)
    best, best_key = None, None
    for r in range(max(0, r0 - k), min(H, r0 + k + 1)):
        for c in range(max(0, c0 - k), min(W, c0 + k + 1)):
            if blocked[r, c]:
                continue
            p = omap.center_of(r, c)
            d = math.hypot(p[0] - sx, p[1] - sy)
            if not (r_min <= d <= r_max):
                continue
            if any(math.hypot(p[0] - a[0], p[1] - a[1]) < clear for a in avoid):
                continue
            seg = getattr(paths, "segment_free", None)
            if seg is not None and not seg((sx, sy), p):
                continue
            cl = float(clearance[r - ra, c - ca])
            if cl < min_clear - 1e-9:
                continue
            key = (round(cl / res), abs(d - mid), p)
            if best_key is None or key < best_key:
                best, best_key = p, key
    return None if best is None else (float(best[0]), float(best[1]))


def spot_clearance(paths, p: Point) -> float:
    """Distance (m) from p to the nearest blocked cell of the inflated grid (for tests and diagnostics)."""
    omap, blocked = paths.map, paths.blocked
    r, c = omap.cell_of(p)
    occ = np.argwhere(blocked)
    if occ.size == 0:
        return math.inf
    return float(np.min(np.hypot(occ[:, 0] - r, occ[:, 1] - c))) * omap.resolution
