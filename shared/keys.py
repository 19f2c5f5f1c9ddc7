"""Every Zenoh key expression of jitfleet, in one place. A fleet lives under `jitfleet/<ns>/`."""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_NS = "default"


@dataclass(frozen=True, slots=True)
class Keys:
    """The key expressions of one fleet (namespace `ns`); methods take a robot id for per-robot keys and
    the `*_all` properties are the wildcards that match every robot's."""

    ns: str = DEFAULT_NS

    @property
    def root(self) -> str:
        """The fleet's prefix: every key lives under it."""
        return f"jitfleet/{self.ns}"

    # --- world (sim2d) --------------------------------------------------------------------------
    def world_cmd(self, robot: str) -> str:
        """Velocity command for one robot (agent -> world)."""
        return f"{self.root}/world/cmd/{robot}"

    @property
    def world_cmd_all(self) -> str:
        """Every robot's velocity commands (the world subscribes)."""
        return f"{self.root}/world/cmd/*"

    @property
    def world_poses(self) -> str:
        """Poses and velocities of every robot at a fixed rate (world -> all)."""
        return f"{self.root}/world/poses"

    @property
    def world_clock(self) -> str:
        """The simulated clock (world -> all)."""
        return f"{self.root}/world/clock"

    @property
    def world_contacts(self) -> str:
        """Contacts the physics saw (world -> all)."""
        return f"{self.root}/world/events/contact"

    @property
    def world_map(self) -> str:
        """Map changes: the current set of closures and the map version (world -> all)."""
        return f"{self.root}/world/map"

    @property
    def world_hold(self) -> str:
        """Lockstep holds: WorldHold (anyone -> world)."""
        return f"{self.root}/world/hold"

    @property
    def world_status(self) -> str:
        """Queryable: time, speed factor, robots, contacts so far."""
        return f"{self.root}/world/status"

    @property
    def world_control(self) -> str:
        """Queryable: spawn a robot, mark one failed, remove one, close or open a road."""
        return f"{self.root}/world/control"

    def world_body(self, robot: str) -> str:
        """Queryable: spawn or remove this robot's own body (its agent -> world): SpawnRobot, RemoveRobot."""
        return f"{self.root}/world/body/{robot}"

    @property
    def world_body_all(self) -> str:
        """Every robot's body queryable (the world serves them)."""
        return f"{self.root}/world/body/*"

    # --- fleet (agents and coordinator) ---------------------------------------------------------
    def alive(self, robot: str) -> str:
        """Liveliness token of one agent."""
        return f"{self.root}/alive/{robot}"

    @property
    def alive_all(self) -> str:
        """Every agent's liveliness token (the coordinator and a lockstep world watch them)."""
        return f"{self.root}/alive/*"

    @property
    def coordinator_alive(self) -> str:
        """Liveliness token of the coordinator: agents replay their journals when it (re)appears."""
        return f"{self.root}/coordinator/alive"

    def router_alive(self, zid: str) -> str:
        """Liveliness token of one router serving this fleet (`jitfleet router --ns`), by its Zenoh id."""
        return f"{self.root}/router/alive/{zid}"

    @property
    def router_alive_all(self) -> str:
        """Every router's token: an agent that loses the coordinator's token together with a router's knows
        that the coordinator's site is cut off (not crashed) and keeps only what is on board."""
        return f"{self.root}/router/alive/*"

    def agent_register(self, robot: str) -> str:
        """One agent's spec (Register), at start and whenever the coordinator says Hello."""
        return f"{self.root}/agent/{robot}/register"

    @property
    def agent_register_all(self) -> str:
        """Every agent's Register (the coordinator subscribes)."""
        return f"{self.root}/agent/*/register"

    def agent_report(self, robot: str) -> str:
        """Task events and state reports of one agent (picked, delivered, failed, conflict, idle)."""
        return f"{self.root}/agent/{robot}/report"

    @property
    def agent_report_all(self) -> str:
        """Every agent's reports (the coordinator subscribes)."""
        return f"{self.root}/agent/*/report"

    def agent_status(self, robot: str) -> str:
        """Queryable of one agent: its mode, pose, chain, current step."""
        return f"{self.root}/agent/{robot}/status"

    @property
    def plan_request(self) -> str:
        """Coordinator -> agents: tasks and availability to cost, with a plan id and a deadline."""
        return f"{self.root}/plan/request"

    def plan_rows(self, robot: str) -> str:
        """Agent -> coordinator: cost rows for one plan request."""
        return f"{self.root}/plan/rows/{robot}"

    @property
    def plan_rows_all(self) -> str:
        """Every agent's cost rows (the coordinator subscribes)."""
        return f"{self.root}/plan/rows/*"

    @property
    def assignment(self) -> str:
        """Coordinator -> agents: the versioned assignment."""
        return f"{self.root}/plan/assignment"

    @property
    def tasks(self) -> str:
        """Queryable: submit a task, get accepted (robot, times) or rejected (reason)."""
        return f"{self.root}/coordinator/tasks"

    @property
    def status(self) -> str:
        """Queryable: the coordinator's status."""
        return f"{self.root}/coordinator/status"

    @property
    def control(self) -> str:
        """Queryable: an operator's ControlRequest (cancel, decommission, recommission, clear, roads)."""
        return f"{self.root}/coordinator/control"

    @property
    def events(self) -> str:
        """The fleet's event stream (coordinator -> anyone)."""
        return f"{self.root}/events"


def robot_from_key(key: str) -> str:
    """The robot id in `.../<kind>/<robot>/...` keys such as alive/<id>, cmd/<id>, agent/<id>/report."""
    parts = str(key).split("/")
    for marker in ("alive", "cmd", "rows"):
        if marker in parts:
            i = parts.index(marker)
            if i + 1 < len(parts):
                return parts[i + 1]
    if "agent" in parts:
        i = parts.index("agent")
        if i + 1 < len(parts):
            return parts[i + 1]
    raise ValueError(f"no robot id in key {key!r}")
