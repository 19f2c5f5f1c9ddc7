"""Path following for one robot: pure pursuit over a smoothed path, a stop at the goal, local avoidance
and arrival timing. Pure: no Zenoh, no Pymunk; the caller feeds poses and applies the returned velocity.

    f = Follower(path, max_speed=1.0, max_accel=1.0, radius=0.3, tolerance=0.1, walls=WallField(map))
    f.arrive_by(deadline=t_delivery, margin=3.0)        # optional: aim to be there `margin` s early
    vx, vy = f.command((x, y), (vx, vy), neighbours, t)  # every control period
    f.done                                              # True once stopped within tolerance of the goal
"""

from __future__ import annotations

import math

from robot_agent.avoidance import Neighbour, WallField, orca

__all__ = ["Follower", "Neighbour", "WallField", "cruise_speed", "travel_time"]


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
                 lane_offset: float = 0.35, stall_time: float = 1.5, evade_time: float = 1.2) -> None:
        pts = [tuple(map(float, p)) for p in path]
        if not pts:
            raise ValueError("a path needs at least one point")
        if len(pts) == 1:
            pts = pts * 2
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
