"""The life of one jitfleet process on the bus: stop flag, readiness line, session, typed subscriptions.

    def run(cfg):
        return run_node("agent", cfg.bus, lambda node: serve(cfg, node))

`run_node` installs the SIGTERM/SIGINT handler, opens the session (one plain line on stderr and exit
status 1 when the router is not there), calls the body with a `Node`, and always closes the session:
a Zenoh session left open with callback subscribers hangs the interpreter at exit. The body declares
what it needs, calls `node.ready(...)` once it can do its job (the one line launchers and tests wait
for) and runs its loop until `node.stop` is set.

Zenoh callbacks run on Zenoh's own threads and must neither block nor call Zenoh: `subscribe` gives a
callback that only decodes the payload into one of the expected message types and hands the result, or
a `Bad` naming the key and the reason, to a put function (a queue's `put`), where the process's own loop
picks it up.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType
from typing import Any

import zenoh

from shared.bus.errors import BusError
from shared.bus.session import BusConfig, open_session
from shared.errors import WireError
from shared.wire import decode

READY = "READY"


class StopFlag:
    """Set by SIGTERM or SIGINT (when made on the main thread) or by `set()`; loops poll or wait on it."""

    def __init__(self, install: bool = True) -> None:
        self._ev = threading.Event()
        if install and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._handler)
            signal.signal(signal.SIGINT, self._handler)

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self._ev.set()

    def set(self) -> None:
        """Ask every loop watching this flag to stop."""
        self._ev.set()

    def is_set(self) -> bool:
        """True once a stop was asked for."""
        return self._ev.is_set()

    def wait(self, timeout: float) -> bool:
        """Wait up to `timeout` wall seconds for a stop; True if one was asked for."""
        return self._ev.wait(timeout)


def ready(name: str, **info: object) -> None:
    """Print `READY <name> key=value ...` on stdout, flushed: the line launchers and tests wait for."""
    extra = " ".join(f"{k}={v}" for k, v in info.items())
    print(f"{READY} {name} {extra}".rstrip(), flush=True)


@dataclass(frozen=True, slots=True)
class Bad:
    """A payload that could not be decoded: the key it came on and why."""

    key: str
    reason: str


def decoder(put: Callable[[Any], None], *types: type,
            wrap: Callable[[str, Any], Any] | None = None) -> Callable[[zenoh.Sample], None]:
    """A Zenoh callback that decodes each sample into one of `types` and `put`s it, or puts a `Bad`.

    `wrap(key, msg)` may turn the decoded message into the item to put (e.g. a tagged tuple); by
    default the message itself is put. A ValueError from `wrap` (e.g. a key naming no robot) is a `Bad`
    too: the callback never raises."""

    def cb(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            msg: Any = decode(sample.payload.to_bytes(), *types)
            item = msg if wrap is None else wrap(key, msg)
        except (WireError, ValueError) as e:
            put(Bad(key, str(e)))
            return
        except Exception as e:  # never let a callback die silently
            put(Bad(key, f"{type(e).__name__}: {e}"))
            return
        put(item)

    return cb


class Node:
    """One process's open session, its stop flag and everything it declared (kept alive until close).

    Attributes:
        name: the process's name in its readiness line (router, sim2d, coordinator, agent, ...).
        session: the open Zenoh session.
        stop: the stop flag SIGTERM and SIGINT set.
        bus: the bus config the session was opened with.
    """

    def __init__(self, name: str, session: zenoh.Session, stop: StopFlag, bus: BusConfig) -> None:
        self.name = name
        self.session = session
        self.stop = stop
        self.bus = bus
        self.declared: list[Any] = []

    def keep(self, *entities: Any) -> None:
        """Hold declared publishers, subscribers, queryables and tokens for the life of the node
        (a token or a channel subscriber that is garbage-collected is undeclared)."""
        self.declared.extend(entities)

    def subscribe(self, key: str, put: Callable[[Any], None], *types: type,
                  wrap: Callable[[str, Any], Any] | None = None) -> zenoh.Subscriber[None]:
        """Declare a subscriber on `key` whose callback decodes into `types` and puts (see `decoder`)."""
        sub = self.session.declare_subscriber(key, decoder(put, *types, wrap=wrap))
        self.keep(sub)
        return sub

    def ready(self, **info: object) -> None:
        """Print this process's readiness line (see `ready`)."""
        ready(self.name, **info)

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        for d in reversed(self.declared):
            try:
                d.undeclare()
            except Exception:  # already undeclared, or the session is gone
                pass
        self.declared.clear()
        self.session.close()  # type: ignore[no-untyped-call]  # zenoh's stub leaves close() unannotated


def run_node(name: str, bus: BusConfig, body: Callable[[Node], int], *, stop: StopFlag | None = None,
             prog: str | None = None) -> int:
    """Open the session, run `body(node)` and always close the session; the body's value is returned.

    A router that cannot be reached is one line on stderr (`<prog>: cannot connect to ...`) and exit
    status 1, never a traceback or a hang."""
    stop = stop or StopFlag()
    try:
        session = open_session(bus)
    except BusError as e:
        print(f"{prog or 'jitfleet ' + name}: {e}", file=sys.stderr)
        return 1
    node = Node(name, session, stop, bus)
    try:
        return body(node)
    finally:
        node.close()
