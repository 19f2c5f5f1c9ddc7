"""The example systemd units in deploy/systemd/ (issue 11, supervision): each command line is one the real
`jitfleet` CLI accepts, the files they name are the ones `jitfleet up` / `jitfleet secrets --spec` write, they
restart with back-off, and `systemd-analyze verify` accepts them where it is installed."""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.cli import COMMANDS
from deploy.launcher import commands, load_config
from deploy.secrets_cmd import main as secrets_main

ROOT = Path(__file__).resolve().parents[2]
UNITS = ROOT / "deploy" / "systemd"
NAMES = ("jitfleet-router.service", "jitfleet-coordinator.service", "jitfleet-agent@.service")
STATE = Path("/var/lib/jitfleet")  # the units' run directory
ROBOT = "r1"  # the agent template's instance in these tests
# Keys systemd < 254 does not know (it ignores them with a warning): the back-off's growth.
NEWER_KEYS = ("RestartSteps", "RestartMaxDelaySec")


def unit(name: str) -> configparser.ConfigParser:
    text = (UNITS / name).read_text().replace("\\\n", " ")  # continuation lines
    cp = configparser.ConfigParser(interpolation=None, strict=True, comment_prefixes=("#", ";"))
    cp.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    cp.read_string(text)
    return cp


def argv_of(name: str) -> list[str]:
    return [a.replace("%i", ROBOT) for a in shlex.split(unit(name)["Service"]["ExecStart"])]


def flags(argv: list[str]) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for i, a in enumerate(argv):
        if a.startswith("--"):
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            out[a] = nxt if nxt is not None and not nxt.startswith("--") else None
    return out


@pytest.mark.parametrize("name", NAMES)
def test_every_unit_restarts_with_back_off_and_never_gives_up(name):
    cp = unit(name)
    svc = cp["Service"]
    assert svc.get("Restart") in ("always", "on-failure"), name
    assert float(svc["RestartSec"]) > 0 and int(svc["RestartSteps"]) > 0 and svc["RestartMaxDelaySec"], name
    assert cp["Unit"].get("StartLimitIntervalSec") == "0", f"{name}: rate limit in [Unit] (systemd ignores it "\
                                                            "in [Service])"
    assert "StartLimitIntervalSec" not in svc and svc.get("KillSignal") == "SIGTERM", name
    assert cp["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.parametrize("name", NAMES)
def test_every_exec_start_is_a_jitfleet_command_line_the_cli_accepts(name):
    argv = argv_of(name)
    assert argv[0].endswith("/jitfleet") and argv[1] in COMMANDS, argv
    p = subprocess.run([sys.executable, "-m", "deploy.cli", argv[1], "--help"], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert p.returncode == 0, p.stderr
    unknown = [f for f in flags(argv) if f not in p.stdout.replace(",", " ").split()]
    assert not unknown, f"{name}: `jitfleet {argv[1]}` has no {unknown}"


def test_the_units_files_are_the_ones_the_launcher_and_jitfleet_secrets_write(tmp_path):
    """With its run directory at /var/lib/jitfleet, `jitfleet up` would start each process with the very
    --fleet, --auth, --journal and --config paths the units name, and in the same namespace."""
    cfg_path = tmp_path / "fleet.toml"
    cfg_path.write_text((ROOT / "deploy" / "configs" / "multihost.toml").read_text())
    cfg = load_config(cfg_path)
    cfg.ns, cfg.run_dir, cfg.secure = "site", STATE, True
    cmds = {n: flags(a) for n, a in commands(cfg)}
    router, coord, agent = (flags(argv_of(n)) for n in NAMES)
    assert router["--config"] == str(cfg.secrets / "router.json5") == cmds["router"]["--config"]
    want = cmds[f"agent-{cfg.robots[0].id}"]
    for key in ("--fleet", "--journal", "--auth"):
        assert agent[key] == (want[key] or "").replace(cfg.robots[0].id, ROBOT), (key, agent[key], want[key])
    assert agent["--fleet"] == str(STATE / "fleet.json")
    assert coord["--auth"] == cmds["coordinator"]["--auth"]
    assert router["--ns"] == coord["--ns"] == agent["--ns"] == cfg.ns
    # and `jitfleet secrets --spec` writes the agents' fleet.json and the users' auth files where they point
    out, spec = tmp_path / "secrets", tmp_path / "fleet.json"
    assert secrets_main([str(cfg_path), "--out", str(out), "--spec", str(spec)]) == 0
    assert spec.is_file() and (out / "router.json5").is_file() and (out / "coordinator.json5").is_file()
    assert all((out / f"{r.id}.json5").is_file() for r in cfg.robots)


def test_systemd_analyze_verify_accepts_the_units(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    jitfleet = Path(sys.executable).parent / "jitfleet"
    if not jitfleet.exists():
        pytest.skip(f"no jitfleet entry point beside {sys.executable} (pip install -e .)")
    for n in NAMES:  # the units as installed, with this checkout's jitfleet for /opt/jitfleet's
        (tmp_path / n).write_text((UNITS / n).read_text().replace("/opt/jitfleet/.venv/bin/jitfleet", str(jitfleet)))
    (tmp_path / f"jitfleet-agent@{ROBOT}.service").symlink_to(tmp_path / "jitfleet-agent@.service")
    files = [str(tmp_path / n) for n in ("jitfleet-router.service", "jitfleet-coordinator.service",
                                         f"jitfleet-agent@{ROBOT}.service")]
    p = subprocess.run([exe, "verify", "--man=no", *files], capture_output=True, text=True, timeout=120)
    version = int(subprocess.run([exe, "--version"], capture_output=True, text=True).stdout.split()[1])
    complaints = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()
                  and not (version < 254 and any(f"Unknown key '{k}'" in ln for k in NEWER_KEYS))]
    assert p.returncode == 0 and not complaints, (p.returncode, complaints)
