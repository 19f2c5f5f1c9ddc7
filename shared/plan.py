"""What a solver returns: chains per robot, woken and rested robots, rejected tasks with reasons."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any


# Kept a (str, Enum) rather than StrEnum: StrEnum's str() and format() give the value, not
# "RejectCode.X", which would change any message that formats a code.
class RejectCode(str, Enum):  # noqa: UP042
    """Why a task was rejected; the value is what messages and reports carry."""

    MISSING_SKILL = "missing_skill"  # no robot in the fleet has the skills
    UNREACHABLE = "unreachable"  # pick-up or delivery cannot be reached by any robot with the skills
    TOO_LATE = "too_late"  # even the best-placed robot would arrive after the delivery time
    FLEET_BUSY = "fleet_busy"  # feasible alone, but the robots that could do it are needed elsewhere
    INFEASIBLE = "infeasible"  # the supplied cost matrices allow no robot to do it


@dataclass(frozen=True, slots=True)
class Rejection:
    """A task the plan does not do, with its code and a one-line reason for people."""

    task: str
    code: RejectCode
    reason: str
    robot: str | None = None  # the robot that came closest, where there is one
    short_by: float | None = None  # seconds it would be late

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (short_by rounded to milliseconds); robot and short_by only where set."""
        d: dict[str, Any] = {"task": self.task, "code": self.code.value, "reason": self.reason}
        if self.robot is not None:
            d["robot"] = self.robot
        if self.short_by is not None:
            d["short_by"] = round(self.short_by, 3)
        return d


@dataclass(slots=True)
class Plan:
    """A solver's answer for one `shared.costs.Problem`.

    Attributes:
        total_distance: metres driven over all chains (to each pick-up and on to its delivery).
        solves: assignment solves the solver used; solve_ms: its wall time in milliseconds.
        method: the solver that produced it; notes: free-form remarks from the solver.
    """

    chains: dict[str, list[str]]  # robot id -> task ids in order (robots with work only)
    activated: list[str]  # rest robots woken by this plan
    rest: list[str]  # robots without work after this plan (active ones are sent to rest)
    rejected: list[Rejection]
    total_distance: float
    solves: int
    solve_ms: float
    method: str
    notes: list[str] = field(default_factory=list)

    @property
    def robots_used(self) -> int:
        """Robots with work in this plan."""
        return len(self.chains)

    def robot_of(self) -> dict[str, str]:
        """Task id -> the robot that does it (planned tasks only)."""
        return {t: r for r, ts in self.chains.items() for t in ts}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (distance rounded to 0.1 mm, solve time to microseconds)."""
        return {
            "method": self.method,
            "chains": self.chains,
            "activated": self.activated,
            "rest": self.rest,
            "rejected": [r.to_dict() for r in self.rejected],
            "robots_used": self.robots_used,
            "total_distance": round(self.total_distance, 4),
            "solves": self.solves,
            "solve_ms": round(self.solve_ms, 3),
            "notes": self.notes,
        }
