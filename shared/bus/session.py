"""Zenoh session configuration for every jitfleet process (facts checked in the team's Zenoh notes).

Every process but the router is a client of one router on a configured endpoint, with multicast
scouting off (a fleet must never depend on multicast). Agents announce a short lease so that a frozen
agent is noticed in about a second (the lease is announced by the monitored node: setting it on the
router alone changes nothing).

A secured fleet (deploy/secrets.py makes the files) gives each client an auth file, `DIR/<user>.json5`: a
Zenoh client configuration fragment with the user's password (and, with TLS, its certificate). `BusConfig.auth`
names it; it is loaded with `zenoh.Config.from_file` and the connect endpoint, scouting, timeout and lease
are inserted on top. File paths inside a fragment (certificates, the router's dictionary) may be relative to
the fragment's own directory, so a secrets directory can be copied to another host as it is.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared.bus.errors import BusError
from shared.bus.qos import apply_session_config, runtime_env
from shared.keys import DEFAULT_NS

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
AUTH_ENV = "JITFLEET_AUTH"  # the auth file when no --auth is given

# config keys whose values are file paths (resolved against the fragment's directory when relative)
PATH_KEYS = ("transport/auth/usrpwd/dictionary_file", "transport/link/tls/root_ca_certificate",
             "transport/link/tls/listen_private_key", "transport/link/tls/listen_certificate",
             "transport/link/tls/connect_private_key", "transport/link/tls/connect_certificate")


@dataclass(frozen=True, slots=True)
class BusConfig:
    """Where a process finds the fleet's bus.

    Attributes:
        connect: the router's endpoint, e.g. ``tcp/127.0.0.1:7447``.
        ns: the fleet's namespace; every key lives under ``jitfleet/<ns>/``.
        lease_ms: the Zenoh lease this process announces (None: Zenoh's default, 10 s).
        connect_timeout_ms: how long opening the session waits for the router.
        auth: the client auth file (`DIR/<user>.json5`) of a secured fleet; None: no credentials.
    """

    connect: str = DEFAULT_ENDPOINT
    ns: str = DEFAULT_NS
    lease_ms: int | None = None
    connect_timeout_ms: int = 10000
    auth: str | None = None


def auth_from_env(auth: str | None = None) -> str | None:
    """`auth` if given, else the JITFLEET_AUTH environment variable (empty: none)."""
    return auth or os.environ.get(AUTH_ENV) or None


def load_fragment(path: str | Path) -> zenoh.Config:
    """A Zenoh config file loaded as it is, with relative file paths made relative to its directory.

    Raises BusError with one plain line when the file is missing or not a valid Zenoh config."""
    p = Path(path)
    if not p.is_file():
        raise BusError(f"auth file {p}: no such file")
    try:
        c = zenoh.Config.from_file(str(p))
    except Exception as e:  # zenoh raises ZError for bad JSON5 or an unknown key
        raise BusError(f"auth file {p}: not a Zenoh config: {str(e).splitlines()[0]}") from None
    for key in PATH_KEYS:
        v = _get(c, key)
        if isinstance(v, str) and v and not Path(v).is_absolute():
            c.insert_json5(key, json.dumps(str((p.parent / v).resolve())))
    return c


def client_config(endpoint: str = DEFAULT_ENDPOINT, lease_ms: int | None = None,
                  connect_timeout_ms: int = 10000, auth: str | None = None) -> zenoh.Config:
    """A client session's config: connect to `endpoint`, no scouting, an optional lease (ms), the
    credentials of the auth file `auth` (a client fragment, see `load_fragment`) when given, and the bus
    profile's session settings (shared/bus/qos.py: shared memory off in `tuned`)."""
    c = load_fragment(auth) if auth else zenoh.Config()
    c.insert_json5("mode", json.dumps("client"))
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    return apply_session_config(c)


def router_config(endpoint: str | None = DEFAULT_ENDPOINT, config: str | None = None,
                  connect: list[str] | None = None, lease_ms: int | None = None) -> zenoh.Config:
    """A router session's config: listen on `endpoint` (always give one: the default binds every address).

    `config` is a router config file (a secured fleet's `DIR/router.json5`: credentials dictionary, access
    control, TLS); `endpoint` None keeps the file's listen endpoints. `connect`: other routers to link to
    (one router per site, linked; Zenoh retries a lost link by itself). `lease_ms`: the lease this router
    announces on its links (None: Zenoh's 10 s), i.e. how soon the other site notices a cut. The bus
    profile's session settings apply on top (shared/bus/qos.py)."""
    c = load_fragment(config) if config else zenoh.Config()
    c.insert_json5("mode", json.dumps("router"))
    if endpoint is not None or not config:
        c.insert_json5("listen/endpoints", json.dumps([endpoint or DEFAULT_ENDPOINT]))
    if connect:
        if config and _get(c, "access_control/enabled"):
            _check_link(config, c, connect)
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    c.insert_json5("scouting/multicast/enabled", "false")
    return apply_session_config(c)


def _get(c: zenoh.Config, key: str) -> object:
    """The value at `key` of a Zenoh config, or None when the key is absent."""
    try:
        return json.loads(c.get_json(key))  # get_json gives the value as JSON text
    except Exception:  # the key is absent in this config
        return None


def _check_link(config: str, c: zenoh.Config, connect: list[str]) -> None:
    """A secured router links to another only as the fleet's secrets allow (shared/access.py, acl_config):
    over mutual TLS, with the routers' own login. Raises BusError saying what to do otherwise."""
    if not _get(c, "transport/link/tls/connect_certificate"):
        why = ("its secrets have no TLS: a router proves who it is to another only by its certificate; make "
               "them with `jitfleet secrets --tls` (every site's router runs the same router.json5)")
        if _get(c, "transport/link/tls/listen_certificate"):
            why = "its secrets were made before routers could link: make them again with `jitfleet secrets --tls`"
        raise BusError(f"router config {config}: a secured router cannot --connect to another: {why}")
    plain = [e for e in connect if not e.startswith(("tls/", "quic/"))]
    if plain:
        raise BusError(f"router config {config} is TLS: --connect to tls/HOST:PORT, not {', '.join(plain)}")
    if not _get(c, "transport/auth/usrpwd/user"):
        raise BusError(f"router config {config}: no login of its own for the other router (transport/auth/usrpwd "
                       "user and password): make the secrets again with `jitfleet secrets --tls`")


def open_session(bus: BusConfig) -> zenoh.Session:
    """Open a client session on `bus`; raises BusError with one plain line when the router is not there."""
    cfg = client_config(bus.connect, bus.lease_ms, bus.connect_timeout_ms, bus.auth)
    try:
        with runtime_env():
            return zenoh.open(cfg)
    except Exception as e:  # zenoh raises ZError for an absent router, a bad endpoint or refused credentials
        reason = str(e).split(" at /")[0].strip()
        hint = (f"the router is down, unreachable, or refused the credentials of {bus.auth}" if bus.auth else
                "the router is down or unreachable, or it is secured and refuses clients without --auth FILE")
        raise BusError(f"cannot connect to {bus.connect}: {reason} ({hint})") from None


def open_client(endpoint: str = DEFAULT_ENDPOINT, lease_ms: int | None = None,
                auth: str | None = None) -> zenoh.Session:
    """A client session on `endpoint` (tests and tools that need nothing else); raises BusError."""
    return open_session(BusConfig(endpoint, lease_ms=lease_ms, auth=auth))
