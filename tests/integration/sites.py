"""Hosts as Linux network namespaces on one private test subnet, with links that can be cut and restored.

The reusable topology of the multi-host and link-cut tests (and of anything else that needs real separate
network stacks on one machine):

    sites = Sites("ab")               # host names, one letter or word each
    sites.up()                        # raises SitesError (one line) if the network cannot be built
    try:
        cmd = [*sites.prefix("a"), sys.executable, "-m", "deploy.router", "--listen", sites.endpoint("a", 7447)]
        ...                           # start processes behind prefix(host); reach them at addr[host]
        sites.cut("a", "b")           # packets between a and b vanish (no reset: only leases notice)
        sites.restore("a", "b")
        sites.isolate("b")            # `ip link set down` on b's veth: b is cut from every other host
        sites.rejoin("b")
    finally:
        sites.down()                  # deletes every namespace (their veths go with them); idempotent

Layout: one namespace per host (`jf<tag><host>`), each with a veth `...v` into a bridge `br0` that lives
in a namespace of its own (`jfbr<tag>`), addresses 10.213.N.i/24 (N random per instance, i = 1, 2, ... in
host order). With `observer=True` the test process's own (root) namespace joins the bridge too, at
10.213.N.254, so that the test can open a Zenoh session to a router inside a host without a helper process;
`cut` and `isolate` never touch the observer's link.

`cut(a, b)` installs blackhole routes to each other's address in both namespaces: every packet between the
two is dropped silently, as by a pulled cable between two sites, while each keeps its links to the others.
`isolate(h)` sets h's bridge-side veth down (the cut of issue 11's report): h loses every other host.

Needs root, Linux and `ip` (iproute2). `why_not()` says why namespaces cannot be made here (None: they
can); tests call it and skip with that reason. Processes started behind `prefix(host)` belong to the
caller, which stops them before `down()` (a process left in a deleted namespace keeps running unreachable).
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

NET = "10.213"  # a private /16 no real network here uses; each Sites takes one /24 of it
OBSERVER_HOST = 254


class SitesError(RuntimeError):
    """The test network could not be built or changed (the failing `ip` command and its error)."""


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


def _must(*args: str) -> None:
    r = _ip(*args)
    if r.returncode != 0:
        raise SitesError(f"ip {' '.join(args)}: {r.stderr.strip()}")


def why_not() -> str | None:
    """Why network namespaces cannot be made on this machine, or None when they can."""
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


class Sites:
    """Hosts as network namespaces bridged on 10.213.N.0/24; see the module docstring."""

    def __init__(self, hosts: Iterable[str] = "ab", observer: bool = False) -> None:
        self.hosts = list(hosts)
        if not self.hosts or len(set(self.hosts)) != len(self.hosts) or len(self.hosts) > 200:
            raise ValueError(f"hosts must be 1-200 distinct names, got {self.hosts}")
        tag = uuid.uuid4().hex[:5]
        self.net = random.randint(1, 250)
        self.bridge_ns = f"jfbr{tag}"
        self.ns = {h: f"jf{tag}{h}" for h in self.hosts}
        self.addr = {h: f"{NET}.{self.net}.{i}" for i, h in enumerate(self.hosts, start=1)}
        self.observer = observer
        self.observer_addr = f"{NET}.{self.net}.{OBSERVER_HOST}" if observer else None
        self._obs_veth = f"jfo{tag}"
        self.made: list[str] = []  # namespaces made, in order (down() deletes them all)
        self._cuts: set[frozenset[str]] = set()

    # --- building and tearing down ------------------------------------------------------------------
    def up(self) -> Sites:
        """Build the namespaces, veths and bridge; raises SitesError (and cleans up) if a step fails."""
        try:
            _must("netns", "add", self.bridge_ns)
            self.made.append(self.bridge_ns)
            br = ["netns", "exec", self.bridge_ns, "ip", "link"]
            _must(*br, "add", "br0", "type", "bridge")
            _must(*br, "set", "br0", "up")
            for h, ns in self.ns.items():
                _must("netns", "add", ns)
                self.made.append(ns)
                v, p = f"{ns}v", f"{ns}p"
                _must("link", "add", v, "netns", ns, "type", "veth", "peer", "name", p, "netns", self.bridge_ns)
                _must(*br, "set", p, "master", "br0")
                _must(*br, "set", p, "up")
                _must("netns", "exec", ns, "ip", "addr", "add", f"{self.addr[h]}/24", "dev", v)
                _must("netns", "exec", ns, "ip", "link", "set", v, "up")
                _must("netns", "exec", ns, "ip", "link", "set", "lo", "up")
            if self.observer:
                o, p = self._obs_veth, f"{self._obs_veth}p"
                _must("link", "add", o, "type", "veth", "peer", "name", p, "netns", self.bridge_ns)
                _must(*br, "set", p, "master", "br0")
                _must(*br, "set", p, "up")
                _must("addr", "add", f"{self.observer_addr}/24", "dev", o)
                _must("link", "set", o, "up")
        except SitesError:
            self.down()
            raise
        return self

    def down(self) -> None:
        """Delete every namespace made (their veths go with them) and the observer's veth. Idempotent."""
        if self.observer:
            _ip("link", "delete", self._obs_veth)  # absent already when the bridge namespace went first
        for ns in reversed(self.made):
            _ip("netns", "delete", ns)
        self.made.clear()
        self._cuts.clear()

    def left(self) -> list[str]:
        """Namespaces of this instance that still exist (empty after `down()`)."""
        listed = _ip("netns", "list").stdout
        return [ns for ns in [self.bridge_ns, *self.ns.values()] if ns in listed.split()]

    def __enter__(self) -> Sites:
        return self.up()

    def __exit__(self, *exc: object) -> None:
        self.down()

    # --- using them ---------------------------------------------------------------------------------
    def prefix(self, host: str) -> list[str]:
        """The argv prefix that runs a command inside `host`'s namespace."""
        return ["ip", "netns", "exec", self.ns[host]]

    def endpoint(self, host: str, port: int, proto: str = "tcp") -> str:
        """A Zenoh endpoint on `host`'s address, e.g. tcp/10.213.7.1:7447."""
        return f"{proto}/{self.addr[host]}:{port}"

    def cut(self, a: str, b: str) -> None:
        """Drop every packet between hosts `a` and `b` (both ways, silently); other links stay up."""
        self._routes("add", a, b)
        self._cuts.add(frozenset((a, b)))

    def restore(self, a: str, b: str) -> None:
        """Undo `cut(a, b)`."""
        if frozenset((a, b)) in self._cuts:
            self._routes("delete", a, b)
            self._cuts.discard(frozenset((a, b)))

    def isolate(self, host: str) -> None:
        """`ip link set down` on `host`'s veth at the bridge: it loses every other host (and the observer)."""
        _must("netns", "exec", self.bridge_ns, "ip", "link", "set", f"{self.ns[host]}p", "down")

    def rejoin(self, host: str) -> None:
        """Undo `isolate(host)`."""
        _must("netns", "exec", self.bridge_ns, "ip", "link", "set", f"{self.ns[host]}p", "up")

    def _routes(self, verb: str, a: str, b: str) -> None:
        for here, there in ((a, b), (b, a)):
            _must("netns", "exec", self.ns[here], "ip", "route", verb, "blackhole", f"{self.addr[there]}/32")


@contextmanager
def sites_for_test(names: str, **kw) -> Iterator[Sites]:
    """A test's network of sites: skipped (pytest) where it cannot be built, torn down after, and checked
    to leave nothing behind (namespaces, links, processes)."""
    import pytest

    why = why_not()
    if why:
        pytest.skip(why)
    s = Sites(names, **kw)
    try:
        s.up()
    except SitesError as e:
        pytest.skip(f"cannot build the test network: {e}")
    try:
        yield s
    finally:
        s.down()
        assert not s.left(), s.left()
