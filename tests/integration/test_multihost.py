"""A fleet across three "hosts": network namespaces joined by veth pairs on a private test subnet.

The router and the coordinator in one namespace, the world in a second, the agents in a third, each with its
own address on 10.213.N.0/24 (N chosen per run); the processes reach each other only over that subnet. Over
TCP, and over mutual TLS in a variant; the access-control probes of tests/integration/fleet_probe.py run
from inside the agents' namespace and every task must be delivered on time. Needs root and `ip netns`;
skips with the reason otherwise. Select alone with `-m netns`. Teardown kills every process and deletes the
namespaces (their veths go with them) and the bridge namespace, also when a step fails.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from deploy.process import Child
from tests.integration.fleet_probe import check
from tests.integration.test_security import fleet_config, start_fleet, stop_all

pytestmark = [pytest.mark.integration, pytest.mark.netns]
ROOT = Path(__file__).resolve().parents[2]


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


class Hosts:
    """Three namespaces (a, b, c) with addresses 10.213.N.1-3/24, bridged in a fourth namespace."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:5]
        self.net = random.randint(1, 250)
        self.br = f"jfbr{tag}"
        self.ns = {h: f"jf{tag}{h}" for h in "abc"}
        self.addr = {h: f"10.213.{self.net}.{i}" for i, h in enumerate("abc", start=1)}
        self.made: list[str] = []

    def up(self) -> None:
        steps = [("netns", "add", self.br)]
        self.made.append(self.br)
        run = [["netns", "exec", self.br, "ip", "link", "add", "br0", "type", "bridge"],
               ["netns", "exec", self.br, "ip", "link", "set", "br0", "up"]]
        for h, ns in self.ns.items():
            steps.append(("netns", "add", ns))
            self.made.append(ns)
            v, p = f"{ns}v", f"{ns}p"
            run += [["link", "add", v, "netns", ns, "type", "veth", "peer", "name", p, "netns", self.br],
                    ["netns", "exec", self.br, "ip", "link", "set", p, "master", "br0"],
                    ["netns", "exec", self.br, "ip", "link", "set", p, "up"],
                    ["netns", "exec", ns, "ip", "addr", "add", f"{self.addr[h]}/24", "dev", v],
                    ["netns", "exec", ns, "ip", "link", "set", v, "up"],
                    ["netns", "exec", ns, "ip", "link", "set", "lo", "up"]]
        for s in steps:
            r = _ip(*s)
            if r.returncode != 0:
                raise RuntimeError(f"ip {' '.join(s)}: {r.stderr.strip()}")
        for s in run:
            r = _ip(*s)
            if r.returncode != 0:
                raise RuntimeError(f"ip {' '.join(s)}: {r.stderr.strip()}")

    def prefix(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host]]

    def down(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its end of each veth, so the pair
            _ip("netns", "delete", ns)
        self.made.clear()


def _why_not() -> str | None:
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs as root)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"jfprobe{uuid.uuid4().hex[:5]}"
    r = _ip("netns", "add", probe)
    if r.returncode != 0:
        return f"cannot make a network namespace: {r.stderr.strip()}"
    _ip("netns", "delete", probe)
    return None


@pytest.fixture
def hosts():
    why = _why_not()
    if why:
        pytest.skip(why)
    h = Hosts()
    try:
        h.up()
    except RuntimeError as e:
        h.down()
        pytest.skip(f"cannot build the test network: {e}")
    try:
        yield h
    finally:
        h.down()
        left = _ip("netns", "list").stdout
        assert not any(ns in left for ns in h.made), left


HOST_OF = {"router": "a", "coordinator": "a", "world": "b"}  # every agent: c


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "tls"])
def test_fleet_across_three_hosts_delivers_every_task_and_refuses_every_forbidden_message(hosts, tmp_path, tls):
    cfg = fleet_config(tmp_path, f"tcp/{hosts.addr['a']}:7447", tls=tls)
    start_fleet.children = []  # type: ignore[attr-defined]
    try:
        children = start_fleet(cfg, lambda name: hosts.prefix(HOST_OF.get(name, "c")))
        probe = Child("probe", [*hosts.prefix("c"), sys.executable, "-m", "tests.integration.fleet_probe",
                                "--connect", cfg.endpoint, "--ns", cfg.ns, "--secrets", str(cfg.secrets)], cwd=str(ROOT))
        children.append(probe)
        line = probe.wait_for(lambda ln: ln.startswith("{"), 300.0)
        res = json.loads(line)
        assert check(res) == [], (res, "\n".join(c.name + ": " + " | ".join(c.lines[-5:]) for c in children))
    finally:
        stop_all(start_fleet.children)  # type: ignore[attr-defined]
