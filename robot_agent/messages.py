"""The agent's own status reply (keys.agent_status(robot)); the fleet protocol is in shared/msgs_fleet.py."""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.wire import message


@message("agent_status")
@dataclass(slots=True)
class AgentStatus:
    robot: str
    mode: str  # active | rest
    phase: str  # robot_agent.executor.Phase value
    t: float  # world time
    pose: tuple[float, float]
    task: str | None = None  # the committed task
    loaded: bool = False
    chain: list[str] = field(default_factory=list)  # committed task first, then the planned ones
    plan_id: int = 0
    map_version: int = 0
    world: bool = True  # drives a body in sim2d (False: integrates its own kinematic body)
    pid: int = 0
    delivered: int = 0
    plans_seen: int = 0
    rows_sent: int = 0
