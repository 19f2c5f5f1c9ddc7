"""Local avoidance between robots: ORCA (optimal reciprocal collision avoidance), pure Python.

Each robot solves its own small linear program over the half-planes of velocities that keep it clear of
each neighbour for `tau` seconds (the RVO2 construction, van den Berg et al. 2011), plus one hard
half-plane for the nearest wall (from a distance transform of the map), and takes the allowed velocity
closest to its preferred one. Responsibility is shared half/half with moving neighbours; a neighbour that
stands still (parked, loading, failed) is given none, so the mover takes all of it.

Two rules added for aisles, measured in tests/bench/bench_world.py:
- a neighbour ahead and closing gets a slight right-hand bias on the preferred velocity, so head-on
  encounters resolve to passing on the right rather than to a symmetric stand-off;
- the combined radius is padded by `margin` so that the acceleration limit (the velocity is not reached
  at once) does not turn a near miss into a contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EPS = 1e-9


@dataclass(frozen=True, slots=True)
class Neighbour:
    x: float
    y: float
    vx: float
    vy: float
    radius: float
    id: str = ""


class WallField:
    """Distance from any point to the nearest blocked cell, and that cell's centre (O(1) lookups)."""

    def __init__(self, omap) -> None:
        from scipy import ndimage

        self.map = omap
        blocked = np.pad(omap.blocked, 1, constant_values=True)  # the border is a wall
        dist, idx = ndimage.distance_transform_edt(~blocked, return_indices=True)
        self.res = omap.resolution
        self.ox, self.oy = omap.origin
        self.H, self.W = blocked.shape
        self.dist = dist * self.res
        self.near_r = idx[0]
        self.near_c = idx[1]

    def nearest(self, x: float, y: float) -> tuple[float, float, float] | None:
        """(distance to the wall surface, unit normal toward the wall) or None if inside/off the map."""
        c = int((x - self.ox) / self.res) + 1
        r = int((y - self.oy) / self.res) + 1
        if not (0 <= r < self.H and 0 <= c < self.W):
            return None
        nr, nc = int(self.near_r[r, c]), int(self.near_c[r, c])
        # nearest point of that cell's square, not its centre
        cx0 = self.ox + (nc - 1) * self.res
        cy0 = self.oy + (nr - 1) * self.res
        px = min(max(x, cx0), cx0 + self.res)
        py = min(max(y, cy0), cy0 + self.res)
        dx, dy = px - x, py - y
        d = math.hypot(dx, dy)
        if d < EPS:
            return None
        return d, dx / d, dy / d


def _det(ax, ay, bx, by):
    return ax * by - ay * bx


def _lp1(lines, n, radius, opt, direction_opt):
    px, py, dx, dy = lines[n]
    dot = px * dx + py * dy
    disc = dot * dot + radius * radius - (px * px + py * py)
    if disc < 0:
        return None
    s = math.sqrt(disc)
    t_left, t_right = -dot - s, -dot + s
    for i in range(n):
        qx, qy, ex, ey = lines[i]
        den = _det(dx, dy, ex, ey)
        num = _det(ex, ey, px - qx, py - qy)
        if abs(den) <= EPS:
            if num < 0:
                return None
            continue
        t = num / den
        if den >= 0:
            t_right = min(t_right, t)
        else:
            t_left = max(t_left, t)
        if t_left > t_right:
            return None
    if direction_opt:
        t = t_right if opt[0] * dx + opt[1] * dy > 0 else t_left
    else:
        t = dx * (opt[0] - px) + dy * (opt[1] - py)
        t = min(max(t, t_left), t_right)
    return (px + t * dx, py + t * dy)


def _lp2(lines, radius, opt, direction_opt):
    if direction_opt:
        res = (opt[0] * radius, opt[1] * radius)
    elif opt[0] ** 2 + opt[1] ** 2 > radius * radius:
        n = math.hypot(*opt)
        res = (opt[0] / n * radius, opt[1] / n * radius)
    else:
        res = opt
    for i, (px, py, dx, dy) in enumerate(lines):
        if _det(dx, dy, px - res[0], py - res[1]) > 0:
            r = _lp1(lines, i, radius, opt, direction_opt)
            if r is None:
                return i, res
            res = r
    return len(lines), res


def _lp3(lines, n_obst, begin, radius, res):
    distance = 0.0
    for i in range(begin, len(lines)):
        px, py, dx, dy = lines[i]
        if _det(dx, dy, px - res[0], py - res[1]) > distance:
            proj = list(lines[:n_obst])
            for j in range(n_obst, i):
                qx, qy, ex, ey = lines[j]
                det = _det(dx, dy, ex, ey)
                if abs(det) <= EPS:
                    if dx * ex + dy * ey > 0:
                        continue
                    lx, ly = 0.5 * (px + qx), 0.5 * (py + qy)
                else:
                    t = _det(ex, ey, px - qx, py - qy) / det
                    lx, ly = px + t * dx, py + t * dy
                ux, uy = ex - dx, ey - dy
                un = math.hypot(ux, uy)
                if un < EPS:
                    continue
                proj.append((lx, ly, ux / un, uy / un))
            k, r = _lp2(proj, radius, (-dy, dx), True)
            if k >= len(proj):
                res = r
            distance = _det(dx, dy, px - res[0], py - res[1])
    return res


def orca(pos, vel, radius: float, v_pref, max_speed: float, neighbours, *, tau: float = 2.0,
         dt: float = 0.1, margin: float = 0.1, walls: WallField | None = None, tau_wall: float = 0.5,
         still_speed: float = 0.05, right_bias: float = 0.25, sense_range: float = 4.0):
    """The velocity closest to `v_pref` that keeps clear of `neighbours` for `tau` s and of the nearest wall."""
    x, y = pos
    vx, vy = vel
    lines = []
    n_obst = 0
    if walls is not None:
        w = walls.nearest(x, y)
        if w is not None:
            d, nx, ny = w
            gap = d - radius
            if gap < max_speed * tau_wall + 0.2:
                # allowed: v . n <= gap / tau_wall  (left of the direction is the allowed side)
                lim = max(gap, 0.0) / tau_wall
                lines.append((nx * lim, ny * lim, -ny, nx))
                n_obst = 1
    prx, pry = v_pref
    inv_tau = 1.0 / tau
    ahead_closing = False
    for nb in neighbours:
        rx, ry = nb.x - x, nb.y - y
        dist_sq = rx * rx + ry * ry
        if dist_sq > sense_range * sense_range:
            continue
        still = nb.vx * nb.vx + nb.vy * nb.vy < still_speed * still_speed
        share = 1.0 if still else 0.5
        ovx, ovy = (0.0, 0.0) if still else (nb.vx, nb.vy)
        wvx, wvy = vx - ovx, vy - ovy  # relative velocity
        cr = radius + nb.radius + margin
        cr_sq = cr * cr
        if dist_sq > cr_sq:
            wx, wy = wvx - inv_tau * rx, wvy - inv_tau * ry
            w_sq = wx * wx + wy * wy
            dot1 = wx * rx + wy * ry
            if dot1 < 0 and dot1 * dot1 > cr_sq * w_sq:
                wl = math.sqrt(w_sq)
                ux, uy = wx / wl, wy / wl
                ddx, ddy = uy, -ux
                k = cr * inv_tau - wl
                uvx, uvy = k * ux, k * uy
            else:
                leg = math.sqrt(dist_sq - cr_sq)
                if _det(rx, ry, wx, wy) > 0:
                    ddx = (rx * leg - ry * cr) / dist_sq
                    ddy = (rx * cr + ry * leg) / dist_sq
                else:
                    ddx = -(rx * leg + ry * cr) / dist_sq
                    ddy = -(-rx * cr + ry * leg) / dist_sq
                d2 = wvx * ddx + wvy * ddy
                uvx, uvy = d2 * ddx - wvx, d2 * ddy - wvy
        else:
            inv_dt = 1.0 / dt
            wx, wy = wvx - inv_dt * rx, wvy - inv_dt * ry
            wl = math.hypot(wx, wy)
            if wl < EPS:
                wx, wy, wl = -rx or 1e-3, -ry, math.hypot(-rx or 1e-3, -ry)
            ux, uy = wx / wl, wy / wl
            ddx, ddy = uy, -ux
            k = cr * inv_dt - wl
            uvx, uvy = k * ux, k * uy
        lines.append((vx + share * uvx, vy + share * uvy, ddx, ddy))
        # a neighbour ahead (within 60 deg of where we want to go) and closing
        if right_bias and dist_sq < 9.0:
            pn = math.hypot(prx, pry)
            if pn > EPS:
                cos_a = (rx * prx + ry * pry) / (math.sqrt(dist_sq) * pn)
                closing = (rx * wvx + ry * wvy) > 0
                if cos_a > 0.5 and closing:
                    ahead_closing = True
    if ahead_closing:
        c, s = math.cos(-right_bias), math.sin(-right_bias)
        prx, pry = c * prx - s * pry, s * prx + c * pry
    k, res = _lp2(lines, max_speed, (prx, pry), False)
    if k < len(lines):
        res = _lp3(lines, n_obst, k, max_speed, res)
    return res
