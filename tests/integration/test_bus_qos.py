"""The QoS table reaches the wire, and the tuned profile runs fewer Zenoh threads (real router on loopback)."""

from __future__ import annotations

import queue
import sys

import pytest
import zenoh

from deploy.process import Child, free_port, python_module
from shared.bus import qos
from shared.bus.qos import Role, declare_publisher
from shared.bus.session import client_config

pytestmark = pytest.mark.integration


@pytest.fixture
def router():
    ep = f"tcp/127.0.0.1:{free_port()}"
    c = Child("router", python_module("deploy.router", "--listen", ep))
    try:
        c.wait_ready(30)
        yield ep
    finally:
        c.stop(grace=5.0)


@pytest.mark.parametrize("profile", ["tuned", "legacy"])
def test_each_role_is_published_with_its_profiles_qos(router, monkeypatch, profile):
    monkeypatch.setenv(qos.PROFILE_ENV, profile)
    got: queue.Queue = queue.Queue()
    with zenoh.open(client_config(router)) as pub_s, zenoh.open(client_config(router)) as sub_s:
        sub = sub_s.declare_subscriber("qos/test/**", lambda s: got.put(
            (str(s.key_expr), int(s.priority), str(s.congestion_control), bool(s.express))))
        try:
            pubs = {role: declare_publisher(pub_s, f"qos/test/{role.value}", role) for role in Role}
            seen: dict[str, tuple] = {}
            for _ in range(100):  # until the subscription has reached the router: a deadline, not a sleep
                for p in pubs.values():
                    p.put(b"x")
                try:
                    while len(seen) < len(Role):
                        key, *rest = got.get(timeout=0.1)
                        seen[key.rsplit("/", 1)[1]] = tuple(rest)
                except queue.Empty:
                    continue
                break
        finally:
            sub.undeclare()
    assert len(seen) == len(Role), seen
    for role in Role:
        want = qos.table(profile)[role]
        assert seen[role.value] == (int(want.priority), str(want.congestion), want.express), role


def _threads(pid: int) -> int:
    import os
    return len(os.listdir(f"/proc/{pid}/task"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts threads in /proc")
def test_tuned_client_runs_fewer_zenoh_threads(router):
    code = ("import sys, time; from shared.bus.session import open_client; s = open_client(sys.argv[1]); "
            "print('READY client', flush=True); time.sleep(120)")
    counts = {}
    for profile in ("legacy", "tuned"):
        c = Child(f"client-{profile}", [sys.executable, "-c", code, router],
                  env={qos.PROFILE_ENV: profile})
        try:
            c.wait_ready(30)
            counts[profile] = _threads(c.pid)
        finally:
            c.stop(grace=5.0)
    assert counts["tuned"] < counts["legacy"], counts
