"""The executor state machine with a fake clock and a fake body (kinematic integration), no Zenoh."""

from __future__ import annotations

import math

import pytest

from robot_agent.executor import Executor, Phase, default_follower_factory
from shared.maps import OccupancyMap, Rect
from shared.model import Task
from shared.paths import GridPaths, oracle_for

# 24 m x 10 m at 0.5 m cells, a wall in the middle with a gap at the top
ASCII = "\n".join(
    ["#" * 48]
    + ["#" + "." * 46 + "#"] * 3
    + ["#" + "." * 22 + "##" + "." * 22 + "#"] * 15
    + ["#" * 48]
)
SPEED, ACCEL, RADIUS = 1.0, 1.0, 0.3
CHARGER = (2.0, 2.0)
DT = 0.1


@pytest.fixture(scope="module")
def omap():
    return OccupancyMap.from_ascii(ASCII, resolution=0.5, name="exec-test")


class Body:
    """A kinematic body: the commanded velocity is the velocity (clipped to the max speed)."""

    def __init__(self, pose):
        self.x, self.y = pose
        self.vx = self.vy = 0.0

    def apply(self, v, dt):
        vx, vy = v
        s = math.hypot(vx, vy)
        if s > SPEED:
            vx, vy = vx / s * SPEED, vy / s * SPEED
        self.vx, self.vy = vx, vy
        self.x += vx * dt
        self.y += vy * dt

    @property
    def pose(self):
        return (self.x, self.y)


def make(omap, pose=(3.0, 2.0), margin=2.0, rest=False, **kw):
    ex = Executor("r1", oracle_for(omap, RADIUS), CHARGER,
                  default_follower_factory(SPEED, ACCEL, RADIUS, omap, dt=DT), margin=margin, pose=pose, rest=rest,
                  speed=SPEED, accel=ACCEL, **kw)
    return ex, Body(pose)


def run(ex, body, t0, t1, until=None):
    """Step the executor and the body from t0 to t1 (or until `until(ex)`); returns (t, events)."""
    t = t0
    events = []
    while t < t1:
        v = ex.step(body.pose, (body.vx, body.vy), (), t)
        events += ex.drain()
        if until is not None and until(ex, events):
            return t, events
        body.apply(v, DT)
        t = round(t + DT, 9)
    return t, events


def task(id, p, d, tD, tl=1.0, tu=1.0):
    return Task(id, p, d, tD, tl, tu)


def kinds(events):
    return [(e.kind, e.task) for e in events]


def test_one_task_delivered_at_exact_time_then_rests(omap):
    ex, body = make(omap)
    T = task("a", (5.0, 6.0), (20.0, 6.0), 60.0)  # delivery across the wall: path goes over the top
    assert ex.apply(1, [T])
    assert ex.phase == Phase.TO_PICKUP and ex.committed == T
    t, events = run(ex, body, 0.0, 120.0, until=lambda ex, ev: ex.phase == Phase.RESTING)
    assert kinds(events) == [("started", "a"), ("picked", "a"), ("delivered", "a"), ("idle", None),
                             ("resting", None)]
    delivered = [e for e in events if e.kind == "delivered"][0]
    assert delivered.data["actual"] == pytest.approx(60.0, abs=DT + 1e-9)
    assert delivered.data["actual"] >= 60.0
    picked = [e for e in events if e.kind == "picked"][0]
    assert picked.t < 60.0 - 15.0  # loaded well before: 15 m to go at 1 m/s
    assert math.dist(body.pose, CHARGER) < 0.2
    assert ex.availability(t) == (body.pose, t, None) or ex.availability(t)[2] is None


def test_arrives_before_delivery_time_by_margin_and_waits(omap):
    ex, body = make(omap, margin=3.0)
    T = task("a", (4.0, 3.0), (10.0, 3.0), 40.0, tl=0.5, tu=0.5)
    ex.apply(1, [T])
    t, _ = run(ex, body, 0.0, 40.0, until=lambda ex, ev: ex.phase == Phase.WAITING)
    assert ex.phase == Phase.WAITING
    assert t <= 40.0 - 3.0 + 1.0  # within a second of the aimed arrival
    assert t >= 20.0  # it did not rush: the follower slows to arrive just in time


def test_load_and_unload_times_are_waited(omap):
    ex, body = make(omap)
    T = task("a", (3.0, 2.0), (6.0, 2.0), 30.0, tl=4.0, tu=5.0)  # pick-up where it stands
    ex.apply(1, [T])
    _, events = run(ex, body, 0.0, 60.0, until=lambda ex, ev: any(e.kind == "idle" for e in ev))
    picked = [e.t for e in events if e.kind == "picked"][0]
    delivered = [e.t for e in events if e.kind == "delivered"][0]
    idle = [e.t for e in events if e.kind == "idle"][0]
    assert 4.0 <= picked <= 4.0 + 1.0
    assert idle == pytest.approx(delivered + 5.0, abs=DT + 1e-9)


def test_chain_of_two_tasks_in_order(omap):
    ex, body = make(omap)
    A = task("a", (4.0, 3.0), (8.0, 3.0), 20.0)
    B = task("b", (9.0, 4.0), (4.0, 8.0), 45.0)
    ex.apply(3, [A, B])
    _, events = run(ex, body, 0.0, 80.0, until=lambda ex, ev: ex.phase == Phase.RESTING)
    assert [k for k in kinds(events) if k[0] in ("started", "delivered")] == [
        ("started", "a"), ("delivered", "a"), ("started", "b"), ("delivered", "b")]
    times = [e.data["actual"] for e in events if e.kind == "delivered"]
    assert times[0] == pytest.approx(20.0, abs=0.11) and times[1] == pytest.approx(45.0, abs=0.11)


def test_commitment_kept_and_new_chain_follows(omap):
    ex, body = make(omap)
    A = task("a", (10.0, 3.0), (4.0, 8.0), 40.0)
    B = task("b", (9.0, 4.0), (4.0, 8.0), 80.0)
    C = task("c", (9.0, 5.0), (5.0, 8.0), 90.0)
    ex.apply(1, [A, B])
    run(ex, body, 0.0, 1.0)
    assert ex.committed == A
    # the coordinator plans only uncommitted tasks: the new chain is what follows A
    assert ex.apply(2, [C])
    assert ex.chain_ids() == ["a", "c"] and not [e for e in ex.drain() if e.kind == "conflict"]
    # an assignment that hands A to another robot: A is kept, a conflict is reported
    assert ex.apply(3, [B], elsewhere={"a"})
    evs = ex.drain()
    assert [e.kind for e in evs] == ["conflict"] and evs[0].task == "a" and "committed" in evs[0].detail
    assert ex.chain_ids() == ["a", "b"]
    # an assignment naming A first is not a conflict
    assert ex.apply(4, [A, C])
    assert ex.chain_ids() == ["a", "c"] and not ex.drain()


def test_a_raced_task_committed_to_another_robot_is_released_before_loading(omap):
    ex, body = make(omap)
    A = task("a", (10.0, 3.0), (4.0, 8.0), 40.0)
    B = task("b", (9.0, 4.0), (4.0, 8.0), 80.0)
    ex.apply(1, [A])
    run(ex, body, 0.0, 1.0)
    assert ex.committed == A
    # A merely planned for r2 (the coordinator has not heard of r1's claim yet): kept
    assert ex.apply(2, [], elsewhere={"a"}, committed={})
    assert ex.committed == A and [e.kind for e in ex.drain()] == ["conflict"]
    # the coordinator took r2's claim to A: r1 gives A up and goes on with its new chain
    assert ex.apply(3, [B], elsewhere={"a"}, committed={"r2": "a"})
    evs = ex.drain()
    assert [(e.kind, e.task) for e in evs][:2] == [("released", "a"), ("started", "b")]
    assert "r2" in evs[0].detail
    assert ex.committed == B and ex.chain_ids() == ["b"]
    # its own commitment named in the map changes nothing
    assert ex.apply(4, [], committed={"r1": "b"}) and ex.committed == B and not ex.drain()
    # A was released, not failed or delivered: a later plan may give it back
    assert "a" not in ex.done_ids


def test_a_raced_task_already_loaded_is_kept(omap):
    ex, body = make(omap)
    A = task("a", (10.0, 3.0), (4.0, 8.0), 40.0)
    ex.apply(1, [A])
    run(ex, body, 0.0, 40.0, until=lambda ex, ev: ex.loaded)
    assert ex.loaded
    assert ex.apply(2, [], elsewhere={"a"}, committed={"r2": "a"})
    assert ex.committed == A and [e.kind for e in ex.drain()] == ["conflict"]


def test_a_resting_robot_told_to_rest_again_reports_nothing(omap):
    ex, body = make(omap, pose=CHARGER, rest=True)
    ex.go_rest()
    assert ex.phase == Phase.RESTING and [e.kind for e in ex.drain()] == ["resting"]
    for pid in range(1, 4):  # every plan names it in its rest list again
        assert ex.apply(pid, [], rest=True)
        ex.go_rest()
    assert ex.phase == Phase.RESTING and ex.drain() == []
    # on its way to the charger: the same, and it still arrives
    ex, body = make(omap, pose=(10.0, 3.0))
    ex.go_rest()
    assert ex.phase == Phase.TO_REST
    ex.apply(1, [], rest=True)
    ex.go_rest()
    t, evs = run(ex, body, 0.0, 60.0, until=lambda ex, ev: ex.phase == Phase.RESTING)
    assert ex.phase == Phase.RESTING and [e.kind for e in evs].count("resting") == 1


def test_old_and_repeated_plans_are_ignored(omap):
    ex, body = make(omap)
    A = task("a", (10.0, 3.0), (4.0, 8.0), 40.0)
    B = task("b", (9.0, 4.0), (4.0, 8.0), 80.0)
    assert ex.apply(5, [A])
    assert not ex.apply(5, [B])
    assert not ex.apply(4, [B])
    assert ex.chain_ids() == ["a"] and ex.plan_id == 5


def test_uncommitted_queue_is_replaced(omap):
    ex, body = make(omap, pose=CHARGER, rest=True)
    ex.go_rest()
    assert ex.phase == Phase.RESTING
    A = task("a", (10.0, 3.0), (4.0, 8.0), 40.0)
    ex.apply(1, [A])
    assert ex.phase == Phase.TO_PICKUP  # woken: it leaves the charger at once
    # a plan that takes an un-started task away is fine; a delivered task is never started again
    run(ex, body, 0.0, 60.0, until=lambda ex, ev: ex.phase == Phase.UNLOADING)
    ex.apply(2, [A])
    run(ex, body, 40.0, 80.0, until=lambda ex, ev: ex.phase == Phase.RESTING)
    assert ex.delivered == [("a", pytest.approx(40.0, abs=0.11))]


def test_availability_after_committed_task(omap):
    ex, body = make(omap)
    A = task("a", (10.0, 3.0), (4.0, 8.0), 40.0, tu=2.0)
    assert ex.availability(5.0) == ((3.0, 2.0), 5.0, None)
    ex.apply(1, [A])
    assert ex.availability(5.0) == ((4.0, 8.0), 42.0, "a")


def test_map_change_replans_the_current_move(omap):
    ex, body = make(omap, pose=(3.0, 6.0))
    T = task("a", (4.0, 6.0), (20.0, 6.0), 100.0)
    ex.apply(1, [T])
    run(ex, body, 0.0, 50.0, until=lambda ex, ev: ex.phase in (Phase.TO_SPOT, Phase.TO_DELIVERY))
    before = list(ex.follower.path)
    assert max(p[1] for p in before) > 8.0  # over the top gap
    closed = omap.with_closures([Rect(0.5, 7.5, 11.5, 9.5)])  # the route to the gap from the left
    ex.set_oracle(oracle_for(closed, RADIUS), closed,
                  default_follower_factory(SPEED, ACCEL, RADIUS, closed, dt=DT))
    # the wall left of x=11 and the closure leave no way through: the loaded task fails with the reason
    evs = ex.drain()
    assert [e.kind for e in evs][:1] == ["failed"]
    assert evs[0].task == "a" and evs[0].data["loaded"] and "unreachable after map change" in evs[0].detail


def test_map_change_with_a_detour_keeps_the_task(omap):
    ex, body = make(omap, pose=(3.0, 6.0))
    T = task("a", (4.0, 6.0), (20.0, 6.0), 100.0)
    ex.apply(1, [T])
    run(ex, body, 0.0, 50.0, until=lambda ex, ev: ex.phase in (Phase.TO_SPOT, Phase.TO_DELIVERY))
    before = list(ex.follower.path)
    closed = omap.with_closures([Rect(6.0, 4.0, 8.0, 7.5)])  # a box on the way to the gap
    closed_paths = oracle_for(closed, RADIUS)
    assert isinstance(closed_paths, GridPaths)  # on a map: the grid planner, which has segment_free
    assert not all(closed_paths.segment_free(a, b) for a, b in zip(before, before[1:]))
    ex.set_oracle(closed_paths, closed,
                  default_follower_factory(SPEED, ACCEL, RADIUS, closed, dt=DT))
    assert not [e for e in ex.drain() if e.kind == "failed"]
    for a, b in zip(ex.follower.path, ex.follower.path[1:]):
        assert closed_paths.segment_free(a, b)
    _, events = run(ex, body, 0.0, 150.0, until=lambda ex, ev: ex.phase == Phase.RESTING)
    assert [e.data["actual"] for e in events if e.kind == "delivered"] == [pytest.approx(100.0, abs=0.11)]


def test_unreachable_pickup_fails_and_next_task_starts(omap):
    ex, body = make(omap)
    bad = task("bad", (11.75, 3.0), (4.0, 8.0), 40.0)  # inside the wall
    good = task("good", (4.0, 3.0), (6.0, 3.0), 30.0)
    ex.apply(1, [bad, good])
    evs = ex.drain()
    assert [(e.kind, e.task) for e in evs][:3] == [("started", "bad"), ("failed", "bad"), ("started", "good")]
    assert "pick-up unreachable" in evs[1].detail and not evs[1].data["loaded"]


def test_task_that_can_no_longer_be_delivered_in_time_is_given_up_and_the_next_starts(omap):
    ex, body = make(omap)
    T = task("a", (4.0, 3.0), (20.0, 6.0), 5.0)  # ~20 m to go, due at 5 s: impossible in time
    nxt = task("b", (4.0, 4.0), (6.0, 4.0), 60.0)
    ex.apply(1, [T, nxt])
    _, events = run(ex, body, 0.0, 80.0, until=lambda ex, ev: any(e.kind == "delivered" for e in ev))
    fail = [e for e in events if e.kind == "failed"]
    assert [e.task for e in fail] == ["a"] and fail[0].t <= 6.0
    assert "would arrive" in fail[0].detail and "after the delivery time" in fail[0].detail
    assert [e.task for e in events if e.kind == "delivered"] == ["b"]
    assert "a" not in [e.task for e in events if e.kind == "picked"] or fail[0].data["loaded"]


class BlockedBody(Body):
    """A body that cannot pass x = 8 (an obstacle the map does not know: a failed robot's body)."""

    def apply(self, v, dt):
        super().apply(v, dt)
        if self.x > 8.0:
            self.x, self.vx, self.vy = 8.0, 0.0, 0.0


def test_blocked_path_to_the_pickup_is_given_up_before_the_delivery_time_with_a_plain_reason(omap):
    ex, _ = make(omap)
    body = BlockedBody((3.0, 2.0))
    T = task("a", (10.0, 2.0), (12.0, 3.0), 40.0)  # 7 m: easy in time, but the way is blocked at x = 8
    nxt = task("b", (4.0, 4.0), (6.0, 4.0), 80.0)
    ex.apply(1, [T, nxt])
    _, events = run(ex, body, 0.0, 100.0, until=lambda ex, ev: any(e.kind == "delivered" for e in ev))
    fail = [e for e in events if e.kind == "failed"]
    assert [e.task for e in fail] == ["a"]
    assert fail[0].detail.startswith("could not reach the pick-up: path blocked"), fail[0].detail
    # given up once even full speed from where it is stuck cannot make it: before the delivery time
    assert 30.0 < fail[0].t < 40.0 and not fail[0].data["loaded"]
    assert [e.task for e in events if e.kind == "delivered"] == ["b"]


def test_blocked_robot_with_nothing_else_to_do_goes_to_rest(omap):
    ex, _ = make(omap)
    body = BlockedBody((3.0, 2.0))
    ex.apply(1, [task("a", (10.0, 2.0), (12.0, 3.0), 20.0)])
    _, events = run(ex, body, 0.0, 60.0, until=lambda ex, ev: any(e.kind == "resting" for e in ev))
    assert [e.kind for e in events if e.task == "a"] == ["started", "failed"]
    assert ex.phase == Phase.RESTING and ex.committed is None
