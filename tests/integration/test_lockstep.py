"""The lockstep world (sim2d/server.py, --speed max) with real agent processes over a real router on loopback:
a kill -9ed agent stops being waited for at once, a SIGSTOPped one costs the timeout once and is reported,
and a WorldHold stops the world at a world time until it is released."""

from __future__ import annotations

import math
import os
import signal
import time

import pytest

from shared.maps import OccupancyMap, default_map_path
from shared.msgs_world import WorldHold
from shared.wire import encode

pytestmark = pytest.mark.integration

CHG = OccupancyMap.load(default_map_path()).station_points("charging")
POSES = [CHG[k] for k in sorted(CHG)[:2]]


def _world_t(fleet) -> float:
    return fleet.world_status().t


def _advances(fleet, world_s: float, wall_s: float) -> tuple[float, float]:
    """World seconds advanced in `wall_s` wall seconds (polling the world's status), failing below world_s."""
    t0, w0 = _world_t(fleet), time.monotonic()
    t = fleet.wait_for(lambda: (lambda x: x if x - t0 >= world_s else None)(_world_t(fleet)), timeout=wall_s,
                       what=f"the world to advance {world_s:g} s within {wall_s:g} wall s (from t={t0:.2f})")
    return t - t0, time.monotonic() - w0


def _start(fleet, timeout: str, frozen_lease_ms: int | None = None):
    fleet.start_router()
    fleet.start_world("max", "--lockstep-timeout", timeout)
    fleet.start_agent("a", POSES[0])
    extra = {} if frozen_lease_ms is None else {"lease_ms": frozen_lease_ms}
    fleet.start_agent("b", POSES[1], **extra)
    st = fleet.wait_for(lambda: (lambda s: s if s.waited == ["a", "b"] else None)(fleet.world_status()),
                        timeout=30, what="both agents to be lockstep participants")
    assert st.lockstep and st.stale == []
    return st  # on a loaded machine an agent may already have missed a short timeout once


def test_killed_agent_is_no_longer_waited_for(fleet):
    # a long timeout: if the world still waited for the dead agent, it would stand still for 60 s a step
    st = _start(fleet, timeout="60")
    assert st.missed == {}
    os.kill(fleet.by_name["agent-b"].pid, signal.SIGKILL)
    st = fleet.wait_for(lambda: (lambda s: s if "b" in s.dropped else None)(fleet.world_status()),
                        timeout=10, what="the world to drop agent b")
    assert st.dropped["b"] == "liveliness token gone" and st.waited == ["a"]
    adv, wall = _advances(fleet, world_s=5.0, wall_s=15.0)
    st = fleet.world_status()
    assert st.missed == {} and st.lockstep_wait_s == 0.0, st  # never waited out a timeout
    assert "b" in {r.id for r in st.robots}  # its body stays, an obstacle


def test_frozen_agent_costs_the_timeout_once_is_reported_and_rejoins(fleet):
    # b's lease is long, so its token stays while it is frozen: only the lockstep timeout notices it
    before = _start(fleet, timeout="1.0", frozen_lease_ms=60000)
    b = fleet.by_name["agent-b"]
    t_stop = _world_t(fleet)
    os.kill(b.pid, signal.SIGSTOP)
    missed_b = before.missed.get("b", 0)
    try:
        st = fleet.wait_for(lambda: (lambda s: s if s.stale == ["b"] else None)(fleet.world_status()),
                            timeout=10, what="the world to mark the frozen agent stale")
        assert st.missed.get("b", 0) == missed_b + 1 and st.waited == ["a"] and "b" not in st.dropped
        # it costs the timeout once, not on every step: a world waiting 1 s per 0.05 s step would make
        # 0.5 world s in 10 wall s
        adv, wall = _advances(fleet, world_s=5.0, wall_s=10.0)
        st = fleet.world_status()
        assert st.missed["b"] == missed_b + 1, st
        # every timeout the world waited out was one missed answer (of b, or of a slow a)
        assert st.lockstep_wait_s == pytest.approx(1.0 * sum(st.missed.values())), st
        assert st.t - t_stop >= 5.0
        assert any("b did not answer poses" in ln for ln in fleet.by_name["world"].lines), \
            fleet.by_name["world"].lines[-5:]
        # its body got a zero command
        me = next(r for r in st.robots if r.id == "b")
        assert math.hypot(me.vx, me.vy) < 1e-6
    finally:
        os.kill(b.pid, signal.SIGCONT)
    st = fleet.wait_for(lambda: (lambda s: s if s.waited == ["a", "b"] and not s.stale else None)(
        fleet.world_status()), timeout=10, what="the woken agent to be waited for again")
    assert st.missed["b"] >= missed_b + 1


def test_hold_stops_the_world_at_a_world_time_until_released(fleet):
    fleet.start_router()
    fleet.start_world("max", "--lockstep-timeout", "0.5")
    fleet.start_agent("a", POSES[0])
    fleet.wait_for(lambda: fleet.world_status().waited == ["a"], timeout=30, what="agent a to participate")
    pub = fleet.session.declare_publisher(fleet.keys.world_hold)
    until = _world_t(fleet) + 3.0
    pub.put(encode(WorldHold("test", until, lease=30.0)))
    st = fleet.wait_for(lambda: (lambda s: s if s.held_by == ["test"] else None)(fleet.world_status()),
                        timeout=10, what="the world to be held")
    assert until <= st.t < until + 0.051  # the first tick at or after `until`
    t_held, seq_held = st.t, st.seq
    w0 = time.monotonic()
    fleet.wait_for(lambda: time.monotonic() - w0 >= 1.0, timeout=5, what="a second of wall time")
    st = fleet.world_status()
    assert st.t == t_held and st.seq == seq_held, st  # held: no tick
    pub.put(encode(WorldHold("test", math.inf)))
    _advances(fleet, world_s=2.0, wall_s=10.0)
    assert fleet.world_status().held_by == []
