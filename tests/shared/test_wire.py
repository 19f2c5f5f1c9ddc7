import msgpack
import numpy as np
import pytest

from shared.errors import WireError
from shared.model import Mode
from shared.msgs_fleet import (
    Assignment,
    Availability,
    CostRows,
    PlanRequest,
    SubmitTask,
    TaskMsg,
    TaskTable,
    chain_from_links,
)
from shared.wire import SCHEMA_VERSION, decode, encode


def test_round_trip_keeps_types():
    req = PlanRequest(7, 1.5, 0.5, 2, 0.8,
                      TaskTable.of([TaskMsg("T1", (0.0, 1.0), (2.0, 3.0), 10.0, 1.0, 2.0, ["cold"])]),
                      {"R1": Availability((0.0, 0.0), 1.5, Mode.ACTIVE, None)}, {"R1": [0]})
    back = decode(encode(req), PlanRequest)
    assert back == req and isinstance(back.tasks, TaskTable)
    t = back.tasks.tasks()[0]
    assert t == TaskMsg("T1", (0.0, 1.0), (2.0, 3.0), 10.0, 1.0, 2.0, ["cold"]).task()
    assert isinstance(t.pickup, tuple) and type(t.pickup[0]) is float and back.tasks.task(0) == t


def test_ints_become_floats_and_infinity_survives():
    # plain lists (and ints) on purpose: the message makes them float64 arrays
    rows = CostRows(1, "R1", 0, [1, float("inf")], [1.0, float("inf")], [0.0, 3.0],  # type: ignore[arg-type]
                    {0: [float("inf"), 2]}, 1e6, 1)  # type: ignore[dict-item]
    back = decode(encode(rows), CostRows)
    assert back.first.dtype == np.float64 and back.first.tolist() == [1.0, float("inf")]
    assert back.rows[0].tolist() == [float("inf"), 2.0] and back.first.flags.writeable


# --- packed rows: what a bad agent (or a bit flip) can send -----------------------------------------

def _rows_body(**change):
    good = CostRows(5, "R1", 0, np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0]), np.array([0.0, -1.0, -2.0]),
                    {1: np.array([np.inf, 4.0, 5.0])}, 1e6, 0.1)
    raw = msgpack.unpackb(encode(good), raw=False, strict_map_key=False)
    raw["body"].update(change)
    return msgpack.packb(raw, use_bin_type=True)


def _packed(values, dtype="<f8", shape=None):
    a = np.asarray(values, dtype=dtype)
    return {"dtype": dtype, "shape": list(a.shape) if shape is None else shape, "data": a.tobytes()}


def test_packed_rows_round_trip_bit_exact_and_float32_is_widened():
    vals = np.array([0.1, 1e6, np.inf, 123.456789012345])
    rows = CostRows(1, "R1", 3, vals, vals, (-vals[:3]).tolist() + [0.0], {0: vals, 2: vals[::-1].copy()}, 1e6, 1)
    back = decode(encode(rows), CostRows)
    assert back.first.tobytes() == vals.tobytes() and back.rows[2].tobytes() == vals[::-1].tobytes()
    f32 = decode(_rows_body(first=_packed([1.5, 2.5, 3.5], "<f4")), CostRows)
    assert f32.first.dtype == np.float64 and f32.first.tolist() == [1.5, 2.5, 3.5]


@pytest.mark.parametrize("change, words", [
    ({"first": _packed([1.0, 2.0, 3.0], shape=[4])}, "bytes do not hold shape"),  # wrong length
    ({"first": {**_packed([1.0, 2.0, 3.0]), "data": b"\0" * 23}}, "bytes do not hold shape"),  # truncated
    ({"first": _packed([1.0, 2.0])}, "1-D of one length"),  # shorter than the other first-row arrays
    ({"rows": {1: _packed([1.0, 2.0])}}, "row 1 has shape"),
    ({"first": _packed([1.0, 2.0, 3.0], ">f8")}, "dtype '>f8' is not one of"),  # big-endian
    ({"first": _packed([1, 2, 3], "<i8")}, "dtype '<i8' is not one of"),  # ints
    ({"first": {**_packed([1.0, 2.0, 3.0]), "dtype": "float64"}}, "dtype 'float64'"),
    ({"first": [1.0, 2.0, 3.0]}, "expected a packed float array, got list"),  # the old list form
    ({"first": {**_packed([1.0, 2.0, 3.0]), "shape": [-3]}}, "shape must be"),
    ({"first": {**_packed([1.0, 2.0, 3.0]), "shape": [1, 1, 3]}}, "shape must be"),
    ({"first": {**_packed([1.0, 2.0, 3.0]), "data": "abc"}}, "data must be bytes"),
    ({"first": _packed([1.0, np.nan, 3.0])}, "first holds NaN"),
    ({"first_late": _packed([0.0, np.nan, 3.0])}, "first_late holds NaN"),
    ({"rows": {1: _packed([np.nan, 1.0, 2.0])}}, "row 1 holds NaN"),
    ({"first_distance": _packed([1.0, -2.0, 3.0])}, "negative"),
    ({"rows": {"1": _packed([1.0, 1.0, 2.0])}}, "expected int, got str"),
    ({"kappa": float("nan")}, "kappa"),
])
def test_a_bad_packed_row_is_a_wire_error_with_its_reason(change, words):
    with pytest.raises(WireError, match=words):
        decode(_rows_body(**change), CostRows)


@pytest.mark.parametrize("change, words", [
    ({"ids": ["a", "b"]}, "must be 2x7"),
    ({"ids": ["a", "a", "c"]}, "distinct"),
    ({"ids": ["a", "", "c"]}, "distinct non-empty"),
    ({"values": _packed(np.full((3, 6), 1.0))}, "must be 3x7"),
    ({"values": _packed(np.full((3, 7), np.inf))}, "finite"),
    ({"values": _packed(np.full((3, 7), -1.0))}, "load and unload"),
    ({"skills": {7: ["cold"]}}, "skills for row 7"),
    ({"skills": {0: "cold"}}, "expected a list"),
])
def test_a_bad_task_table_is_a_wire_error(change, words):
    tab = TaskTable.of([TaskMsg(i, (0.0, 1.0), (2.0, 3.0), 10.0 + k, 1.0, 2.0) for k, i in enumerate("abc")])
    req = PlanRequest(7, 1.5, 0.5, 2, 0.8, tab, {"R1": Availability((0.0, 0.0), 1.5, Mode.ACTIVE, None)}, {"R1": [0]})
    raw = msgpack.unpackb(encode(req), raw=False, strict_map_key=False)
    raw["body"]["tasks"].update(change)
    with pytest.raises(WireError, match=words):
        decode(msgpack.packb(raw, use_bin_type=True), PlanRequest)

def test_a_shard_row_outside_the_task_table_is_a_wire_error():
    tab = TaskTable.of([TaskMsg("a", (0.0, 1.0), (2.0, 3.0), 10.0)])
    raw = msgpack.unpackb(encode(PlanRequest(7, 1.5, 0.5, 2, 0.8, tab, {}, {"R1": [0]})), raw=False)
    raw["body"]["shards"] = {"R1": [0, 3]}
    with pytest.raises(WireError, match="outside"):
        decode(msgpack.packb(raw, use_bin_type=True), PlanRequest)


def test_task_table_keeps_ids_times_and_skills():
    msgs = [TaskMsg("x", (1.0, 2.0), (3.0, 4.0), 50.0, 1.5, 2.5, ["cold", "heavy"]),
            TaskMsg("y", (5.0, 6.0), (7.0, 8.0), 60.0)]
    back = decode(encode(Assignment(9, 0.0, {"R1": "x"}, {"x": "y"}, TaskTable.of(msgs), [], [])), Assignment)
    assert back.tasks.tasks() == [m.task() for m in msgs] and back.tasks.skills == {0: ["cold", "heavy"]}
    assert len(decode(encode(Assignment(1, 0.0, {}, {}, TaskTable.of([]), [], [])), Assignment).tasks) == 0


@pytest.mark.parametrize("payload, words", [
    (b"\xc1", "not a msgpack message"),
    (msgpack.packb([1, 2]), "not a jitfleet message"),
    (msgpack.packb({"v": SCHEMA_VERSION + 1, "kind": "submit", "body": {}}), "schema version"),
    (msgpack.packb({"v": SCHEMA_VERSION, "kind": "nope", "body": {}}), "unknown message kind"),
    (msgpack.packb({"v": SCHEMA_VERSION, "kind": "submit", "body": {"pickup": [0, 0]}}), "missing field 'delivery'"),
    (msgpack.packb({"v": SCHEMA_VERSION, "kind": "submit",
                    "body": {"pickup": [0, 0], "delivery": [1, 1], "delivery_time": "soon"}}),
     "expected float, got str"),
    (msgpack.packb({"v": SCHEMA_VERSION, "kind": "submit",
                    "body": {"pickup": [0], "delivery": [1, 1], "delivery_time": 3}}), "expected 2 items"),
])
def test_bad_payloads_are_reported_not_raised_as_crashes(payload, words):
    with pytest.raises(WireError, match=words):
        decode(payload, SubmitTask)


def test_an_unexpected_kind_is_refused():
    with pytest.raises(WireError, match="expected submit"):
        decode(encode(Assignment(1, 0.0, {}, {}, TaskTable.of([]), [], [])), SubmitTask)


def test_chain_from_links_is_the_papers_algorithm_2_and_stops_on_a_cycle():
    assert chain_from_links("R1", {"R1": "T1"}, {"T1": "T3", "T3": "T5"}) == ["T1", "T3", "T5"]
    assert chain_from_links("R2", {"R1": "T1"}, {}) == []
    assert chain_from_links("R1", {"R1": "T1"}, {"T1": "T2", "T2": "T1"}) == ["T1", "T2"]
