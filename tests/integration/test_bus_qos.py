"""The QoS table reaches the wire, and the tuned profile runs fewer Zenoh threads and no shared memory (real
router on loopback)."""

from __future__ import annotations

import os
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


# Opens two clients of the router in a fresh process, sends one 8 kB message from one to the other, and prints
# how many shared-memory segments (/dev/shm/*.zenoh) the process maps before and after it.
_SHM_PROBE = """
import queue, sys, zenoh
from shared.bus.session import client_config
def segments():
    return sum(1 for line in open("/proc/self/maps") if "/dev/shm/" in line and ".zenoh" in line)
got = queue.Queue()
with zenoh.open(client_config(sys.argv[1])) as a, zenoh.open(client_config(sys.argv[1])) as b:
    sub = b.declare_subscriber("shm/probe", lambda s: got.put(len(s.payload)))
    before = segments()
    for _ in range(200):  # until the subscription has reached the router: a deadline, not a sleep
        a.put("shm/probe", bytes(8000))
        try:
            n = got.get(timeout=0.1)
            break
        except queue.Empty:
            continue
    else:
        sys.exit("no sample")
    print("READY", n, before, segments(), flush=True)
    sub.undeclare()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or not os.path.isdir("/dev/shm"),
                    reason="reads /proc/self/maps; Zenoh's shared memory lives in /dev/shm")
@pytest.mark.parametrize("profile", ["tuned", "legacy"])
def test_tuned_sends_large_messages_without_shared_memory(profile):
    # Zenoh 1.10's default moves every message of 3072 bytes or more into a 16 MB shared-memory pool made at
    # the first such message: the issue-14 stall when twenty agents' cost rows crossed that size together.
    env = {qos.PROFILE_ENV: profile}
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = Child("router", python_module("deploy.router", "--listen", ep), env=env)
    c = None
    try:
        r.wait_ready(30)
        c = Child(f"probe-{profile}", [sys.executable, "-c", _SHM_PROBE, ep], env=env)
        line = c.wait_ready(60)
        _, size, before, after = line.split()[-4:]
    finally:
        if c is not None:
            c.stop(grace=5.0)
        r.stop(grace=5.0)
    assert int(size) == 8000
    if profile == "tuned":
        assert int(after) == int(before) == 0, line
    else:  # Zenoh's default, kept by `legacy`: the test would see a tuned profile that lost the setting
        assert int(after) > int(before), line
