"""The coordinator warms its distance fields off its loop (coordinator/service.py, Service.want_fields):
each registered footprint gets every station's field on the current map, once per map version."""

from __future__ import annotations

import time

from coordinator.ledger import Ledger
from coordinator.service import Config, Service
from coordinator.state import CoordinatorState
from shared.clock import WallClock
from shared.maps import OccupancyMap, default_map_path
from shared.paths import FIELDS, STATION_KINDS, GridPaths, oracle_for
from tests.coordinator.helpers import register

RADIUS = 0.217  # no other test uses this footprint, so its fields are not in the shared cache already


def station_keys(omap, radius):
    g = oracle_for(omap, radius)
    assert isinstance(g, GridPaths)  # on a map: the grid planner, which has nodes_of
    pts = [p for kind in STATION_KINDS for p in omap.station_points(kind).values()]
    return {(omap.name, omap.version, round(radius, 6), int(n)) for n in g.nodes_of(pts)}


def test_a_registration_warms_every_station_field_once_per_map_version():
    omap = OccupancyMap.load(default_map_path())
    st = CoordinatorState(omap, speed_factor=1.0, row_deadline=0.5, initial_delay=0.0)
    svc = Service(Config(ledger=":memory:"), None, st,  # type: ignore[arg-type]  # no Zenoh session here
                  Ledger(":memory:"), WallClock())
    pose = next(iter(omap.station_points("charging").values()))
    st.on_alive("W", True, 0.0)
    assert st.on_register(register("W", pose, radius=RADIUS), 0.0) is None
    want = station_keys(omap, RADIUS)
    warm = lambda: [k for k in want if k in FIELDS]
    assert want and len(warm()) < len(want)  # not warm yet
    svc.want_fields()
    svc.want_fields()  # asked twice: warmed once
    assert len(svc._warmed) == 1
    deadline = time.monotonic() + 60.0
    while len(warm()) < len(want) and time.monotonic() < deadline:
        time.sleep(0.05)  # polling a condition with a deadline: the warm-up runs on its own thread
    assert len(warm()) == len(want), f"{len(want) - len(warm())} of {len(want)} station fields never warmed"
    svc._warm_q.put(None)
    svc._warmer.join(10)
    assert not svc._warmer.is_alive()
