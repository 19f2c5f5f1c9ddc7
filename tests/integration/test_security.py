"""A secured fleet on loopback: credentials and access control stop every forbidden message (raw Zenoh
sessions with another user's real credentials) while the fleet keeps delivering on time."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from deploy.launcher import commands, load_config, write_secrets, write_spec
from deploy.process import Child, free_port, python_module
from tests.integration.fleet_probe import check, probe

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]

CONFIG = """
router = "{router}"
ns = "{ns}"
world_speed = 10
[coordinator]
args = ["--ledger", ":memory:"]
[classes.std]
speed = 1.0
accel = 1.0
radius = 0.3
[[robots]]
id = "r1"
class = "std"
pose = [1.2, 3.0]
[[robots]]
id = "r2"
class = "std"
pose = [1.2, 6.0]
"""


def fleet_config(tmp_path: Path, router: str, tls: bool = False):
    p = tmp_path / "fleet.toml"
    p.write_text(CONFIG.format(router=router, ns=f"s{uuid.uuid4().hex[:8]}"))
    cfg = load_config(p)
    cfg.run_dir = tmp_path / "run"
    cfg.secure, cfg.tls = True, tls
    return cfg


def start_fleet(cfg, prefix=lambda name: [], edit=lambda cmds: cmds) -> list[Child]:
    """Every process of `cfg` (secrets and spec written), each argv behind `prefix(name)`; waits for each
    readiness line. The caller stops the returned children (also when this raises: it appends as it goes).
    `edit` may change the launcher's commands (routers first, then world and coordinator, then agents)."""
    write_spec(cfg)
    write_secrets(cfg, lambda line: None)
    children: list[Child] = []
    start_fleet.children = children  # type: ignore[attr-defined]
    cmds = edit(commands(cfg))
    services = sum(1 for name, _ in cmds if not name.startswith("agent-"))
    for name, args in cmds[:services]:
        c = Child(name, [*prefix(name), *args])
        children.append(c)
        c.wait_ready(60.0)
    agents = [Child(name, [*prefix(name), *args]) for name, args in cmds[services:]]
    children += agents
    for c in agents:
        c.wait_ready(90.0)
    return children


def stop_all(children) -> None:
    for c in reversed(children):
        c.stop(grace=5.0)


def _output(children) -> str:
    return "\n".join(f"--- {c.name} rc {c.proc.returncode}\n" + "\n".join(c.lines[-10:]) for c in children)


def test_forbidden_messages_never_reach_their_target_and_the_fleet_keeps_delivering(tmp_path):
    cfg = fleet_config(tmp_path, f"tcp/127.0.0.1:{free_port()}")
    start_fleet.children = []  # type: ignore[attr-defined]
    try:
        children = start_fleet(cfg)
        res = probe(cfg.endpoint, cfg.ns, cfg.secrets)
        print(json.dumps(res, indent=1))
        assert check(res) == [], (res, _output(children))
    finally:
        stop_all(start_fleet.children)  # type: ignore[attr-defined]


def test_two_sites_routers_linked_over_mutual_tls_carry_the_fleet_and_still_refuse_every_forbidden_message(tmp_path):
    """Site A: its router and the coordinator; site B: a second router linked to A's (`--connect`, the same
    router.json5), the world and the agents. The probe attacks and submits through B: B's rules stop what its
    clients may not send, and the fleet delivers across the link."""
    cfg = fleet_config(tmp_path, f"tcp/127.0.0.1:{free_port()}", tls=True)
    site_b = f"tls/127.0.0.1:{free_port()}"

    def two_sites(cmds):
        router_b = ("router-b", python_module("deploy.router", "--listen", site_b, "--ns", cfg.ns, "--config",
                                              str(cfg.secrets / "router.json5"), "--connect", cfg.endpoint))
        on_b = [(name, [site_b if a == cfg.endpoint and name != "coordinator" else a for a in args])
                for name, args in cmds[1:]]
        return [cmds[0], router_b, *on_b]
    start_fleet.children = []  # type: ignore[attr-defined]
    try:
        children = start_fleet(cfg, edit=two_sites)
        connects = {c.name: c.args[c.args.index("--connect") + 1] for c in children if "--connect" in c.args}
        assert connects.pop("coordinator") == cfg.endpoint and set(connects.values()) == {cfg.endpoint, site_b}
        assert [n for n, ep in connects.items() if ep == cfg.endpoint] == ["router-b"]
        res = probe(site_b, cfg.ns, cfg.secrets)
        print(json.dumps(res, indent=1))
        assert check(res) == [], (res, _output(children))
    finally:
        stop_all(start_fleet.children)  # type: ignore[attr-defined]


def test_clients_without_or_with_wrong_credentials_say_so_in_one_line(tmp_path):
    cfg = fleet_config(tmp_path, f"tcp/127.0.0.1:{free_port()}")
    write_secrets(cfg, lambda line: None)
    router = Child("router", commands(cfg)[0][1])
    try:
        router.wait_ready(30.0)
        base = [sys.executable, "-m", "deploy.cli", "status", "--connect", cfg.endpoint, "--ns", cfg.ns,
                "--timeout", "2"]
        p = subprocess.run(base, capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert p.returncode != 0 and "refuses clients without --auth" in p.stderr, p.stderr
        assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
        wrong = tmp_path / "wrong.json5"
        wrong.write_text((cfg.secrets / "viewer.json5").read_text().replace('"password": "', '"password": "x'))
        p = subprocess.run([*base, "--auth", str(wrong)], capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert p.returncode != 0 and "refused the credentials" in p.stderr, p.stderr
        assert "Traceback" not in p.stderr
        p = subprocess.run([*base, "--auth", str(tmp_path / "none.json5")], capture_output=True, text=True,
                           cwd=ROOT, timeout=60)
        assert p.returncode != 0 and "no such file" in p.stderr and "Traceback" not in p.stderr, p.stderr
        world = subprocess.run([sys.executable, "-m", "sim2d.server", "--connect", cfg.endpoint, "--ns", cfg.ns],
                               capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert world.returncode == 1 and "refuses clients without --auth" in world.stderr, world.stderr
        assert "Traceback" not in world.stderr
    finally:
        router.stop()
