"""Path following for one robot: pure pursuit over a smoothed path, a stop at the goal, local avoidance
and arrival timing. Pure: no Zenoh, no Pymunk; the caller feeds poses and applies the returned velocity.

    f = Follower(path, max_speed=1.0, max_accel=1.0, radius=0.3, tolerance=0.1, walls=WallField(map))
    f.arrive_by(deadline=t_delivery, margin=3.0)        # optional: aim to be there `margin` s early
    vx, vy = f.command((x, y), (vx, vy), neighbours, t)  # every control period
    f.done                                              # True once stopped within tolerance of the goal
"""

from __future__ import annotations

import math

from robot_agent.avoidance import Neighbour, WallField, orca, safety_filter

__all__ = ["Follower", "Neighbour", "WallField", "centre_path", "cruise_speed", "travel_time"]


def _simplify(pts, tol: float):
    """Ramer-Douglas-Peucker: drop points within `tol` of the chord (keeps the ends)."""
    if len(pts) < 3:
        return list(pts)
    keep = [False] * len(pts)
    keep[0] = keep[-1] = True
    stack = [(0, len(pts) - 1)]
    while stack:
        i, j = stack.pop()
        (ax, ay), (bx, by) = pts[i], pts[j]
        ex, ey = bx - ax, by - ay
        L = math.hypot(ex, ey)
        best, bk = -1.0, -1
        for k in range(i + 1, j):
            px, py = pts[k]
            d = abs(ex * (py - ay) - ey * (px - ax)) / L if L > 1e-12 else math.hypot(px - ax, py - ay)
            if d > best:
                best, bk = d, k
        if best > tol:
            keep[bk] = True
            stack += [(i, bk), (bk, j)]
    return [p for p, k in zip(pts, keep) if k]


def centre_path(path, walls: WallField, clearance: float = 1.0, max_shift: float = 0.6, step: float = 0.2,
                taper: float = 0.8, tol: float = 0.04):
    """Move a planned polyline away from walls toward the middle of its corridor (up to `max_shift`, so
    that it keeps `clearance` from walls where there is room), keeping both ends fixed and fading the
    shift in and out over `taper` * shift of arc length. Grid planners hug the inflated obstacles, which
    is where the stations of an aisle are and where corners get scraped; aisle centres are neither."""
    pts = [tuple(map(float, p)) for p in path]
    if len(pts) < 2:
        return pts
    dense = [pts[0]]
    for a, b in zip(pts, pts[1:]):
        L = math.hypot(b[0] - a[0], b[1] - a[1])
        n = max(1, int(math.ceil(L / step)))
        dense += [(a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(1, n + 1)]
    cum = [0.0]
    for a, b in zip(dense, dense[1:]):
        cum.append(cum[-1] + math.hypot(b[0] - a[0], b[1] - a[1]))
    total = cum[-1]
    out = [dense[0]]
    for p, sp in zip(dense[1:-1], cum[1:-1]):
        cap = min(max_shift, min(sp, total - sp) / taper)
        x, y = p
        moved = 0.0
        for _ in range(4):
            w = walls.nearest(x, y)
            if w is None or w[0] >= clearance or moved >= cap - 1e-9:
                break
            d, nx, ny = w
            k = min(0.6 * (clearance - d), cap - moved)
            qx, qy = x - nx * k, y - ny * k
            w2 = walls.nearest(qx, qy)
            if w2 is None or w2[0] <= d:
                break
            x, y, moved = qx, qy, moved + k
        out.append((x, y))
    out.append(dense[-1])
    # a light smoothing of the shifted samples (ends fixed), then few long segments
    sm = [out[0]] + [((a[0] + 2 * b[0] + c[0]) / 4, (a[1] + 2 * b[1] + c[1]) / 4)
                     for a, b, c in zip(out, out[1:], out[2:])] + [out[-1]]
    return _simplify(sm, tol)


def travel_time(length: float, speed: float, accel: float) -> float:
    """Time to drive `length` from rest to rest with cruise `speed` and acceleration `accel`."""
    if length <= 0:
        return 0.0
    if speed * speed / accel >= length:  # triangle profile: never reaches `speed`
        return 2.0 * math.sqrt(length / accel)
    return length / speed + speed / accel


def cruise_speed(length: float, now: float, deadline: float | None, max_speed: float, max_accel: float,
                 margin: float = 0.0, min_speed: float = 0.0) -> float:
    """The slowest cruise speed that covers `length` (rest to rest) by `deadline - margin`.

    Returns max_speed when there is no deadline or it cannot be met (go as fast as allowed), never less
    than min_speed. Re-evaluated every control period it speeds up by itself when avoidance costs time.
    """
    if deadline is None or length <= 0:
        return max_speed if length > 0 else 0.0
    T = deadline - margin - now
    a = max_accel
    if T <= 0 or T * T < 4.0 * length / a:
        return max_speed
    v = 0.5 * a * (T - math.sqrt(T * T - 4.0 * length / a))  # smaller root of L/v + v/a = T
    return max(min_speed, min(max_speed, v))


class Follower:
    def __init__(self, path, max_speed: float, max_accel: float, radius: float, tolerance: float = 0.1, *,
                 lookahead: float = 0.6, dt: float = 0.1, walls: WallField | None = None,
                 avoid: bool = True, min_speed: float = 0.25, tau: float = 2.0, margin: float = 0.1,
                 lane_offset: float = 0.35, stall_time: float = 1.5, evade_time: float = 1.2,
                 safety: bool = True, safety_lag: float | None = None, safety_brake: float = 0.75,
                 safety_margin: float = 0.05, centre: bool = True, centre_clearance: float = 1.0,
                 detour: bool = True) -> None:
        pts = [(float(x), float(y)) for x, y in path]
        if not pts:
            raise ValueError("a path needs at least one point")
        if len(pts) == 1:
            pts = pts * 2
        self.detour = detour
        if centre and walls is not None and len(pts) >= 2:
            pts = centre_path(pts, walls, clearance=centre_clearance)
        self.path = pts
        self.max_speed = float(max_speed)
        self.max_accel = float(max_accel)
        self.radius = float(radius)
        self.tolerance = float(tolerance)
        self.lookahead = float(lookahead)
        self.dt = float(dt)
        self.walls = walls
        self.avoid = avoid
        self.min_speed = float(min_speed)
        self.tau = tau
        self.margin = margin
        self.lane_offset = float(lane_offset)
        self.stall_time = float(stall_time)
        self.evade_time = float(evade_time)
        self.safety = safety
        self.safety_lag = self.dt if safety_lag is None else float(safety_lag)
        self.safety_brake = float(safety_brake)
        self.safety_margin = float(safety_margin)
        self._moving_at: float | None = None
        self._evade_until = -math.inf
        self._evades = 0
        self.stalls = 0
        self.deadline: float | None = None
        self.deadline_margin = 0.0
        self.done = False
        self.arrived_at: float | None = None
        self._seg = 0
        self._cum = [0.0]
        for a, b in zip(pts, pts[1:]):
            self._cum.append(self._cum[-1] + math.hypot(b[0] - a[0], b[1] - a[1]))
        self.length = self._cum[-1]

    @property
    def goal(self) -> tuple[float, float]:
        return self.path[-1]

    def arrive_by(self, deadline: float | None, margin: float = 0.0) -> None:
        """Aim to arrive `margin` seconds before `deadline` (simulated time); None = as fast as allowed."""
        self.deadline = deadline
        self.deadline_margin = margin

    # --- geometry along the path -----------------------------------------------------------------
    def _project(self, x: float, y: float) -> float:
        """Arc length of the closest point, searching forward from the current segment (monotone)."""
        best_s, best_d, best_i = None, math.inf, self._seg
        last = len(self.path) - 2
        for i in range(self._seg, min(self._seg + 3, last) + 1):
            (ax, ay), (bx, by) = self.path[i], self.path[i + 1]
            ex, ey = bx - ax, by - ay
            L2 = ex * ex + ey * ey
            u = 0.0 if L2 < 1e-12 else max(0.0, min(1.0, ((x - ax) * ex + (y - ay) * ey) / L2))
            px, py = ax + u * ex, ay + u * ey
            d = (px - x) ** 2 + (py - y) ** 2
            if d < best_d - 1e-12:
                best_d, best_i = d, i
                best_s = self._cum[i] + u * math.sqrt(L2)
        self._seg = best_i
        return best_s if best_s is not None else self._cum[self._seg]

    def _point_at(self, s: float) -> tuple[float, float]:
        if s >= self.length:
            return self.path[-1]
        i = self._seg
        while i < len(self.path) - 2 and self._cum[i + 1] < s:
            i += 1
        seg = self._cum[i + 1] - self._cum[i]
        u = 0.0 if seg < 1e-12 else (s - self._cum[i]) / seg
        (ax, ay), (bx, by) = self.path[i], self.path[i + 1]
        return (ax + u * (bx - ax), ay + u * (by - ay))

    def remaining(self, pos) -> float:
        s = self._project(pos[0], pos[1])
        gx, gy = self.goal
        return max(self.length - s, 0.0) if s < self.length - 1e-9 else math.hypot(gx - pos[0], gy - pos[1])

    # --- control -----------------------------------------------------------------------------------
    def command(self, pose, velocity, neighbours=(), t: float = 0.0) -> tuple[float, float]:
        """The velocity to apply for the next control period (world frame, m/s)."""
        v = self._command(pose, velocity, neighbours, t)
        if self.safety and (v[0] or v[1]):
            v = safety_filter(pose, velocity, self.radius, v, self.max_speed, self.max_accel, neighbours,
                              self.walls, dt=self.dt, lag=self.safety_lag, brake=self.safety_brake,
                              margin=self.safety_margin)
        return v

    def _command(self, pose, velocity, neighbours=(), t: float = 0.0) -> tuple[float, float]:
        x, y = float(pose[0]), float(pose[1])
        gx, gy = self.goal
        dgoal = math.hypot(gx - x, gy - y)
        speed_now = math.hypot(velocity[0], velocity[1])
        if self.done:
            # hold the spot: come back gently if pushed, otherwise stand still
            if dgoal > self.tolerance:
                k = min(0.5 * self.max_speed, 1.0 * dgoal)
                return ((gx - x) / dgoal * k, (gy - y) / dgoal * k)
            return (0.0, 0.0)
        if dgoal < self.tolerance and speed_now < 0.1:
            self.done = True
            self.arrived_at = t
            return (0.0, 0.0)
        s = self._project(x, y)
        rem = max(self.length - s, 0.0)
        rem = max(rem, dgoal) if rem < self.lookahead else rem
        cruise = cruise_speed(rem, t, self.deadline, self.max_speed, self.max_accel, self.deadline_margin,
                              self.min_speed)
        # brake so that the goal is reached: v*lag + v^2 / (2 a_b) <= remaining
        a_b = 0.7 * self.max_accel
        lag = self.dt
        v_stop = -a_b * lag + math.sqrt((a_b * lag) ** 2 + 2.0 * a_b * max(rem - 0.25 * self.tolerance, 0.0))
        v = min(cruise, v_stop, self.max_speed)
        if dgoal < 3 * self.lookahead and self.length - s < self.lookahead:
            tx, ty = gx, gy
            v = min(v, 1.5 * dgoal)  # final approach: proportional
        else:
            tx, ty = self._point_at(s + self.lookahead)
            det = self._detour(x, y, s, neighbours) if neighbours and self.detour else None
            if det is not None:
                tx, ty = det
            else:
                tx, ty = self._keep_right(tx, ty, x, y, self.length - s)
        dx, dy = tx - x, ty - y
        dn = math.hypot(dx, dy)
        if dn < 1e-9:
            pref = (0.0, 0.0)
        else:
            pref = (dx / dn * v, dy / dn * v)
        pref = self._unstick(pref, speed_now, t, bool(neighbours))
        if self.avoid and neighbours:
            return orca((x, y), (velocity[0], velocity[1]), self.radius, pref, self.max_speed, neighbours,
                        tau=self.tau, dt=self.dt, margin=self.margin, walls=self.walls)
        return pref

    def _detour(self, x: float, y: float, s: float, neighbours):
        """A pursuit point around a standing robot (parked at a station, loading, failed) that blocks the
        path ahead, on the side with room (the wider wall clearance, right on a tie); None if none blocks
        or there is no room on either side (then avoidance and the safety filter hold the robot back)."""
        if self.walls is None:
            return None
        gx, gy = self.goal
        best = None
        for nb in neighbours:
            if nb.vx * nb.vx + nb.vy * nb.vy > 0.05 * 0.05:
                continue
            if (nb.x - x) ** 2 + (nb.y - y) ** 2 > 9.0:
                continue
            clear = self.radius + nb.radius
            if math.hypot(nb.x - gx, nb.y - gy) < clear:  # it stands on our goal: nothing to go around
                continue
            # closest path point to the neighbour, ahead of us (from s - 1 m to s + 3 m)
            s_nb, d_nb = self._closest_on_path(nb.x, nb.y, s - 1.0, s + 3.0)
            if s_nb is None or d_nb > clear + 0.15 or s_nb < s - 0.9 or s_nb > self.length - 0.3:
                continue
            if best is None or s_nb < best[0]:
                best = (s_nb, nb)
        if best is None:
            return None
        s_nb, nb = best
        ax, ay = self._point_at(max(s_nb - 0.3, 0.0))
        bx, by = self._point_at(min(s_nb + 0.3, self.length))
        ex, ey = bx - ax, by - ay
        en = math.hypot(ex, ey)
        if en < 1e-9:
            return None
        ex, ey = ex / en, ey / en
        off = self.radius + nb.radius + 0.2
        options = []
        for side, (nx, ny) in (("right", (ey, -ex)), ("left", (-ey, ex))):
            cx, cy = nb.x + nx * off, nb.y + ny * off
            w = self.walls.nearest(cx, cy)
            if w is not None and w[0] >= self.radius + 0.08:
                options.append((w[0] + (0.01 if side == "right" else 0.0), nx, ny))
        if not options:
            return None
        _, nx, ny = max(options)
        u = min(0.9, s - s_nb + self.lookahead)
        return (nb.x + nx * off + ex * u, nb.y + ny * off + ey * u)

    def _closest_on_path(self, px: float, py: float, s0: float, s1: float):
        best_s, best_d = None, math.inf
        for i in range(len(self.path) - 1):
            if self._cum[i + 1] < s0 or self._cum[i] > s1:
                continue
            (ax, ay), (bx, by) = self.path[i], self.path[i + 1]
            ex, ey = bx - ax, by - ay
            L2 = ex * ex + ey * ey
            u = 0.0 if L2 < 1e-12 else max(0.0, min(1.0, ((px - ax) * ex + (py - ay) * ey) / L2))
            d = math.hypot(ax + u * ex - px, ay + u * ey - py)
            if d < best_d:
                best_d, best_s = d, self._cum[i] + u * math.sqrt(L2)
        return best_s, best_d

    _EVADE_ANGLES = (-math.pi / 2, math.pi / 2, -2.6, 2.6, math.pi)

    def _unstick(self, pref, speed_now: float, t: float, crowded: bool):
        """Deadlock breaker: stalled (wants to move, has not moved for stall_time s) among neighbours ->
        steer off to one side for evade_time s (right first, then left, then backwards), through ORCA."""
        want = math.hypot(pref[0], pref[1])
        if self._moving_at is None or speed_now > 0.1 or want < 0.05 or not crowded:
            self._moving_at = t
        if t < self._evade_until:
            ang = self._EVADE_ANGLES[(self._evades - 1) % len(self._EVADE_ANGLES)]
        elif t - self._moving_at > self.stall_time:
            self._evades += 1
            self.stalls += 1
            self._evade_until = t + self.evade_time
            self._moving_at = t + self.evade_time
            ang = self._EVADE_ANGLES[(self._evades - 1) % len(self._EVADE_ANGLES)]
        else:
            if t - self._moving_at < 0.1 and speed_now > 0.3:
                self._evades = 0
            return pref
        if want < 1e-9:
            return pref
        c, s = math.cos(ang), math.sin(ang)
        k = 0.5 * self.max_speed / want
        return ((c * pref[0] - s * pref[1]) * k, (s * pref[0] + c * pref[1]) * k)

    def _keep_right(self, tx: float, ty: float, x: float, y: float, rem: float) -> tuple[float, float]:
        """Shift the pursuit point to the right of the direction of travel (a lane rule: opposite traffic
        in an aisle keeps to separate sides), as far as the walls allow and fading out near the goal."""
        off = self.lane_offset * max(0.0, min(1.0, (rem - 1.0) / 1.5))
        if off <= 0.0 or self.walls is None:
            return tx, ty
        dx, dy = tx - x, ty - y
        n = math.hypot(dx, dy)
        if n < 1e-9:
            return tx, ty
        rx, ry = dy / n, -dx / n  # right-hand normal
        need = self.radius + 0.15
        for k in (1.0, 0.5):
            px, py = tx + rx * off * k, ty + ry * off * k
            w = self.walls.nearest(px, py)
            if w is not None and w[0] >= need:
                return px, py
        return tx, ty
