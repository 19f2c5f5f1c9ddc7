"""Start `jitfleet dashboard` against a test fleet (tests/integration/conftest.py) and talk to its HTTP API."""

from __future__ import annotations

import httpx

from deploy.process import free_port, python_module
from tests.integration.test_fleet import CHG, start_fleet  # noqa: F401  (re-exported for the tests)


def start_dashboard(fleet, *extra: str, timeout: float = 3.0):
    port = free_port()
    fleet.start("dashboard", python_module("deploy.dashboard.server", "--connect", fleet.endpoint, "--ns", fleet.ns,
                                           "--listen", f"127.0.0.1:{port}", "--timeout", str(timeout), *extra))
    return f"http://127.0.0.1:{port}"


def client(base: str, **kw) -> httpx.Client:
    return httpx.Client(base_url=base, timeout=20.0, **kw)
