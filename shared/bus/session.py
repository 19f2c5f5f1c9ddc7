"""Zenoh session configuration for every jitfleet process (facts checked in the team's Zenoh notes).

Every process but the router is a client of one router on a configured endpoint, with multicast
scouting off (a fleet must never depend on multicast). Agents announce a short lease so that a frozen
agent is noticed in about a second (the lease is announced by the monitored node: setting it on the
router alone changes nothing).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import zenoh

from shared.bus.errors import BusError
from shared.bus.qos import runtime_env
from shared.keys import DEFAULT_NS

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True, slots=True)
class BusConfig:
    """Where a process finds the fleet's bus.

    Attributes:
        connect: the router's endpoint, e.g. ``tcp/127.0.0.1:7447``.
        ns: the fleet's namespace; every key lives under ``jitfleet/<ns>/``.
        lease_ms: the Zenoh lease this process announces (None: Zenoh's default, 10 s).
        connect_timeout_ms: how long opening the session waits for the router.
    """

    connect: str = DEFAULT_ENDPOINT
    ns: str = DEFAULT_NS
    lease_ms: int | None = None
    connect_timeout_ms: int = 10000


def client_config(endpoint: str = DEFAULT_ENDPOINT, lease_ms: int | None = None,
                  connect_timeout_ms: int = 10000) -> zenoh.Config:
    """A client session's config: connect to `endpoint`, no scouting, an optional lease (ms)."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("client"))
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    return c


def router_config(endpoint: str = DEFAULT_ENDPOINT) -> zenoh.Config:
    """A router session's config: listen on `endpoint` (always give one: the default binds every address)."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("router"))
    c.insert_json5("listen/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def open_session(bus: BusConfig) -> zenoh.Session:
    """Open a client session on `bus`; raises BusError with one plain line when the router is not there."""
    try:
        with runtime_env():
            return zenoh.open(client_config(bus.connect, bus.lease_ms, bus.connect_timeout_ms))
    except Exception as e:  # zenoh raises ZError for an absent router or a bad endpoint
        raise BusError(f"cannot connect to {bus.connect}: {e}") from None


def open_client(endpoint: str = DEFAULT_ENDPOINT, lease_ms: int | None = None) -> zenoh.Session:
    """A client session on `endpoint` (tests and tools that need nothing else); raises BusError."""
    return open_session(BusConfig(endpoint, lease_ms=lease_ms))
