"""Zenoh session configuration for every jitfleet process (see ../shared/notes/zenoh.md).

Every process but the router is a client of one router on a configured endpoint, with multicast
scouting off. Agents announce a short lease so that a frozen agent is noticed in about a second.
"""

from __future__ import annotations

import json

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def client_config(endpoint: str = DEFAULT_ENDPOINT, lease_ms: int | None = None,
                  connect_timeout_ms: int = 10000) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("client"))
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    return c


def router_config(endpoint: str = DEFAULT_ENDPOINT) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("router"))
    c.insert_json5("listen/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def open_client(endpoint: str = DEFAULT_ENDPOINT, lease_ms: int | None = None) -> zenoh.Session:
    return zenoh.open(client_config(endpoint, lease_ms))
