"""A fleet across three "hosts": network namespaces joined by veth pairs on a private test subnet.

The router and the coordinator in one namespace, the world in a second, the agents in a third, each with its
own address on 10.213.N.0/24 (N chosen per run); the processes reach each other only over that subnet. Over
TCP, and over mutual TLS in a variant; the access-control probes of tests/integration/fleet_probe.py run
from inside the agents' namespace and every task must be delivered on time. Needs root and `ip netns`;
skips with the reason otherwise. Select alone with `-m netns`. Teardown kills every process and deletes the
namespaces (their veths go with them) and the bridge namespace, also when a step fails (tests/integration/sites.py).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from deploy.process import Child
from tests.integration.fleet_probe import check
from tests.integration.sites import sites_for_test
from tests.integration.test_security import fleet_config, start_fleet, stop_all

pytestmark = [pytest.mark.integration, pytest.mark.netns]
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def hosts():
    with sites_for_test("abc") as h:
        yield h


HOST_OF = {"router": "a", "coordinator": "a", "world": "b"}  # every agent: c


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "tls"])
def test_fleet_across_three_hosts_delivers_every_task_and_refuses_every_forbidden_message(hosts, tmp_path, tls):
    cfg = fleet_config(tmp_path, f"tcp/{hosts.addr['a']}:7447", tls=tls)
    start_fleet.children = []  # type: ignore[attr-defined]
    try:
        children = start_fleet(cfg, lambda name: hosts.prefix(HOST_OF.get(name, "c")))
        probe = Child("probe", [*hosts.prefix("c"), sys.executable, "-m", "tests.integration.fleet_probe",
                                "--connect", cfg.endpoint, "--ns", cfg.ns, "--secrets", str(cfg.secrets)],
                      cwd=str(ROOT))
        children.append(probe)
        line = probe.wait_for(lambda ln: ln.startswith("{"), 300.0)
        res = json.loads(line)
        assert check(res) == [], (res, "\n".join(c.name + ": " + " | ".join(c.lines[-5:]) for c in children))
    finally:
        stop_all(start_fleet.children)  # type: ignore[attr-defined]
