import pytest

from shared.errors import ValidationError
from shared.model import Mode, Robot, Task


def task(**kw):
    d = {"id": "T1", "pickup": [1, 1], "delivery": [2, 2], "delivery_time": 10}
    d.update(kw)
    return d


def test_task_round_trip():
    t = Task.from_dict(task(load_time=1, unload_time=2, skills=["cold"]))
    assert t.finish_time == 12
    assert Task.from_dict(t.to_dict()) == t


@pytest.mark.parametrize("kw, words", [
    ({"load_time": -1}, "load_time must be >= 0"),
    ({"delivery_time": "soon"}, "delivery_time must be a number"),
    ({"pickup": [1]}, "pickup must be a pair"),
    ({"colour": "red"}, "unknown field"),
    ({"skills": "cold"}, "list of skill names"),
])
def test_task_errors_are_specific(kw, words):
    with pytest.raises(ValidationError, match=words):
        Task.from_dict(task(**kw))


def test_delivery_time_must_be_after_now():
    with pytest.raises(ValidationError, match="not after now"):
        Task.from_dict(task(delivery_time=5), now=5)


def test_robot_validation_and_class():
    r = Robot.from_dict({"id": "R1", "pose": [0, 0], "speed": 1.0, "radius": 0.3, "skills": ["heavy"], "mode": "rest"})
    assert r.mode is Mode.REST and r.robot_class.skills == ("heavy",)
    with pytest.raises(ValidationError, match="speed must be > 0"):
        Robot.from_dict({"id": "R1", "pose": [0, 0], "speed": 0})
    with pytest.raises(ValidationError, match="mode must be one of"):
        Robot.from_dict({"id": "R1", "pose": [0, 0], "speed": 1, "mode": "asleep"})
