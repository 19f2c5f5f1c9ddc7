import numpy as np
import pytest

from shared.errors import ValidationError
from shared.maps import OccupancyMap, Rect, default_map_path
from shared.paths import FieldCache, GridPaths, path_length

CORRIDOR = """
##########
#........#
#.######.#
#........#
##########
"""


def test_ascii_orientation_first_line_is_top():
    m = OccupancyMap.from_ascii("#..\n...\n", resolution=1.0)
    assert m.occupied[1, 0] and not m.occupied[0, 0]  # row 0 is the bottom line


def test_ros_map_round_trip(tmp_path):
    m = OccupancyMap.from_ascii(CORRIDOR, resolution=0.5, origin=(-1.0, 2.0))
    m = OccupancyMap(m.occupied, m.resolution, m.origin, {"charging": {"C0": (0.0, 3.0)}}, name="x")
    m.save(tmp_path / "x.yaml")
    back = OccupancyMap.load(tmp_path / "x.yaml")
    assert np.array_equal(back.occupied, m.occupied)
    assert back.resolution == 0.5 and back.origin == (-1.0, 2.0)
    assert back.stations["charging"]["C0"] == (0.0, 3.0)


def test_ros_map_thresholds_and_negate(tmp_path):
    from PIL import Image

    # 0 = black = occupied, 254 = free, 205 = unknown (ROS map_saver's grey) -> not free
    img = np.array([[0, 254, 205]], dtype=np.uint8)
    Image.fromarray(img, mode="L").save(tmp_path / "m.pgm")
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 1.0\norigin: [0, 0, 0]\nnegate: 0\n"
                                     "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    m = OccupancyMap.load(tmp_path / "m.yaml")
    assert m.occupied.tolist() == [[True, False, True]]
    (tmp_path / "n.yaml").write_text("image: m.pgm\nresolution: 1.0\norigin: [0, 0, 0]\nnegate: 1\n")
    assert OccupancyMap.load(tmp_path / "n.yaml").occupied.tolist() == [[False, True, True]]


def test_bad_map_file_is_a_clear_error(tmp_path):
    (tmp_path / "bad.yaml").write_text("resolution: 0.1\n")
    with pytest.raises(ValidationError, match="missing 'image'"):
        OccupancyMap.load(tmp_path / "bad.yaml")


def test_inflation_blocks_a_corridor_narrower_than_the_robot():
    # a 1 m wide gap in a wall at 0.1 m resolution
    occ = np.zeros((60, 60), dtype=bool)
    occ[30:32, :] = True
    occ[30:32, 25:35] = False  # 1.0 m gap
    m = OccupancyMap(occ, 0.1)
    small = GridPaths(m, 0.3, FieldCache())
    big = GridPaths(m, 0.6, FieldCache())
    a, b = (3.0, 1.0), (3.0, 5.0)
    assert np.isfinite(small.distance(a, b))
    assert big.distance(a, b) == np.inf
    assert big.path(a, b) is None


def test_distances_follow_the_walls_and_paths_are_free():
    m = OccupancyMap.from_ascii(CORRIDOR, resolution=1.0)
    g = GridPaths(m, 0.0, FieldCache())
    a, b = (1.5, 3.5), (1.5, 1.5)  # top-left and bottom-left, the wall row between them
    assert g.distance(a, b) == pytest.approx(2.0)
    far = (8.5, 1.5)
    d = g.distance((1.5, 1.5), far)
    assert d == pytest.approx(7.0)
    p = g.path(a, far)
    assert p is not None and p[0] == a and p[-1] == far
    assert all(g.segment_free(u, v) for u, v in zip(p, p[1:], strict=False))
    assert path_length(p) <= g.distance(a, far) + 1e-9


def test_a_path_reuses_the_start_field_when_only_that_one_is_cached():
    m = OccupancyMap.load(default_map_path())
    cache = FieldCache()
    g = GridPaths(m, 0.3, cache)
    a, b = (3.0, 3.0), (35.0, 20.0)
    for pt in (a, b):
        m.check_point(pt, "test point")
    g.distances(a, [b])  # a's field only, as an agent has from costing its rows
    assert len(cache) == 1
    p = g.path(a, b)
    assert len(cache) == 1, "the path computed a new field for its goal"
    assert p is not None and p[0] == a and p[-1] == b
    assert all(g.segment_free(u, v) for u, v in zip(p, p[1:], strict=False))
    # the same length, within smoothing, as the path descended from the goal's own field
    q = GridPaths(m, 0.3, FieldCache()).path(a, b)
    assert q is not None
    assert path_length(p) == pytest.approx(path_length(q), rel=0.02)
    assert path_length(p) <= g.distance(a, b) + 1e-6


def test_unreachable_and_outside_points():
    m = OccupancyMap.from_ascii(CORRIDOR, resolution=1.0)
    g = GridPaths(m, 0.0, FieldCache())
    assert g.distance((1.5, 1.5), (50.0, 50.0)) == np.inf
    with pytest.raises(ValidationError, match="outside the map"):
        m.check_point((50.0, 1.0), "pickup")
    with pytest.raises(ValidationError, match="inside an obstacle"):
        m.check_point((3.5, 2.5), "pickup")


def test_closure_blocks_a_path_and_changes_version():
    m = OccupancyMap.from_ascii(CORRIDOR, resolution=1.0)
    closed = m.with_closures([Rect(4.0, 3.0, 5.0, 4.0)])  # block the top corridor
    assert closed.version == m.version + 1
    before = GridPaths(m, 0.0, FieldCache()).distance((1.5, 3.5), (8.5, 3.5))
    after = GridPaths(closed, 0.0, FieldCache()).distance((1.5, 3.5), (8.5, 3.5))
    assert before == pytest.approx(7.0) and after > before + 3.0


def test_field_cache_reuses_fields_and_drops_old_versions():
    m = OccupancyMap.from_ascii(CORRIDOR, resolution=1.0)
    cache = FieldCache()
    g = GridPaths(m, 0.0, cache)
    g.distance((1.5, 1.5), (8.5, 1.5))
    g.distance((1.5, 1.5), (8.5, 3.5))
    assert cache.hits >= 1 and len(cache) == 1
    GridPaths(m.with_closures([Rect(4.0, 3.0, 5.0, 4.0)]), 0.0, cache)
    assert len(cache) == 0


def test_bundled_warehouse_map_stations_are_reachable():
    m = OccupancyMap.load(default_map_path())
    assert 35 <= m.width <= 45 and 20 <= m.height <= 30 and m.resolution == 0.1
    g = GridPaths(m, 0.45, FieldCache())
    charger = next(iter(m.stations["charging"].values()))
    pts = [p for kind in ("pickup", "packing", "charging") for p in m.stations[kind].values()]
    assert len(m.stations["charging"]) >= 20
    assert np.isfinite(g.distances(charger, pts)).all()
