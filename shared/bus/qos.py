"""Quality of service on the bus, in one table: each key's role -> priority, congestion control, express.

Every process declares its publishers with `declare_publisher(session, key, Role.X)`, so a key's QoS is
chosen here and nowhere else. Two profiles, selected by the environment variable `JF_BUS_PROFILE` (read
when a session opens, so a launcher or a benchmark can run both side by side):

- `tuned` (the default):
  - velocity commands at INTERACTIVE_HIGH, DROP, express: a late command is worth nothing, the next one
    replaces it, and nothing else may queue in front of it;
  - the world's state topics (poses, clock) at INTERACTIVE_LOW, DROP: only the newest sample matters;
  - the planning round's coordinator -> agents messages (plan request, assignment, the lockstep hold) at
    DATA_HIGH, BLOCK: never dropped, never behind cost rows;
  - cost rows, reports and registrations at DATA, BLOCK: a lost row makes the whole round wait out its
    row deadline, a lost report loses a pick-up or a delivery. Zenoh's queries and replies are BLOCK at
    DATA too, so DATA carries no DROP traffic at all (zenoh#2584: a BLOCK message holds the priority's
    pipeline lock while it waits, and stalls DROP traffic of the same priority);
  - the event stream and contacts, for observers, at DATA_LOW, DROP: a slow observer never holds the fleet.
  Every session, router included, turns Zenoh's shared memory off (`SESSION_CONFIG`): Zenoh 1.10 enables it
  by default with a "transport optimization" that moves every put, query and reply of 3072 bytes or more
  into shared memory, creating the process's 16 MB pool (mlocked, every page zeroed) at its first such
  message, and making every receiver map the new segment. Cost rows cross 3072 bytes at about 60 open
  tasks: the twenty agents then create their pools in the same round, both cores are busy zeroing pages
  for 0.3-2 s and the round misses its row deadline. That was the intermittent stall of issue 14, once
  per process lifetime (tests/bench/README.md, "Fleet replan latency"); our messages are a few kB, which
  a copy moves in microseconds, and a fleet's processes need not share a host.
  Each client process also runs Zenoh on fewer runtime threads (`RUNTIME`, through `ZENOH_RUNTIME`, unless
  that variable is already set): about six per session by default, 130 on a 20-agent fleet on 2 cores. The
  router, the hub every message crosses, keeps Zenoh's default pools.
- `legacy`: Zenoh's defaults everywhere (DATA, DROP, not express, six runtime threads, shared memory on),
  as before issue 14;
  kept so that `tests/bench/bench_fleet.py --bus legacy,tuned` compares both in one run.

Subscriber callbacks never block Zenoh's threads: they decode and put into an unbounded queue, and the
agents' poses callback keeps only the newest sample (shared/bus/node.py, robot_agent/agent.py).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import StrEnum

import zenoh

PROFILE_ENV = "JF_BUS_PROFILE"
PROFILES = ("tuned", "legacy")
DEFAULT_PROFILE = "tuned"

# One worker thread per runtime pool; the acceptor and the housekeeping pools run on the app pool.
RUNTIME = "(app: (worker_threads: 1), acc: (handover: app), net: (handover: app), tx: (worker_threads: 1), " \
          "rx: (worker_threads: 1))"


class Role(StrEnum):
    """What a key carries, as far as the bus is concerned."""

    COMMAND = "command"  # world/cmd/<robot>: velocity commands
    STATE = "state"  # world/poses, world/clock, world/map: the newest sample replaces the others
    PLAN = "plan"  # plan/request, plan/assignment, world/hold: the round's coordinator -> agents messages
    ROWS = "rows"  # plan/rows/<robot>: cost rows, agent -> coordinator
    REPORT = "report"  # agent/<robot>/report and /register: task events, state, specs
    EVENT = "event"  # events, world/events/contact: for observers


@dataclass(frozen=True, slots=True)
class QoS:
    """How a publisher of one role sends: its Zenoh priority, congestion control and express flag."""

    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    express: bool = False


_P, _C = zenoh.Priority, zenoh.CongestionControl

TUNED: dict[Role, QoS] = {
    Role.COMMAND: QoS(_P.INTERACTIVE_HIGH, _C.DROP, express=True),
    Role.STATE: QoS(_P.INTERACTIVE_LOW, _C.DROP),
    Role.PLAN: QoS(_P.DATA_HIGH, _C.BLOCK),
    Role.ROWS: QoS(_P.DATA, _C.BLOCK),
    Role.REPORT: QoS(_P.DATA, _C.BLOCK),
    Role.EVENT: QoS(_P.DATA_LOW, _C.DROP),
}
LEGACY: dict[Role, QoS] = {role: QoS(_P.DATA, _C.DROP) for role in Role}


# Zenoh config keys each profile sets on every session (client and router), over a secured fleet's file too.
SESSION_CONFIG: dict[str, dict[str, object]] = {
    "tuned": {"transport/shared_memory/enabled": False},
    "legacy": {},
}


def profile() -> str:
    """The bus profile of this process: `JF_BUS_PROFILE`, `tuned` by default.

    Raises ValueError (one line naming the variable) for an unknown profile."""
    name = os.environ.get(PROFILE_ENV, "").strip().lower() or DEFAULT_PROFILE
    if name not in PROFILES:
        raise ValueError(f"{PROFILE_ENV}={name!r}: the bus profile is one of {', '.join(PROFILES)}")
    return name


def table(name: str | None = None) -> dict[Role, QoS]:
    """The role -> QoS table of profile `name` (default: this process's profile)."""
    return LEGACY if (name or profile()) == "legacy" else TUNED


def qos(role: Role, name: str | None = None) -> QoS:
    """The QoS of `role` in profile `name` (default: this process's profile)."""
    return table(name)[role]


def apply_session_config(c: zenoh.Config, name: str | None = None) -> zenoh.Config:
    """`c` with profile `name`'s session settings (`SESSION_CONFIG`; default: this process's profile)."""
    for key, value in SESSION_CONFIG[name or profile()].items():
        c.insert_json5(key, json.dumps(value))
    return c


def declare_publisher(session: zenoh.Session, key: str, role: Role) -> zenoh.Publisher:
    """A publisher on `key` with its role's priority, congestion control and express flag."""
    q = qos(role)
    return session.declare_publisher(key, priority=q.priority, congestion_control=q.congestion, express=q.express)


@contextmanager
def runtime_env() -> Iterator[None]:
    """Around opening a session: the tuned profile's Zenoh runtime threads, unless the user set
    `ZENOH_RUNTIME`. Zenoh reads the variable once, when its runtime starts in the first `zenoh.open`; it
    is removed again afterwards, so that processes this one starts (a bench, a launcher) choose their own."""
    if profile() != "tuned" or "ZENOH_RUNTIME" in os.environ:
        yield
        return
    os.environ["ZENOH_RUNTIME"] = RUNTIME
    try:
        yield
    finally:
        os.environ.pop("ZENOH_RUNTIME", None)
