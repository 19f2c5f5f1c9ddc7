"""What the coordinator's state pieces produce for the service: events to publish, and replan triggers."""

from __future__ import annotations

from typing import Any

from coordinator.records import Trigger
from shared.msgs_fleet import EventKind, FleetEvent

__all__ = ["Outbox"]


class Outbox:
    """Shared by the registry, the task book and the rounds; owned by the CoordinatorState facade.

    `events` are the FleetEvents (times in world seconds) not yet drained, `counts` how many of each kind
    were ever emitted, `triggers` why a planning round is wanted (cleared when a round begins).
    """

    def __init__(self) -> None:
        self.events: list[FleetEvent] = []
        self.counts: dict[str, int] = {}
        self.triggers: set[Trigger] = set()

    def event(self, t: float, kind: EventKind, robot: str | None = None, task: str | None = None, detail: str = "",
              **data: Any) -> FleetEvent:
        """Record a FleetEvent at world time `t`."""
        ev = FleetEvent(t, kind, robot, task, detail, data)
        self.events.append(ev)
        self.counts[kind] = self.counts.get(kind, 0) + 1
        return ev

    def trigger(self, why: Trigger) -> None:
        """Ask for a planning round."""
        self.triggers.add(why)

    def drain(self) -> list[FleetEvent]:
        """The events since the last drain, oldest first."""
        out, self.events = self.events, []
        return out
