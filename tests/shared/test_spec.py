"""The fleet spec: one validator, one round trip through every place a robot's spec travels."""

from __future__ import annotations

import dataclasses

import pytest

from robot_agent.agent import parse_args
from shared.errors import SpecError, ValidationError, WireError
from shared.maps import OccupancyMap, default_map_path
from shared.model import Mode
from shared.msgs_fleet import Register
from shared.spec import FleetSpec, RobotSpec
from shared.wire import decode, encode

MAP = OccupancyMap.load(default_map_path())
CHARGERS = MAP.station_points("charging")


def test_a_spec_survives_the_file_the_wire_and_the_planning_model_unchanged(tmp_path):
    spec = RobotSpec("r1", (1.2, 3.0), speed=1.5, accel=0.8, radius=0.35, skills=("heavy", "cold"),
                     mode="rest", charger=(1.2, 3.0), cls="big")
    assert spec.skills == ("cold", "heavy") and spec.mode is Mode.REST  # normalised on construction
    fleet = FleetSpec((spec,))
    fleet.save(tmp_path / "fleet.json")
    assert FleetSpec.load(tmp_path / "fleet.json").robot("r1") == spec
    assert decode(encode(Register(spec, 42)), Register) == Register(spec, 42)
    robot = spec.robot(available_at=5.0)
    assert (robot.id, robot.pose, robot.speed, robot.radius, robot.skills, robot.mode, robot.available_at) == \
        ("r1", (1.2, 3.0), 1.5, 0.35, frozenset({"cold", "heavy"}), Mode.REST, 5.0)
    # every field of the spec is carried by to_dict, so a new attribute reaches the file and the wire
    assert {f.name for f in dataclasses.fields(RobotSpec)} - {"cls"} <= set(spec.to_dict())


@pytest.mark.parametrize("change, words", [
    ({"speed": 0}, "speed must be a finite number > 0"),
    ({"radius": float("nan")}, "radius must be a finite number > 0"),
    ({"mode": "failed"}, "mode must be 'active' or 'rest'"),
    ({"mode": "asleep"}, "mode must be 'active' or 'rest'"),
    ({"pose": (1.0,)}, "pose must be [x, y]"),
    ({"skills": "cold"}, "skills must be a list"),
    ({"id": "a/b"}, "robot id must be a non-empty name"),
])
def test_the_one_validator_names_the_field(change, words):
    base = {"id": "r1", "pose": (1.2, 3.0)}
    with pytest.raises(ValidationError, match=words.replace("[", r"\[").replace("]", r"\]")):
        RobotSpec(**{**base, **change})


def test_a_bad_spec_on_the_wire_is_refused_at_decode():
    good = encode(Register(RobotSpec("r1", (1.2, 3.0)), 1))
    bad = good.replace(b"active", b"failed")
    with pytest.raises(WireError, match="mode must be 'active' or 'rest'"):
        decode(bad, Register)


def test_fleet_tables_apply_classes_resolve_stations_and_give_distinct_chargers():
    classes = {"cold": {"speed": 0.9, "radius": 0.25, "skills": ["cold"]}}
    robots = [{"id": "c1", "class": "cold", "pose": [1.2, 3.0]}, {"id": "c2", "class": "cold", "pose": [1.2, 3.0],
                                                                   "speed": 1.1}]
    fleet = FleetSpec.from_tables(classes, robots, MAP)
    c1, c2 = fleet.robots
    assert (c1.speed, c1.radius, c1.skills, c1.cls) == (0.9, 0.25, ("cold",), "cold")
    assert c2.speed == 1.1  # a robot's own value overrides its class
    assert c1.charger in CHARGERS.values() and c2.charger in CHARGERS.values() and c1.charger != c2.charger
    named = FleetSpec.from_tables({}, [{"id": "x", "pose": "C01"}], MAP).robot("x")
    assert named.pose == CHARGERS["C01"]


def test_fleet_tables_report_every_error_at_once():
    with pytest.raises(SpecError) as e:
        FleetSpec.from_tables({"a": {"speed": -1}}, [{"id": "r1", "class": "nope", "pose": [1, 1]},
                                                     {"id": "r2", "pose": "NOWHERE"}, {"id": "r2", "pose": [1, 1]},
                                                     {"id": "r3"}], MAP)
    text = " | ".join(e.value.errors)
    for words in ("classes.a.speed must be a finite number > 0", "unknown class 'nope'",
                  "no station named 'NOWHERE'", "robot 'r3': missing field 'pose'"):
        assert words in text, text


def test_the_agent_reads_its_robot_from_the_fleet_file_and_flags_override_it(tmp_path):
    spec = RobotSpec("r7", (1.2, 6.0), speed=0.9, radius=0.25, skills=("cold",), charger=(1.2, 6.0))
    FleetSpec((spec,)).save(tmp_path / "fleet.json")
    cfg = parse_args(["--fleet", str(tmp_path / "fleet.json"), "--id", "r7", "--no-world"])
    assert cfg.spec == spec
    cfg = parse_args(["--fleet", str(tmp_path / "fleet.json"), "--id", "r7", "--speed", "1.4", "--mode", "rest"])
    assert cfg.spec == spec.with_(speed=1.4, mode=Mode.REST)
    with pytest.raises(SystemExit):  # a robot the file does not hold: one line on stderr, exit status 2
        parse_args(["--fleet", str(tmp_path / "fleet.json"), "--id", "nobody"])
