"""`jitfleet up CONFIG`: the whole fleet locally from one TOML file (issue 4).

Starts, with subprocess (deploy.process.Child), the router, the world, the coordinator and one agent per
robot; waits for each readiness line and prints each process's name and pid (so that one can be
`kill -9`ed); shows a live one-line-per-robot view from the coordinator's status (~2 Hz; plain lines
every few seconds when stdout is not a terminal); submits the config's scripted tasks at their world
times; stops everything in reverse order on Ctrl-C / SIGTERM or after `--duration` world seconds, and
can write the final status as JSON (`--json-status FILE`). Exits 2 for a bad config, 1 when a process
does not become ready.

Config (every field but `robots` optional; unknown fields are errors):

    map = "deploy/maps/warehouse.yaml"    # relative to the config file; default: the bundled warehouse
    router = "tcp/127.0.0.1:7447"
    ns = "demo"
    world_speed = 10                     # simulated seconds per wall second, or "max": lockstep (the world
                                         #   waits for every agent's command each step; it starts paused
                                         #   and holds at each scripted submission; sim2d/README.md)
    speed_factor = 0.7                   # planning speed factor (docs/design.md §1); default: the coordinator's
    [world]        args = ["--rate", "20"]      # extra arguments, passed through
    [coordinator]  args = []
    [agents]       args = []                    # extra arguments for every agent
    [classes.std]  speed = 1.0, accel = 1.0, radius = 0.3, skills = []
    [[robots]]     id = "r1", class = "std", pose = [1.2, 3.0], mode = "active"   # charger = [x, y]
                   # speed/accel/radius/skills override the class
    [[tasks]]      submit_at = 5.0, pickup = "P00", delivery = "K0", delivery_time = "+60"
                   # submit_at: world seconds after the fleet is up (every process ready)
                   # points: a station name of the map or [x, y]; delivery_time absolute or "+seconds"
                   # load_time, unload_time, skills, id
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from coordinator.state import DEFAULT_SPEED_FACTOR
from deploy.errors import ConfigError
from deploy.process import Child, python_module
from deploy.secrets import make_secrets, tls_endpoint
from shared.access import COORDINATOR, OPERATOR, WORLD, AccessError, users
from shared.bus.node import StopFlag
from shared.bus.qos import Role, declare_publisher
from shared.bus.session import open_client
from shared.clock import WorldClock
from shared.errors import SpecError, ValidationError, WireError
from shared.keys import Keys
from shared.maps import OccupancyMap, default_map_path
from shared.model import Mode
from shared.msgs_fleet import ReplyCode, RobotStatus, StatusQuery, StatusReply, SubmitReply, SubmitTask
from shared.msgs_world import WorldClock as ClockMsg
from shared.msgs_world import WorldHold
from shared.spec import FleetSpec, RobotSpec
from shared.wire import decode, encode, plain

TOP = {"map", "router", "ns", "world_speed", "speed_factor", "world", "coordinator", "agents", "classes",
       "robots", "tasks", "duration"}
TASK_FIELDS = {"submit_at", "id", "pickup", "delivery", "delivery_time", "load_time", "unload_time", "skills"}
EXTRA_FIELDS = {"args"}


@dataclass
class TaskCfg:
    submit_at: float
    pickup: tuple[float, float]
    delivery: tuple[float, float]
    delivery_time: float
    relative: bool
    load_time: float = 0.0
    unload_time: float = 0.0
    skills: list[str] = field(default_factory=list)
    id: str | None = None


@dataclass
class FleetConfig:
    path: Path
    map: Path
    router: str = "tcp/127.0.0.1:7447"
    ns: str = "default"
    world_speed: str = "10"
    speed_factor: float = DEFAULT_SPEED_FACTOR
    duration: float | None = None
    world_args: list[str] = field(default_factory=list)
    coordinator_args: list[str] = field(default_factory=list)
    agent_args: list[str] = field(default_factory=list)
    fleet: FleetSpec = field(default_factory=lambda: FleetSpec(()))
    run_dir: Path | None = None  # where the fleet's files go (spec for the agents); default runs/<ns>
    dashboard: str | None = None  # HOST:PORT to serve the dashboard on (started after the coordinator); None: none
    secure: bool = True  # credentials and access control on the bus (--insecure: off)
    tls: bool = False  # secure, over mutual-TLS links (--tls)
    secrets_dir: Path | None = None  # where the secrets go; default <state_dir>/secrets
    supervise_world: bool = False  # restart a crashed world too (--supervise-world), its clock where it was

    @property
    def secrets(self) -> Path:
        """The directory of the fleet's secrets (deploy/secrets.py): secrets_dir, or <state_dir>/secrets."""
        return self.secrets_dir if self.secrets_dir is not None else self.state_dir / "secrets"

    @property
    def endpoint(self) -> str:
        """The router's endpoint the processes use: the config's, made tls/ with TLS."""
        return tls_endpoint(self.router) if self.secure and self.tls else self.router

    def auth(self, user: str) -> list[str]:
        """`--auth DIR/<user>.json5` for a secured fleet's process of `user`; nothing when insecure."""
        return ["--auth", str(self.secrets / f"{user}.json5")] if self.secure else []

    @property
    def robots(self) -> tuple[RobotSpec, ...]:
        """The fleet's robots, in config order."""
        return self.fleet.robots

    @property
    def state_dir(self) -> Path:
        """The directory of this fleet's files: run_dir, or runs/<ns>."""
        return self.run_dir if self.run_dir is not None else Path("runs") / self.ns
    tasks: list[TaskCfg] = field(default_factory=list)


# --- config --------------------------------------------------------------------------------------
def _num(v, what, errors, positive=False, minimum=None):
    """A finite number (> 0 with positive, >= minimum), or None with the reason appended to errors.
    Shared with deploy/scenario.py, whose files extend the fleet config."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        errors.append(f"{what} must be a finite number, got {v!r}")
        return None
    if positive and v <= 0:
        errors.append(f"{what} must be > 0, got {v!r}")
        return None
    if minimum is not None and v < minimum:
        errors.append(f"{what} must be >= {minimum:g}, got {v!r}")
        return None
    return float(v)


def _unknown(d, allowed, what, errors) -> bool:
    if not isinstance(d, dict):
        errors.append(f"{what} must be a table, got {type(d).__name__}")
        return False
    extra = sorted(set(d) - allowed)
    if extra:
        errors.append(f"{what}: unknown field(s) {extra}; allowed: {sorted(allowed)}")
    return True


def _skills(v, what, errors) -> list[str]:
    if v is None:
        return []
    if not isinstance(v, list) or not all(isinstance(s, str) and s for s in v):
        errors.append(f"{what} must be a list of skill names, got {v!r}")
        return []
    return sorted(set(v))


def _args(d, what, errors) -> list[str]:
    if d is None:
        return []
    if not _unknown(d, EXTRA_FIELDS, what, errors):
        return []
    a = d.get("args", [])
    if not isinstance(a, list) or not all(isinstance(x, (str, int, float)) for x in a):
        errors.append(f"{what}.args must be a list of strings, got {a!r}")
        return []
    return [str(x) for x in a]


def load_config(path: str | Path) -> FleetConfig:

    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError([f"{path}: no such config file"]) from None
    except OSError as e:
        raise ConfigError([f"{path}: cannot read: {e.strerror}"]) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([f"{path}: not valid TOML: {e}"]) from None
    errors: list[str] = []
    _unknown(raw, TOP, "config", errors)

    map_path = default_map_path()
    if "map" in raw:
        if not isinstance(raw["map"], str):
            errors.append(f"map must be a path string, got {raw['map']!r}")
        else:
            p = Path(raw["map"])
            if not p.is_absolute():
                cand = [path.parent / p, Path.cwd() / p, default_map_path().parent / p]
                p = next((c for c in cand if c.exists()), cand[0])
            map_path = p
    omap = None
    if not map_path.exists():
        errors.append(f"map: {map_path} does not exist")
    else:
        try:
            omap = OccupancyMap.load(map_path)
        except ValidationError as e:
            errors.append(f"map: {e}")

    cfg = FleetConfig(path=path, map=map_path)
    if "router" in raw:
        if not isinstance(raw["router"], str) or "/" not in raw["router"]:
            errors.append(f"router must be an endpoint like 'tcp/127.0.0.1:7447', got {raw['router']!r}")
        else:
            cfg.router = raw["router"]
    if "ns" in raw:
        if not isinstance(raw["ns"], str) or not raw["ns"] or any(c in raw["ns"] for c in "/*$?# "):
            errors.append(f"ns must be a non-empty name without '/', '*', '$', '?', '#' or spaces, got {raw['ns']!r}")
        else:
            cfg.ns = raw["ns"]
    if "world_speed" in raw:
        ws = raw["world_speed"]
        if isinstance(ws, str) and ws.lower() == "max":
            cfg.world_speed = "max"
        elif (v := _num(ws, "world_speed", errors, positive=True)) is not None:
            cfg.world_speed = f"{v:g}"
    if "speed_factor" in raw:
        v = _num(raw["speed_factor"], "speed_factor", errors, positive=True)
        if v is not None and v > 1:
            errors.append(f"speed_factor must be in (0, 1], got {v:g}")
        elif v is not None:
            cfg.speed_factor = v
    if "duration" in raw:
        cfg.duration = _num(raw["duration"], "duration", errors, positive=True)
    cfg.world_args = _args(raw.get("world"), "[world]", errors)
    cfg.coordinator_args = _args(raw.get("coordinator"), "[coordinator]", errors)
    cfg.agent_args = _args(raw.get("agents"), "[agents]", errors)

    try:
        cfg.fleet = FleetSpec.from_tables(raw.get("classes", {}), raw.get("robots"), omap)
    except SpecError as e:
        errors += e.errors

    tasks = raw.get("tasks", [])
    if not isinstance(tasks, list):
        errors.append("tasks must be an array of tables ([[tasks]])")
        tasks = []
    ids: set[str] = set()
    for i, t in enumerate(tasks):
        what = f"tasks[{i}]" + (f" ({t.get('id')!r})" if isinstance(t, dict) and "id" in t else "")
        if not _unknown(t, TASK_FIELDS, what, errors):
            continue
        missing = [k for k in ("submit_at", "pickup", "delivery", "delivery_time") if k not in t]
        if missing:
            errors.append(f"{what}: missing field(s) {missing}")
            continue
        tid = t.get("id")
        if tid is not None:
            if not isinstance(tid, str) or not tid:
                errors.append(f"{what}: id must be a non-empty string")
            elif tid in ids:
                errors.append(f"{what}: duplicate task id")
            ids.add(tid)
        sub = _num(t["submit_at"], f"{what}: submit_at", errors, minimum=0.0)
        pu = _point(t["pickup"], omap, f"{what}: pickup", errors)
        de = _point(t["delivery"], omap, f"{what}: delivery", errors)
        dt = t["delivery_time"]
        rel = False
        if isinstance(dt, str) and dt.startswith("+"):
            rel = True
            try:
                dtv = float(dt[1:])
            except ValueError:
                errors.append(f"{what}: delivery_time {dt!r} is not '+seconds'")
                continue
        else:
            dtv = _num(dt, f"{what}: delivery_time", errors)
        lt = _num(t.get("load_time", 0.0), f"{what}: load_time", errors, minimum=0.0)
        ut = _num(t.get("unload_time", 0.0), f"{what}: unload_time", errors, minimum=0.0)
        sk = _skills(t.get("skills"), f"{what}: skills", errors)
        if None in (sub, pu, de, dtv, lt, ut):
            continue
        cfg.tasks.append(TaskCfg(sub, pu, de, dtv, rel, lt, ut, sk, tid))
    cfg.tasks.sort(key=lambda t: t.submit_at)
    if errors:
        raise ConfigError(errors)
    return cfg


def _point(v, omap, what, errors):
    if isinstance(v, str):
        if omap is None:
            return None
        for named in omap.stations.values():
            if v in named:
                return tuple(named[v])
        errors.append(f"{what}: no station named {v!r} on the map")
        return None
    if (isinstance(v, list) and len(v) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                    for a in v)):
        return (float(v[0]), float(v[1]))
    errors.append(f"{what} must be a station name or [x, y], got {v!r}")
    return None


# --- processes -------------------------------------------------------------------------------------
def lockstep(cfg: FleetConfig) -> bool:
    """The world runs in lockstep: world_speed "max" (unless its args say --no-lockstep), or --lockstep."""
    if "--lockstep" in cfg.world_args:
        return True
    return cfg.world_speed == "max" and "--no-lockstep" not in cfg.world_args


def spec_file(cfg: FleetConfig) -> Path:
    """Where the launcher writes the resolved fleet spec that every agent reads (`--fleet FILE --id ID`)."""
    return cfg.state_dir / "fleet.json"


def write_spec(cfg: FleetConfig) -> Path:
    """Write the resolved fleet spec (shared/spec.py) for the agents; returns its path."""
    path = spec_file(cfg)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg.fleet.save(path)
    return path


def commands(cfg: FleetConfig) -> list[tuple[str, list[str]]]:
    """Every process of the fleet as (name, argv): router, world, coordinator, then one agent per robot."""
    # a lockstep world starts paused: world time does not run while agents warm up; released once they are up
    paused = ["--paused"] if lockstep(cfg) and "--paused" not in cfg.world_args else []
    ep = cfg.endpoint
    router_cfg = ["--config", str(cfg.secrets / "router.json5")] if cfg.secure else []
    out = [
        ("router", python_module("deploy.router", "--listen", ep, "--ns", cfg.ns, *router_cfg)),
        ("world", python_module("sim2d.server", "--connect", ep, "--ns", cfg.ns, *cfg.auth(WORLD),
                                "--map", str(cfg.map), "--speed", cfg.world_speed, *cfg.world_args, *paused)),
        ("coordinator", python_module("coordinator.service", "--connect", ep, "--ns", cfg.ns, *cfg.auth(COORDINATOR),
                                      "--map", str(cfg.map), "--speed-factor", f"{cfg.speed_factor:g}",
                                      *cfg.coordinator_args)),
    ]
    spec = spec_file(cfg)
    for r in cfg.robots:
        args = ["--fleet", str(spec), "--id", r.id, "--connect", ep, "--ns", cfg.ns, *cfg.auth(r.id),
                "--map", str(cfg.map)]
        if "--journal" not in cfg.agent_args:  # each robot's journal beside the fleet's other files
            args += ["--journal", str(cfg.state_dir / "journals" / f"{r.id}.jsonl")]
        out.append((f"agent-{r.id}", python_module("robot_agent.agent", *args, *cfg.agent_args)))
    return out


def dashboard_command(cfg: FleetConfig) -> list[str] | None:
    """The dashboard's argv (deploy/dashboard/server.py), or None when the fleet runs without one."""
    if not cfg.dashboard:
        return None
    return python_module("deploy.dashboard.server", "--connect", cfg.endpoint, "--ns", cfg.ns, "--map", str(cfg.map),
                         "--listen", cfg.dashboard, *cfg.auth(OPERATOR))


def write_secrets(cfg: FleetConfig, say=print) -> None:
    """A secured fleet: fresh credentials, access rules (and TLS certificates) in cfg.secrets, said where."""
    if not cfg.secure:
        say("jitfleet up: INSECURE: no authentication or access control (--insecure)")
        return
    sec = make_secrets(cfg.secrets, cfg.ns, [r.id for r in cfg.robots], cfg.router, cfg.tls)
    say(f"secrets: {sec.dir}/ ({len(sec.users)} users, access control{', mutual TLS' if cfg.tls else ''}; "
        f"clients use --auth {sec.dir}/<user>.json5, e.g. operator.json5)")


def robot_line(rid: str, r: RobotStatus) -> str:
    """One robot of the live view: mode, pose, current task, what follows."""
    pose, chain, mode = r.pose, r.chain, r.mode.value
    loaded = " loaded" if r.loaded else ""
    live = "" if r.live else " (down)"
    extra = f" {r.failed_reason}" if r.mode == Mode.FAILED and r.failed_reason else ""
    return (f"{rid:<8} {mode:<7}{live} ({pose[0]:6.2f}, {pose[1]:6.2f})  task {r.current or '-'}{loaded}"
            f"  next {','.join(chain) if chain else '-'}{extra}")


class Launcher:
    def __init__(self, cfg: FleetConfig, out=sys.stdout, view_every: float = 5.0, echo: bool = False) -> None:
        self.cfg = cfg
        self.out = out
        self.tty = hasattr(out, "isatty") and out.isatty()
        self.view_every = 0.5 if self.tty else view_every
        self.echo = echo
        self.children: list[Child] = []
        self.session: zenoh.Session | None = None  # the launcher's own client (operator), once the fleet is up
        self.clock: WorldClock | None = None
        self._decl: list[Any] = []
        self._drawn = 0
        self.submitted: list[tuple[float, SubmitReply]] = []  # (world time, SubmitReply)
        self.restarts: dict[str, int] = {}  # supervised process -> restarts so far
        self._restart_at: dict[str, float] = {}  # supervised process -> when (monotonic) it is restarted

    def say(self, line: str) -> None:
        print(line, file=self.out, flush=True)

    def start_all(self, stop) -> bool:
        write_spec(self.cfg)
        write_secrets(self.cfg, self.say)
        cmds = commands(self.cfg)
        # router, world and coordinator one after the other (each needs the previous), agents together
        head, agents = cmds[:3], cmds[3:]
        for name, args in head:
            if stop.is_set() or not self._start_wait([(name, args)]):
                return False
        self.start_dashboard()
        return not stop.is_set() and self._start_wait(agents)

    def start_dashboard(self) -> None:
        """Start the dashboard after the coordinator; a dashboard that cannot start (its port taken) is said
        plainly and the fleet runs on without it."""
        args = dashboard_command(self.cfg)
        if args is None:
            return
        c = Child("dashboard", args, echo=self.echo)
        self.children.append(c)
        try:
            line = c.wait_ready(30.0)
        except (TimeoutError, RuntimeError) as e:
            self.say(f"jitfleet up: the dashboard did not start ({str(e)[-200:]}); the fleet runs without it")
            return
        url = next((w[4:] for w in line.split() if w.startswith("url=")), f"http://{self.cfg.dashboard}/")
        self.say(f"started {c.name:<16} pid {c.pid}")
        self.say(f"dashboard {url}")

    def _start_wait(self, group) -> bool:

        started = []
        for name, args in group:
            c = Child(name, args, echo=self.echo)
            self.children.append(c)
            started.append(c)
        for c in started:
            try:
                c.wait_ready(60.0)
            except (TimeoutError, RuntimeError) as e:
                self.say(f"jitfleet up: {c.name} did not become ready: {e}")
                return False
            self.say(f"started {c.name:<16} pid {c.pid}")
        return True

    def open_session(self) -> None:

        self.keys = Keys(self.cfg.ns)
        auth = str(self.cfg.secrets / f"{OPERATOR}.json5") if self.cfg.secure else None
        self.session = session = open_client(self.cfg.endpoint, auth=auth)
        self.clock = clock = WorldClock()

        def on_clock(s: zenoh.Sample) -> None:
            try:
                m = decode(s.payload.to_bytes(), ClockMsg)
            except WireError:
                return
            clock.update(m.t, m.speed)

        self._decl.append(session.declare_subscriber(self.keys.world_clock, on_clock))
        self.pub_hold = declare_publisher(session, self.keys.world_hold, Role.PLAN)

    def hold(self, holder: str, until: float, lease: float = 3.0) -> None:
        """Lockstep: hold the world at world time `until` (inf releases); a free-running world ignores it."""

        self.pub_hold.put(encode(WorldHold(holder, until, lease)))

    def release_start(self) -> None:
        """Release the hold a lockstep world started with (--paused): the fleet is up."""
        if lockstep(self.cfg):
            self.hold("start", math.inf)

    def status(self, timeout: float = 2.0) -> StatusReply | None:
        """The coordinator's status, or None when it does not answer within `timeout` wall seconds."""
        assert self.session is not None, "open_session first"
        for r in self.session.get(self.keys.status, payload=encode(StatusQuery()), timeout=timeout):
            if r.ok is not None:
                try:
                    return decode(r.ok.payload.to_bytes(), StatusReply)
                except WireError:
                    return None
        return None

    def submit(self, t: TaskCfg) -> SubmitReply:
        """Submit one scripted task; its reply (a refusal when the coordinator does not answer)."""
        assert self.session is not None, "open_session first"
        msg = SubmitTask(t.pickup, t.delivery, t.delivery_time, t.relative, t.load_time, t.unload_time,
                         list(t.skills), t.id)
        for r in self.session.get(self.keys.tasks, payload=encode(msg), timeout=10.0):
            if r.ok is not None:
                try:
                    return decode(r.ok.payload.to_bytes(), SubmitReply)
                except WireError as e:
                    return SubmitReply(False, t.id or "?", f"bad reply: {e}", ReplyCode.INTERNAL)
        # (the codes were "bad_reply" / "no_coordinator", which are no ReplyCode: the launcher died on them)
        return SubmitReply(False, t.id or "?", "no reply from the coordinator", ReplyCode.BUSY)

    def view(self, st) -> None:
        if st is None:
            lines = ["(no status from the coordinator)"]
        else:
            by_state: dict[str, int] = {}
            for rec in st.tasks.values():
                by_state[rec.state] = by_state.get(rec.state, 0) + 1
            plan = st.last_plan.id if st.last_plan.id is not None else "-"
            head = (f"t={st.t:8.2f}  tasks: " + (", ".join(f"{k} {v}" for k, v in sorted(by_state.items())) or "none")
                    + f"  plan {plan}")
            lines = [head] + [robot_line(rid, r) for rid, r in sorted(st.robots.items())]
        if self.restarts or self._restart_at:
            lines[0] += "  supervisor: " + ", ".join(
                [f"{n} restarted {k}x" for n, k in sorted(self.restarts.items())]
                + [f"{n} restarting" for n in sorted(self._restart_at)])
        if self.tty:
            if self._drawn:
                self.out.write(f"\x1b[{self._drawn}F\x1b[J")
            self.out.write("\n".join(lines) + "\n")
            self.out.flush()
            self._drawn = len(lines)
        else:
            for ln in lines:
                self.say(ln)

    SUPERVISED = ("coordinator",)  # restarted when they crash: same command line, same ledger
    BACKOFF = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)  # wall seconds before the 1st, 2nd, ... restart (then 30 s)

    def check_children(self, reported: set) -> None:
        for c in self.children:
            if not c.alive() and c.name not in reported:
                reported.add(c.name)
                self._drawn = 0
                self.say(f"{c.name} (pid {c.pid}) exited with {c.proc.returncode}")
                if c.name in self.supervised:
                    n = self.restarts.get(c.name, 0)
                    delay = self.BACKOFF[min(n, len(self.BACKOFF) - 1)]
                    self._restart_at[c.name] = time.monotonic() + delay
                    what = ("its clock going on from the fleet's time; each agent respawns its body where it "
                            "stands" if c.name == "world" else "ledger")
                    self.say(f"supervisor: restarting {c.name} in {delay:g} s (restart {n + 1}), same command "
                             f"line and {what}")
        for name, at in list(self._restart_at.items()):
            if time.monotonic() >= at:
                del self._restart_at[name]
                self.restart(name, reported)

    @property
    def supervised(self) -> tuple[str, ...]:
        """The processes restarted when they crash: the coordinator, and the world with --supervise-world."""
        return self.SUPERVISED + (("world",) if self.cfg.supervise_world else ())

    def restart(self, name: str, reported: set) -> None:
        """Start the supervised process `name` again with its own command line (its ledger with it).

        A world comes back empty, its clock at the fleet's time now (`--t0`: never back to 0, which every
        agent and the coordinator would take for time running backwards), its pose record appended to; each
        agent finds its body missing and respawns it where it stands (robot_agent/agent.py `body_missing`).
        Failed robots' bodies are not re-created: their obstacles are gone with the old world."""
        args = dict(commands(self.cfg))[name]
        if name == "world":
            t0 = self.clock.now() if self.clock is not None and self.clock.synced() else 0.0
            args = [a for a in args if a != "--paused"] + ["--t0", f"{t0:.3f}"]
        old = next(c for c in self.children if c.name == name)
        c = Child(name, args, echo=self.echo)
        self.children[self.children.index(old)] = c
        self.restarts[name] = self.restarts.get(name, 0) + 1
        try:
            c.wait_ready(60.0)
        except (TimeoutError, RuntimeError) as e:
            self.say(f"supervisor: {name} did not come back ({str(e)[-200:]})")
            return  # seen dead by the next check: another restart, later
        finally:
            reported.discard(name)
        self._drawn = 0
        self.say(f"supervisor: restarted {name} pid {c.pid} (restart {self.restarts[name]})")

    def run(self, stop, duration: float | None, json_status: Path | None, until_done: bool = False) -> int:
        rc = 0
        try:
            if not self.start_all(stop):
                return 0 if stop.is_set() else 1
            self.open_session()
            clock = self.clock
            assert clock is not None
            if not clock.wait_until_synced(10.0):
                self.say("jitfleet up: no world clock")
                return 1
            t_start = clock.now()
            lock = lockstep(self.cfg)
            if lock and self.cfg.tasks:  # a lockstep world waits at each scripted submission until it is sent
                self.hold("launcher", t_start + self.cfg.tasks[0].submit_at)
            self.release_start()
            self.say(f"fleet up: ns={self.cfg.ns} router={self.cfg.endpoint} world t={t_start:.2f}; "
                     f"Ctrl-C stops it")
            pending = list(self.cfg.tasks)
            reported: set = set()
            last_view = 0.0
            while not stop.is_set():
                now = clock.now()
                while pending and now - t_start + 1e-6 >= pending[0].submit_at:
                    t = pending.pop(0)
                    rep = self.submit(t)
                    self.submitted.append((clock.now(), rep))
                    self._drawn = 0
                    if rep.accepted:
                        self.say(f"t={now:8.2f} submitted {rep.task}: accepted, robot {rep.robot}")
                    else:
                        self.say(f"t={now:8.2f} submitted {rep.task}: REJECTED ({rep.code}) {rep.reason}")
                if duration is not None and now - t_start >= duration:
                    break
                self.check_children(reported)
                if time.monotonic() - last_view >= self.view_every or until_done and not pending:
                    last_view = time.monotonic()
                    st = self.status()
                    self.view(st)
                    if until_done and not pending and st is not None and self._all_ended(st):
                        self.say(f"t={clock.now():8.2f} every scripted task has ended")
                        break
                wait = 0.5 if self.tty else 0.25
                if lock:
                    self.hold("launcher", t_start + pending[0].submit_at if pending else math.inf)
                    wait = min(wait, 0.02) if pending else wait
                elif pending:
                    speed = clock.speed if clock.speed > 0 else 1.0
                    wait = min(wait, max(0.0, (t_start + pending[0].submit_at - now) / speed))
                stop.wait(wait)
            if json_status is not None:
                st = self.status()
                data = None
                if st is not None:
                    data = st.to_dict()
                    data["submitted"] = [{"t": t, **plain(r)} for t, r in self.submitted]
                    data["processes"] = {c.name: {"pid": c.pid, "alive": c.alive()} for c in self.children}
                json_status.write_text(json.dumps(data, indent=2, default=str))
                if data is None:
                    self.say("jitfleet up: no final status from the coordinator")
                    rc = 1
        finally:
            self.stop_all()
        return rc

    def _all_ended(self, st: StatusReply) -> bool:
        """Every submitted task is delivered, late, failed or rejected (rejected at submission counts)."""
        ended = {"delivered", "late", "failed", "rejected"}
        for _, rep in self.submitted:
            rec = st.tasks.get(rep.task)
            if rep.accepted and (rec is None or rec.state not in ended):
                return False
        return True

    def stop_all(self) -> None:
        if self.session is not None:
            self._decl.clear()
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None
        for c in reversed(self.children):
            code = c.stop(grace=5.0)
            self.say(f"stopped {c.name:<16} pid {c.pid} rc {code}")


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="jitfleet up", description="Run a whole fleet locally from one TOML config.")
    ap.add_argument("config", help="fleet TOML (see deploy/configs/fleet.toml)")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many world seconds")
    ap.add_argument("--json-status", type=Path, default=None, help="write the final coordinator status here")
    ap.add_argument("--until-done", action="store_true",
                    help="stop once every scripted task has ended (delivered, late, failed or rejected); "
                         "--duration stays the upper bound")
    ap.add_argument("--router", default=None, help="override the config's router endpoint")
    ap.add_argument("--ns", default=None, help="override the config's namespace")
    ap.add_argument("--world-speed", default=None, help="override the config's world speed (number or max)")
    ap.add_argument("--view-every", type=float, default=5.0, help="wall seconds between views when not a tty")
    ap.add_argument("--echo", action="store_true", help="echo every process's output on stderr")
    ap.add_argument("--check", action="store_true", help="only validate the config and print the processes")
    add_dashboard_arguments(ap)
    add_security_arguments(ap)
    return ap.parse_args(argv)


def add_dashboard_arguments(ap: argparse.ArgumentParser) -> None:
    """`--no-dashboard` and `--dashboard-listen HOST:PORT` (jitfleet up, jitfleet demo)."""
    ap.add_argument("--no-dashboard", action="store_true", help="do not start the web dashboard")
    ap.add_argument("--supervise-world", action="store_true",
                    help="restart a crashed world too (the coordinator always is): it comes back empty with its "
                         "clock at the fleet's time and each agent respawns its body where it stands; failed "
                         "robots' bodies are not re-created")
    ap.add_argument("--dashboard-listen", default="127.0.0.1:8765", metavar="HOST:PORT",
                    help="where the dashboard serves (default 127.0.0.1:8765; it prints `dashboard http://...`)")


def add_security_arguments(ap) -> None:
    """--insecure, --tls, --secrets DIR: the same on `jitfleet up`, `demo` and `scenario`."""
    ap.add_argument("--insecure", action="store_true",
                    help="no authentication and no access control on the bus (experiments only; default: secured, "
                         "each process with its own credentials and only the keys its role needs)")
    ap.add_argument("--tls", action="store_true", help="secured over mutual-TLS links (a fleet CA and one "
                                                       "certificate per process)")
    ap.add_argument("--secrets", type=Path, default=None, metavar="DIR",
                    help="where to write the fleet's secrets (default runs/<ns>/secrets/, or the run directory's "
                         "secrets/)")


def apply_security(cfg: FleetConfig, a) -> str | None:
    """Set the config's security from parsed `add_security_arguments`; an error line, or None."""
    if a.insecure and a.tls:
        return "--tls needs security: drop --insecure"
    cfg.secure, cfg.tls = not a.insecure, bool(a.tls)
    if a.secrets is not None:
        cfg.secrets_dir = a.secrets
    if cfg.secure:
        try:
            users([r.id for r in cfg.robots])
        except AccessError as e:
            return f"{e} (or run --insecure)"
    return None


def run(a) -> int:

    try:
        cfg = load_config(a.config)
    except ConfigError as e:
        for err in e.errors:
            print(f"jitfleet up: {a.config}: {err}", file=sys.stderr)
        return 2
    if a.router:
        cfg.router = a.router
    if a.ns:
        cfg.ns = a.ns
    if a.world_speed:
        cfg.world_speed = a.world_speed
    cfg.dashboard = None if a.no_dashboard else a.dashboard_listen
    cfg.supervise_world = bool(getattr(a, "supervise_world", False))
    sec_err = apply_security(cfg, a)
    if sec_err:
        print(f"jitfleet up: {sec_err}", file=sys.stderr)
        return 2
    if a.check:
        write_spec(cfg)
        for name, args in commands(cfg):
            print(f"{name}: {' '.join(args)}")
        return 0
    stop = StopFlag()
    duration = a.duration if a.duration is not None else cfg.duration
    return Launcher(cfg, view_every=a.view_every, echo=a.echo).run(stop, duration, a.json_status, a.until_done)


def main(argv=None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
