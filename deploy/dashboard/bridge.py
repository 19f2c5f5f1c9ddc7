"""The dashboard's side of the bus: one Zenoh client session, kept by a background thread.

The thread opens the session (retrying while the router is away), subscribes to the fleet's events, the
world's poses and map changes (callbacks only decode and hand over), polls the coordinator's status every
`poll` seconds and publishes a snapshot to every connected page. It says what cannot be reached: the router
(`router` False: no session, or the session has no router) and the coordinator (`coordinator` False: no
status answer within the timeout), and recovers by itself when they come back.

Requests (`ask`) run on the web server's worker threads: a blocking `get` with a timeout, never longer.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from shared.bus.errors import BusError
from shared.bus.session import BusConfig, open_session
from shared.keys import Keys
from shared.msgs_fleet import FleetEvent, StatusQuery, StatusReply
from shared.msgs_world import MapChange, WorldPoses
from shared.wire import ErrorReply, WireError, decode, encode, plain

log = logging.getLogger("jitfleet.dashboard")


class Unavailable(RuntimeError):
    """Nobody answered: the router or the coordinator cannot be reached (HTTP 503)."""


class Bridge:
    def __init__(self, bus: BusConfig, timeout: float = 3.0, poll: float = 0.25) -> None:
        self.bus = bus
        self.keys = Keys(bus.ns)
        self.timeout = timeout
        self.poll = poll
        self.session: zenoh.Session | None = None
        self._decl: list[Any] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.router = False
        self.coordinator = False
        self.problem = "connecting to the router"
        self.status: dict[str, Any] | None = None
        self.status_wall: float | None = None  # wall time (time.time) of the last status answer
        self.poses: dict[str, Any] = {"t": None, "robots": []}
        self.map: dict[str, Any] = {"version": None, "closures": [], "ids": []}
        self.events: deque[dict[str, Any]] = deque(maxlen=300)
        self._seq = 0
        self._subs: set[tuple[asyncio.AbstractEventLoop, asyncio.Queue[str]]] = set()
        self.thread = threading.Thread(target=self._run, name="dashboard-bus", daemon=True)

    # --- page subscribers (asyncio side) -------------------------------------------------------------
    def subscribe(self) -> asyncio.Queue[str]:
        q: asyncio.Queue[str] = asyncio.Queue(maxsize=200)
        with self.lock:
            self._subs.add((asyncio.get_running_loop(), q))
        return q

    def unsubscribe(self, q: asyncio.Queue[str]) -> None:
        with self.lock:
            self._subs = {(lp, x) for lp, x in self._subs if x is not q}

    @property
    def listeners(self) -> int:
        return len(self._subs)

    def _fan_out(self, kind: str, data: dict[str, Any]) -> None:
        text = f"event: {kind}\ndata: {json.dumps(data, default=str)}\n\n"
        with self.lock:
            subs = list(self._subs)
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(_offer, q, text)
            except RuntimeError:  # the loop closed
                pass

    # --- zenoh callbacks: decode and hand over ----------------------------------------------------------
    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = decode(sample.payload.to_bytes(), FleetEvent)
        except WireError:
            return
        d = {"t": ev.t, "kind": ev.kind.value, "robot": ev.robot, "task": ev.task, "detail": ev.detail,
             "data": plain(ev.data), "wall": time.time()}
        with self.lock:
            self._seq += 1
            d["seq"] = self._seq
            self.events.append(d)
        self._fan_out("fleet", d)

    def _on_poses(self, sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), WorldPoses)
        except WireError:
            return
        self.poses = {"t": m.t, "robots": [{"id": r.id, "x": r.x, "y": r.y, "vx": r.vx, "vy": r.vy,
                                            "radius": r.radius, "failed": r.failed} for r in m.robots]}

    def _on_map(self, sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), MapChange)
        except WireError:
            return
        if self.map["version"] is None or m.version >= self.map["version"]:
            self.map = {"version": m.version, "closures": [list(c) for c in m.closures], "ids": list(m.ids)}

    # --- the thread ---------------------------------------------------------------------------------------
    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)

    def _open(self) -> bool:
        try:
            s = open_session(dataclasses.replace(self.bus, connect_timeout_ms=1000))  # keeps credentials
        except BusError as e:
            self.router, self.coordinator = False, False
            self.problem = f"the router cannot be reached on {self.bus.connect} ({str(e).split(' at ')[0]})"
            return False
        k = self.keys
        self._decl = [s.declare_subscriber(k.events, self._on_event),
                      s.declare_subscriber(k.world_poses, self._on_poses),
                      s.declare_subscriber(k.world_map, self._on_map)]
        self.session = s
        return True

    def _run(self) -> None:
        try:
            while not self.stop.is_set():
                if self.session is None and not self._open():
                    self._publish()
                    self.stop.wait(1.0)
                    continue
                t0 = time.monotonic()
                self._poll()
                self._publish()
                self.stop.wait(max(0.0, self.poll - (time.monotonic() - t0)))
        finally:
            s, self.session = self.session, None
            for d in self._decl:
                try:
                    d.undeclare()
                except Exception:
                    pass
            if s is not None:
                s.close()  # type: ignore[no-untyped-call]

    def _poll(self) -> None:
        s = self.session
        assert s is not None
        try:
            self.router = bool(list(s.info.routers_zid()))
        except Exception:
            self.router = False
        if not self.router:
            self.coordinator = False
            self.problem = f"the router on {self.bus.connect} cannot be reached (reconnecting)"
            return
        try:
            rep = self.ask(self.keys.status, StatusQuery(), StatusReply, timeout=min(1.0, self.timeout))
        except Unavailable as e:
            self.coordinator, self.problem = False, str(e)
            return
        if isinstance(rep, ErrorReply):
            self.coordinator, self.problem = False, f"the coordinator answered with an error: {rep.reason}"
            return
        self.status, self.status_wall = rep.to_dict(), time.time()
        self.coordinator, self.problem = True, ""

    def snapshot(self) -> dict[str, Any]:
        return {"wall": time.time(), "router": self.router, "coordinator": self.coordinator, "problem": self.problem,
                "status": self.status, "status_wall": self.status_wall, "poses": self.poses, "map": self.map}

    def _publish(self) -> None:
        if self._subs:
            self._fan_out("snapshot", self.snapshot())

    # --- requests (web worker threads) ------------------------------------------------------------------------
    def ask(self, key: str, msg: Any, *types: type, timeout: float | None = None) -> Any:
        """One query: the decoded reply (one of `types`, or ErrorReply); Unavailable if nobody answers in time."""
        s = self.session
        timeout = self.timeout if timeout is None else timeout
        if s is None or (not self.router and key != self.keys.status):
            raise Unavailable(self.problem or f"the router on {self.bus.connect} cannot be reached")
        who = "coordinator" if "/coordinator/" in key else "world"
        try:
            replies = s.get(key, payload=encode(msg), timeout=timeout)
            for r in replies:
                if r.ok is not None:
                    try:
                        return decode(r.ok.payload.to_bytes(), *types, ErrorReply)
                    except WireError as e:
                        return ErrorReply(f"unreadable reply: {e}")
                data = r.err.payload.to_bytes()
                try:
                    return decode(data, ErrorReply)
                except WireError:
                    break
        except Exception as e:  # the session went away under us
            raise Unavailable(f"the request to the {who} failed: {e}") from None
        raise Unavailable(f"no {who} answered on {self.bus.connect} within {timeout:g} s")


def _offer(q: asyncio.Queue[str], text: str) -> None:
    """Queue one message for a page; a page that does not keep up loses its oldest message, never blocks us."""
    if q.full():
        try:
            q.get_nowait()
        except asyncio.QueueEmpty:
            pass
    q.put_nowait(text)


Callback = Callable[[zenoh.Sample], None]
