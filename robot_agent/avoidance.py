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
from typing import Protocol

import numpy as np
from scipy import ndimage

from shared.maps import merge_rects

EPS = 1e-9


@dataclass(frozen=True, slots=True)
class Neighbour:
    x: float
    y: float
    vx: float
    vy: float
    radius: float
    id: str = ""


class Walls(Protocol):
    """What the safety filter asks of the walls: WallField, or any other source of wall constraints."""

    def near(self, x: float, y: float, reach: float) -> list[tuple[float, float, float]]: ...


class WallField:
    """Distance from any point to the nearest blocked cell, and that cell's centre (O(1) lookups)."""

    def __init__(self, omap) -> None:
        self.map = omap
        blocked = np.pad(omap.blocked, 1, constant_values=True)  # the border is a wall
        dist, idx = ndimage.distance_transform_edt(~blocked, return_indices=True)
        self.res = omap.resolution
        self.ox, self.oy = omap.origin
        self.H, self.W = blocked.shape
        self.dist = dist * self.res
        self.near_r = idx[0]
        self.near_c = idx[1]
        # The blocked cells (border included) as a few merged rectangles in metres, bucketed on a coarse
        # grid, for the safety filter's wall constraints (one per nearby rectangle, corners included).
        self.rects = [(self.ox + (c0 - 1) * self.res, self.oy + (r0 - 1) * self.res,
                       self.ox + (c1 - 1) * self.res, self.oy + (r1 - 1) * self.res)
                      for c0, r0, c1, r1 in merge_rects(blocked)]
        self._bucket = 0.5
        self._reach = 1.5
        nbx = int(math.ceil((self.W * self.res) / self._bucket)) + 1
        nby = int(math.ceil((self.H * self.res) / self._bucket)) + 1
        self._nbx, self._nby = nbx, nby
        self._buckets: list[list[int]] = [[] for _ in range(nbx * nby)]
        bx0, by0 = self.ox - self.res, self.oy - self.res
        for k, (x0, y0, x1, y1) in enumerate(self.rects):
            i0 = max(0, int((x0 - self._reach - bx0) // self._bucket))
            i1 = min(nbx - 1, int((x1 + self._reach - bx0) // self._bucket))
            j0 = max(0, int((y0 - self._reach - by0) // self._bucket))
            j1 = min(nby - 1, int((y1 + self._reach - by0) // self._bucket))
            for j in range(j0, j1 + 1):
                for i in range(i0, i1 + 1):
                    self._buckets[j * nbx + i].append(k)

    def near(self, x: float, y: float, reach: float = 1.5) -> list[tuple[float, float, float]]:
        """(distance, unit normal toward the wall) to the nearest point of every blocked rectangle within
        `reach` (at most 1.5 m) of (x, y); distance 0 (normal undefined, (0, 0)) if (x, y) is inside one."""
        reach = min(reach, self._reach)
        i = int((x - self.ox + self.res) // self._bucket)
        j = int((y - self.oy + self.res) // self._bucket)
        if not (0 <= i < self._nbx and 0 <= j < self._nby):
            return []
        out = []
        for k in self._buckets[j * self._nbx + i]:
            x0, y0, x1, y1 = self.rects[k]
            px = x0 if x < x0 else (x1 if x > x1 else x)
            py = y0 if y < y0 else (y1 if y > y1 else y)
            dx, dy = px - x, py - y
            d = math.hypot(dx, dy)
            if d <= reach:
                out.append((d, dx / d, dy / d) if d > EPS else (0.0, 0.0, 0.0))
        return out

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
        if right_bias and not still and dist_sq < 9.0:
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


def brake_speed(gap: float, decel: float, lag: float) -> float:
    """The largest speed u toward an obstacle `gap` m away that can still stop in front of it: reacting
    after `lag` s and braking at `decel`, u * lag + u^2 / (2 decel) <= gap."""
    if gap <= 0.0:
        return 0.0
    dl = decel * lag
    return -dl + math.sqrt(dl * dl + 2.0 * decel * gap)


def safety_filter(pos, vel, radius: float, cmd, max_speed: float, max_accel: float, neighbours=(),
                  walls: Walls | None = None, *, dt: float = 0.1, lag: float | None = None,
                  brake: float = 0.75, margin: float = 0.05, wall_margin: float = 0.05, share: float = 0.5,
                  sense_range: float = 3.0):
    """The command closest to `cmd` after which the robot's velocity toward every neighbour and every
    nearby wall is slow enough to stop in time (the last, hard layer: it may stop the robot, it never
    drives it into contact).

    Toward a neighbour j at gap g (centre distance - radii - margin) the allowed closing speed u satisfies
    u * lag + u^2 / (2 b) <= share * g + (j's stopping distance if j moves away), with b = brake * max_accel:
    both robots of a pair applying it with share 1/2 stop within g. Toward a wall (the nearest point of each
    blocked rectangle within reach) the share is 1. Distances between circles moving straight are convex in
    time, so constraining the radial component is conservative.

    The constraints are put on the velocity the robot will actually have after one control period `dt`:
    the body follows a command with at most max_accel, along the difference between command and velocity,
    so a command that satisfies the constraints can still be reached along a path that breaks them (turning
    away from a neighbour while drifting into a wall). If that happens the command is chosen within the
    reachable disc |v' - v| <= max_accel * dt (an LP, the ORCA one), so the body gets there within the
    period; if even that is infeasible (it is already too fast toward something), the one that violates
    the constraints least, i.e. the hardest braking.
    """
    lag = dt if lag is None else lag
    x, y = pos
    vx, vy = float(vel[0]), float(vel[1])
    cx, cy = float(cmd[0]), float(cmd[1])
    b = brake * max_accel
    cons = []
    for nb in neighbours:
        rx, ry = nb.x - x, nb.y - y
        d = math.hypot(rx, ry)
        if d > sense_range or d < EPS:
            continue
        nx, ny = rx / d, ry / d
        budget = share * (d - radius - nb.radius - margin)
        away = nb.vx * nx + nb.vy * ny
        if away > 0.0:
            budget += away * away / (2.0 * max_accel)
        cons.append((nx, ny, brake_speed(budget, b, lag)))
    if walls is not None:
        reach = radius + wall_margin + max_speed * lag + max_speed * max_speed / (2.0 * b) + 0.05
        for d, nx, ny in walls.near(x, y, reach):
            if d > 0.0:
                cons.append((nx, ny, brake_speed(d - radius - wall_margin, b, lag)))
    if not cons:
        return (cx, cy)
    # the velocity the body reaches within dt under this command
    dvx, dvy = cx - vx, cy - vy
    R = max_accel * dt
    dn = math.hypot(dvx, dvy)
    k = 1.0 if dn <= R else R / dn
    ex, ey = vx + dvx * k, vy + dvy * k
    if all(ex * nx + ey * ny <= u + 1e-9 for nx, ny, u in cons) and \
            all(cx * nx + cy * ny <= u + 1e-9 for nx, ny, u in cons):
        return (cx, cy)
    # LP in w = v' - v over the reachable disc: (v + w) . n <= u
    lines = [(nx * (u - vx * nx - vy * ny), ny * (u - vx * nx - vy * ny), -ny, nx) for nx, ny, u in cons]
    kk, w = _lp2(lines, R, (dvx, dvy), False)
    if kk < len(lines):
        w = _lp3(lines, 0, kk, R, w)
    ox, oy = vx + w[0], vy + w[1]
    on = math.hypot(ox, oy)
    if on > max_speed:
        ox, oy = ox / on * max_speed, oy / on * max_speed
    return (ox, oy)
