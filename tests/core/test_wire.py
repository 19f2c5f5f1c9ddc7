import msgpack
import pytest

from shared.msgs_fleet import Assignment, Availability, CostRows, PlanRequest, SubmitTask, TaskMsg, chain_from_links
from shared.wire import SCHEMA_VERSION, WireError, decode, encode


def test_round_trip_keeps_types():
    req = PlanRequest(7, 1.5, 0.5, 2, 0.8, [TaskMsg("T1", (0.0, 1.0), (2.0, 3.0), 10.0, 1.0, 2.0, ["cold"])],
                      {"R1": Availability((0.0, 0.0), 1.5, "active", None)}, {"R1": [0]})
    back = decode(encode(req), PlanRequest)
    assert back == req and isinstance(back.tasks[0].pickup, tuple)


def test_ints_become_floats_and_infinity_survives():
    rows = CostRows(1, "R1", 0, [1, float("inf")], [1.0, float("inf")], [0.0, 3.0], {0: [float("inf"), 2]}, 1e6, 1)
    back = decode(encode(rows), CostRows)
    assert back.first == [1.0, float("inf")] and type(back.first[0]) is float and back.rows[0][1] == 2.0


@pytest.mark.parametrize("payload, words", [
    (b"\xc1", "not a msgpack message"),
    (msgpack.packb([1, 2]), "not a jitfleet message"),
    (msgpack.packb({"v": SCHEMA_VERSION + 1, "kind": "submit", "body": {}}), "schema version"),
    (msgpack.packb({"v": SCHEMA_VERSION, "kind": "nope", "body": {}}), "unknown message kind"),
    (msgpack.packb({"v": SCHEMA_VERSION, "kind": "submit", "body": {"pickup": [0, 0]}}), "missing field 'delivery'"),
    (msgpack.packb({"v": SCHEMA_VERSION, "kind": "submit",
                    "body": {"pickup": [0, 0], "delivery": [1, 1], "delivery_time": "soon"}}), "expected float, got str"),
    (msgpack.packb({"v": SCHEMA_VERSION, "kind": "submit",
                    "body": {"pickup": [0], "delivery": [1, 1], "delivery_time": 3}}), "expected 2 items"),
])
def test_bad_payloads_are_reported_not_raised_as_crashes(payload, words):
    with pytest.raises(WireError, match=words):
        decode(payload, SubmitTask)


def test_an_unexpected_kind_is_refused():
    with pytest.raises(WireError, match="expected submit"):
        decode(encode(Assignment(1, 0.0, {}, {}, [], [], [])), SubmitTask)


def test_chain_from_links_is_the_papers_algorithm_2_and_stops_on_a_cycle():
    assert chain_from_links("R1", {"R1": "T1"}, {"T1": "T3", "T3": "T5"}) == ["T1", "T3", "T5"]
    assert chain_from_links("R2", {"R1": "T1"}, {}) == []
    assert chain_from_links("R1", {"R1": "T1"}, {"T1": "T2", "T2": "T1"}) == ["T1", "T2"]
