"""The chaos run's link cuts: a two-site fleet in network namespaces (tests/integration/sites.py).

Site A: router A and the coordinator. Site B: router B (linked to router A, with a 1 s lease on that link so
that a cut is noticed as fast as a frozen agent), the world and every agent: a robot's body stays reachable to
its agent, as on a real site where the agents run on the robots. A cut (`Sites.cut("a", "b")`: blackhole
routes, packets dropped silently) separates every agent from the coordinator while each keeps its own link to
router B, so they see the coordinator's token vanish, keep executing their committed chains, and replay their
journals when the link comes back. The bench's own session joins the test bridge from the root namespace and
connects to router B (an operator on the robots' site: its submissions fail while the link is cut).
"""

from __future__ import annotations

import json

from deploy.process import Child, python_module
from tests.integration.conftest import FleetHarness

ROUTER_LEASE_MS = 1000


class SitesHarness(FleetHarness):
    """conftest.FleetHarness whose processes run behind their site's namespace prefix."""

    def __init__(self, sites, tmp) -> None:
        super().__init__()
        self.sites = sites
        self.tmp = tmp
        self.ep_a = sites.endpoint("a", 7447)
        self.endpoint = sites.endpoint("b", 7447)  # the world, the agents and the bench's session

    def start(self, name: str, args: list[str], ready_timeout: float = 60.0) -> Child:
        host = "a" if name in ("coordinator", "router-a") else "b"
        if name == "coordinator":
            i = args.index("--connect")
            args = [*args[:i + 1], self.ep_a, *args[i + 2:]]
        c = Child(name, [*self.sites.prefix(host), *args])
        self.children.append(c)
        self.by_name[name] = c
        c.wait_ready(ready_timeout)
        return c

    def start_router(self) -> Child:
        self.start("router-a", python_module("deploy.router", "--listen", self.ep_a))
        frag = self.tmp / "router-b.json5"
        frag.write_text(json.dumps({"connect": {"endpoints": [self.ep_a]},
                                    "transport": {"link": {"tx": {"lease": ROUTER_LEASE_MS}}}}))
        c = self.start("router-b", python_module("deploy.router", "--listen", self.endpoint, "--config", str(frag)))
        self._open_session()
        return c


class SiteCutter:
    """Cuts and restores the link between site A (coordinator) and site B (world, agents)."""

    def __init__(self, sites, robots: list[str]) -> None:
        self.sites = sites
        self.robots = robots
        self.cuts = 0

    def describe(self) -> str:
        return ("Link cuts: two sites in network namespaces (tests/integration/sites.py): router A + coordinator; "
                "router B (linked to A, 1 s lease) + world + every agent; a cut drops every packet between the "
                "sites (blackhole routes), so every agent loses the coordinator while keeping its body.")

    def harness(self, tmp) -> SitesHarness:
        return SitesHarness(self.sites, tmp)

    def cut(self, site: str) -> None:
        self.sites.cut("a", site)
        self.cuts += 1

    def restore(self, site: str) -> None:
        self.sites.restore("a", site)

    def close(self) -> None:
        self.sites.down()


def make_cutter(n_agents: int):
    """(SiteCutter, "") with the namespaces up, or (None, why not)."""
    from tests.integration.sites import Sites, SitesError, why_not

    why = why_not()
    if why:
        return None, why
    try:
        sites = Sites("ab", observer=True).up()
    except SitesError as e:
        return None, str(e)
    return SiteCutter(sites, [f"r{i + 1}" for i in range(n_agents)]), ""
