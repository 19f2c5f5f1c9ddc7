"""Fixtures that start a real fleet on loopback (a free port and a fresh namespace per test) and always
tear every process down, in reverse order, even when the test fails.

    def test_x(fleet):
        fleet.start_router(); fleet.start_world(speed="10"); fleet.start_coordinator()
        fleet.start_agent("r1", pose=(1.2, 3.0))
        reply = fleet.submit(SubmitTask(...))
        fleet.wait_for(lambda: ..., timeout=30, what="...")
"""

from __future__ import annotations

import queue
import threading
import time
import uuid

import pytest

from deploy.process import Child, free_port, python_module


class FleetHarness:
    def __init__(self) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.ns = f"t{uuid.uuid4().hex[:8]}"
        self.children: list[Child] = []
        self.by_name: dict[str, Child] = {}
        self.session = None
        self._decl = []
        self.reports: list = []  # every AgentReport seen, in arrival order
        self.events: list = []  # every FleetEvent seen
        self.alive_changes: queue.Queue[tuple[str, str, float]] = queue.Queue()
        self._lock = threading.Lock()

    # --- processes ---------------------------------------------------------------------------
    def start(self, name: str, args: list[str], ready_timeout: float = 30.0) -> Child:
        c = Child(name, args)
        self.children.append(c)
        self.by_name[name] = c
        c.wait_ready(ready_timeout)
        return c

    def start_router(self) -> Child:
        c = self.start("router", python_module("deploy.router", "--listen", self.endpoint))
        self._open_session()
        return c

    def start_world(self, speed: str = "10", *extra: str) -> Child:
        return self.start("world", python_module("sim2d.server", "--connect", self.endpoint, "--ns", self.ns,
                                                 "--speed", speed, *extra))

    def start_coordinator(self, *extra: str) -> Child:
        return self.start("coordinator", python_module("coordinator.service", "--connect", self.endpoint,
                                                       "--ns", self.ns, "--ledger", ":memory:", *extra))

    def start_agent(self, rid: str, pose=None, *extra: str, name: str | None = None, **opts) -> Child:
        args = ["--id", rid, "--connect", self.endpoint, "--ns", self.ns]
        if pose is not None:
            args += ["--pose", f"{pose[0]},{pose[1]}"]
        for k, v in opts.items():
            args += [f"--{k.replace('_', '-')}", str(v)]
        return self.start(name or f"agent-{rid}", python_module("robot_agent.agent", *args, *extra))

    def teardown(self) -> dict[str, int | None]:
        codes = {}
        try:
            if self.session is not None:
                self._decl.clear()
                self.session.close()
        finally:
            for c in reversed(self.children):
                codes[c.name] = c.stop(grace=5.0)
        return codes

    def output(self, tail: int = 15) -> str:
        return "\n".join(f"--- {c.name} (pid {c.pid}, rc {c.proc.returncode}) ---\n" + "\n".join(c.lines[-tail:])
                         for c in self.children)

    # --- the test's own client session --------------------------------------------------------
    def _open_session(self) -> None:
        from shared.bus.session import open_client
        from shared.keys import Keys
        from shared.msgs_fleet import AgentReport, FleetEvent
        from shared.wire import WireError, decode

        self.keys = Keys(self.ns)
        self.session = open_client(self.endpoint)

        def on_report(s):
            try:
                m = decode(s.payload.to_bytes(), AgentReport)
            except WireError:
                return
            with self._lock:
                self.reports.append((time.monotonic(), m))

        def on_event(s):
            try:
                m = decode(s.payload.to_bytes(), FleetEvent)
            except WireError:
                return
            with self._lock:
                self.events.append((time.monotonic(), m))

        def on_alive(s):
            self.alive_changes.put((str(s.key_expr).rsplit("/", 1)[-1], str(s.kind), time.monotonic()))

        self._decl += [
            self.session.declare_subscriber(self.keys.agent_report_all, on_report),
            self.session.declare_subscriber(self.keys.events, on_event),
            self.session.liveliness().declare_subscriber(self.keys.alive_all, on_alive, history=True),
        ]

    def query(self, key: str, payload: bytes, timeout: float = 5.0):
        """The first ok reply's bytes, or None."""
        for r in self.session.get(key, payload=payload, timeout=timeout):
            if r.ok is not None:
                return r.ok.payload.to_bytes()
        return None

    def submit(self, task, timeout: float = 10.0):
        from shared.msgs_fleet import SubmitReply
        from shared.wire import decode, encode

        raw = self.query(self.keys.tasks, encode(task), timeout)
        assert raw is not None, f"no reply from the coordinator's submit queryable\n{self.output()}"
        return decode(raw, SubmitReply)

    def status(self, timeout: float = 5.0):
        from shared.msgs_fleet import StatusQuery, StatusReply
        from shared.wire import decode, encode

        raw = self.query(self.keys.status, encode(StatusQuery()), timeout)
        return None if raw is None else decode(raw, StatusReply)

    def world_status(self):
        from shared.msgs_world import StatusRequest, WorldStatus
        from shared.wire import decode, encode

        raw = self.query(self.keys.world_status, encode(StatusRequest()))
        assert raw is not None, "no world status"
        return decode(raw, WorldStatus)

    def reports_of(self, kind: str | None = None, robot: str | None = None, task: str | None = None) -> list:
        with self._lock:
            items = [m for _, m in self.reports]
        return [m for m in items if (kind is None or m.kind == kind) and (robot is None or m.robot == robot)
                and (task is None or m.task == task)]

    def wait_for(self, cond, timeout: float, what: str, poll: float = 0.1):
        """Poll `cond()` until it returns a truthy value; fail with `what` and the processes' output."""
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            try:
                last = cond()
            except Exception as e:  # a status not yet there, a key missing: try again
                last = e
                time.sleep(poll)
                continue
            if last and not isinstance(last, Exception):
                return last
            time.sleep(poll)
        pytest.fail(f"timed out after {timeout:g} s waiting for {what}; last: {last!r}\n{self.output()}")


@pytest.fixture
def fleet():
    h = FleetHarness()
    try:
        yield h
    finally:
        h.teardown()
        still = [c.name for c in h.children if c.alive()]
        assert not still, f"still running after teardown: {still}"
