"""The chaos run (issue 11): a real fleet under a seeded stream of tasks and a seeded schedule of faults, and
the checker that compares the coordinator's final record with what the robots did and the world saw.

Used by tests/bench/bench_chaos.py (10 minutes of world time, `make bench`) and tests/integration/test_chaos.py
(a short run in CI). The fleet is tests/integration/conftest.py's FleetHarness (router, sim2d world with a pose
record, coordinator on an SQLite ledger file, one agent process per robot with its own journal); the faults are
signals to those real processes:

- `kill`: `kill -9` of an agent; `restart` (world s later, or never) starts it again with the same id and
  journal where its body stands.
- `coord`: `kill -9` of the coordinator and, `dur` wall seconds later, a restart on the same ledger with its own
  command line (what `jitfleet up`'s supervisor does).
- `freeze`: SIGSTOP of an agent for `dur` wall seconds, then SIGCONT (shorter and longer than its 1 s lease).
- `cut`: the link between the coordinator's site and the robots' site cut for `dur` wall seconds (needs a
  `cutter`: tests/bench/chaos_sites.py, network namespaces).

The checker (`check`) is pure: it takes the submissions, the final record, the robots' journals and the world's
pose record, and returns the counts the bench reports and the offending tasks by name.
"""

from __future__ import annotations

import bisect
import json
import math
import queue
import random
import re
import signal
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

TERMINAL = ("delivered", "late", "failed", "rejected", "cancelled")
AT_POINT_M = 0.4  # a robot "at" a delivery point: its body's centre within this of the point
LEASE_S = 1.0  # the agents' Zenoh lease (robot_agent.agent.DEFAULT_LEASE_MS)
IMMOBILE_S = 15.0  # world s a robot that set off to a task may stand still before it counts as a zombie


# --- the schedule ---------------------------------------------------------------------------------------------
@dataclass
class Fault:
    at: float  # world time it is injected
    kind: str  # kill | coord | freeze | cut
    target: str = ""  # robot id ("" for the coordinator)
    dur: float = 0.0  # wall s: freeze, coordinator down time, link cut
    restart: float | None = None  # kill: world s until the agent is started again (None: never)
    fired: float | None = None  # world time it was injected
    ended: float | None = None  # world time it was undone (SIGCONT, restart, link back)
    note: str = ""
    robots: list[str] = field(default_factory=list)  # cut: every robot behind the cut link
    fired_wall: float | None = None  # time.time() of fired / ended (the ledger's history is in wall time)
    ended_wall: float | None = None

    def describe(self) -> str:
        if self.kind == "kill":
            again = f"restarted {self.restart:.0f} world s later" if self.restart is not None else "not restarted"
            return f"t={self.at:.0f} kill -9 {self.target}, {again}"
        if self.kind == "coord":
            return f"t={self.at:.0f} kill -9 coordinator, restarted after {self.dur:.1f} wall s"
        if self.kind == "freeze":
            side = "longer" if self.dur > LEASE_S else "shorter"
            return f"t={self.at:.0f} SIGSTOP {self.target} {self.dur:.1f} wall s ({side} than the lease)"
        return f"t={self.at:.0f} link to site {self.target} cut {self.dur:.1f} wall s"


def schedule(rng: random.Random, robots: list[str], duration: float, kills: int = 3, coords: int = 2,
             freezes: int = 6, cuts: int = 0, start: float = 30.0) -> list[Fault]:
    """Fault start times spread over [start, duration - 60] world s (at least 12 s apart), targets and
    durations drawn from `rng`. Of the kills, all but the last are restarted; freezes alternate shorter and
    longer than the lease (long ones up to 8 s: an idle robot is then declared failed and must come back for
    real)."""
    kinds = ["kill"] * kills + ["coord"] * coords + ["freeze"] * freezes + ["cut"] * cuts
    rng.shuffle(kinds)
    n = len(kinds)
    if n == 0:
        return []
    end = max(start + 12.0 * n, duration - 60.0)
    slots = sorted(rng.uniform(start, end) for _ in range(n))
    for i in range(1, n):  # spread apart: faults can still overlap in effect, not in injection
        slots[i] = max(slots[i], slots[i - 1] + 12.0)
    out: list[Fault] = []
    k = f = 0
    for at, kind in zip(slots, kinds):
        if kind == "kill":
            k += 1
            restart = rng.uniform(20.0, 60.0) if k < kills else None
            out.append(Fault(at, kind, rng.choice(robots), restart=restart))
        elif kind == "coord":
            out.append(Fault(at, kind, dur=rng.uniform(1.0, 6.0)))
        elif kind == "freeze":
            f += 1
            dur = rng.uniform(0.2, 0.7) if f % 2 else rng.uniform(1.8, 8.0)
            out.append(Fault(at, kind, rng.choice(robots), dur=dur))
        else:
            out.append(Fault(at, kind, "b", dur=rng.uniform(2.5, 6.0)))
    return out


@dataclass
class Job:
    id: str
    arrive: float  # world time it is submitted
    pickup: str
    delivery: str
    due: float  # absolute world delivery time


def task_stream(rng: random.Random, omap, duration: float, rate: float, lead: tuple[float, float],
                end_margin: float = 0.0) -> list[Job]:
    """Poisson arrivals at `rate` per world s on [10, duration - end_margin), random shelf pick-up and packing
    station, delivery `lead` world s after arrival."""
    picks, packs = sorted(omap.stations["pickup"]), sorted(omap.stations["packing"])
    out, t, i = [], 10.0, 0
    while True:
        t += rng.expovariate(rate)
        if t >= duration - end_margin:
            return out
        i += 1
        out.append(Job(f"c{i:03d}", t, rng.choice(picks), rng.choice(packs), t + rng.uniform(*lead)))


# --- the pose record --------------------------------------------------------------------------------------------
class PoseRecord:
    """sim2d's pose record (sim2d/README.md, "Pose record format"), loaded for lookups by world time."""

    def __init__(self, lines) -> None:
        self.t: list[float] = []
        self.poses: list[dict[str, tuple[float, float]]] = []
        self.failed: list[frozenset[str]] = []
        for line in lines:
            try:
                d = json.loads(line)
            except ValueError:
                continue  # a torn last line
            self.t.append(float(d["t"]))
            self.poses.append({r: (p[0], p[1]) for r, p in d["poses"].items()})
            self.failed.append(frozenset(d.get("failed", ())))

    @classmethod
    def load(cls, path: Path) -> PoseRecord:
        with open(path) as fp:
            return cls(fp)

    def near(self, t: float, window: float = 0.15) -> list[int]:
        lo = bisect.bisect_left(self.t, t - window)
        hi = bisect.bisect_right(self.t, t + window)
        return list(range(lo, hi))

    def distance(self, robot: str, t: float, point) -> float:
        """The least distance of `robot`'s body to `point` in the samples within 0.15 s of `t` (inf if none)."""
        best = math.inf
        for i in self.near(t):
            p = self.poses[i].get(robot)
            if p is not None:
                best = min(best, math.hypot(p[0] - point[0], p[1] - point[1]))
        return best


# --- the checker ----------------------------------------------------------------------------------------------
@dataclass
class Verdict:
    accepted: int = 0
    rejected: int = 0
    unanswered: int = 0
    unanswered_ids: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    mismatches: list[str] = field(default_factory=list)
    double_booked: list[str] = field(default_factory=list)
    zombies: list[str] = field(default_factory=list)
    on_faulted: int = 0  # accepted tasks held (started) by a robot while it was killed, frozen or cut off
    on_dead: int = 0  # of those, on robots that died for good (killed, never restarted)
    on_time: int = 0
    late: int = 0
    failed: Counter = field(default_factory=Counter)  # reason (numbers masked) -> count
    healthy_missed: list[str] = field(default_factory=list)  # not on a faulted robot, not delivered on time
    rejected_reasons: Counter = field(default_factory=Counter)

    @property
    def ok(self) -> bool:
        return not (self.lost or self.mismatches or self.double_booked or self.zombies)


def _mask(reason: str) -> str:
    return re.sub(r"\b[a-z]?\d+(\.\d+)?\b", "#", reason)[:90]


def check(jobs: dict[str, Job], replies: dict[str, object], record: dict[str, object],
          journals: dict[str, list[dict]], poses: PoseRecord, omap, faults: list[Fault], end_t: float,
          tolerance: float = 1.0, zombies: list[str] | None = None,
          history: dict[str, list[tuple[str, str | None, float]]] | None = None) -> Verdict:
    """Compare the final record with the robots' journals and the world's poses (see the module docstring).

    `replies`: task id -> the SubmitReply (or None: never answered); `record`: task id -> TaskStatus (the
    coordinator's final status); `journals`: robot -> its journal entries (dicts); `end_t`: world time at the
    end (faults not undone count until then)."""
    v = Verdict(zombies=list(zombies or []))
    station = {n: p for named in omap.stations.values() for n, p in named.items()}
    # What the robots did, confirmed by the world: deliveries (robot, actual) with the robot at the point.
    claims: dict[str, list[tuple[str, float]]] = {}
    starts: dict[str, dict[str, float]] = {}  # robot -> task -> first start
    ends: dict[str, dict[str, float]] = {}  # robot -> task -> first delivery/failure/release after its start
    for rid, entries in journals.items():
        for e in entries:
            kind, tid, t = e["kind"], e["task"], float(e["t"])
            if tid not in jobs:
                continue
            if kind == "started":
                starts.setdefault(rid, {}).setdefault(tid, t)
            elif kind in ("delivered", "failed", "released"):
                ends.setdefault(rid, {}).setdefault(tid, t)
            if kind == "delivered" and all(abs(t - a) > 0.5 for r, a in claims.get(tid, []) if r == rid):
                claims.setdefault(tid, []).append((rid, t))
    # When each robot was out of reach: (robot, from, to) in world time.
    down = [(r, f.fired, f.ended if f.ended is not None else end_t)
            for f in faults if f.fired is not None and f.kind in ("kill", "freeze", "cut")
            and not (f.kind == "freeze" and f.dur <= LEASE_S) for r in (f.robots or [f.target])]
    dead = {f.target for f in faults if f.kind == "kill" and f.fired is not None and f.ended is None}

    def faulted(rid: str, t0: float, t1: float) -> bool:
        return any(r == rid and a <= t1 and b >= t0 for r, a, b in down)

    # The same by the ledger's history (wall time): a task planned for a robot that was then lost before it
    # set off was on a faulted robot too (it was taken back and may not have fitted anyone else).
    down_wall = [(r, f.fired_wall, f.ended_wall if f.ended_wall is not None else math.inf)
                 for f in faults if f.fired_wall is not None and f.kind in ("kill", "freeze", "cut")
                 and not (f.kind == "freeze" and f.dur <= LEASE_S) for r in (f.robots or [f.target])]

    def planned_on_faulted(tid: str) -> list[str]:
        rows = (history or {}).get(tid, [])
        out = []
        for i, (state, robot, w0) in enumerate(rows):
            w1 = rows[i + 1][2] if i + 1 < len(rows) else math.inf
            if robot and state in ("planned", "started", "picked") and any(
                    r == robot and a <= w1 and b >= w0 for r, a, b in down_wall):
                out.append(robot)
        return out

    for tid, job in sorted(jobs.items()):
        rep = replies.get(tid)
        rec = record.get(tid)
        if rep is None and rec is None:
            v.unanswered += 1
            v.unanswered_ids.append(tid)
            continue
        if rec is None:
            if getattr(rep, "accepted", False):
                v.lost.append(f"{tid}: accepted ({rep.robot}) but absent from the record")
            else:
                v.rejected += 1
                v.rejected_reasons[_mask(getattr(rep, "reason", ""))] += 1
            continue
        if rec.state in ("rejected",):
            if getattr(rep, "accepted", False):
                v.lost.append(f"{tid}: answered accepted but recorded rejected ({rec.reason})")
            else:
                v.rejected += 1
                v.rejected_reasons[_mask(rec.reason or getattr(rep, "reason", ""))] += 1
            continue
        v.accepted += 1
        if rec.state not in TERMINAL:
            v.lost.append(f"{tid}: left {rec.state} (robot {rec.robot}) at the end, due {job.due:.1f}")
            continue
        point = station[job.delivery]
        confirmed = [(r, a) for r, a in claims.get(tid, []) if poses.distance(r, a, point) < AT_POINT_M]
        for r, a in claims.get(tid, []):
            if (r, a) not in confirmed:
                v.mismatches.append(f"{tid}: {r} journaled a delivery at t={a:.2f} but its body was "
                                    f"{poses.distance(r, a, point):.2f} m from {job.delivery}")
        if len({r for r, _ in confirmed}) > 1 or len(confirmed) > 1:
            v.mismatches.append(f"{tid}: delivered twice: {confirmed}")
        if rec.state in ("delivered", "late"):
            d = poses.distance(rec.robot, rec.actual, point) if rec.robot and rec.actual is not None else math.inf
            if d >= AT_POINT_M:
                v.mismatches.append(f"{tid}: recorded {rec.state} by {rec.robot} at t={rec.actual} but the world "
                                    f"shows it {d:.2f} m from {job.delivery} then")
            elif not any(r == rec.robot and abs(a - rec.actual) < 0.1 for r, a in confirmed):
                v.mismatches.append(f"{tid}: recorded {rec.state} by {rec.robot} at t={rec.actual:.2f}, which no "
                                    f"journal says (journals: {claims.get(tid)})")
            elif (rec.state == "delivered") != (abs(rec.actual - job.due) <= tolerance):
                v.mismatches.append(f"{tid}: recorded {rec.state} at t={rec.actual:.2f} for due {job.due:.2f}")
        elif confirmed:
            r, a = confirmed[0]
            v.mismatches.append(f"{tid}: recorded {rec.state} ({rec.reason}) but the world shows {r} delivering "
                                f"it at t={a:.2f} (due {job.due:.2f})")
        # Outcome counts, and whether the task was on a robot hit by a fault while it held it.
        holders = [r for r in starts if tid in starts[r]]
        lost_on = planned_on_faulted(tid)
        hit = bool(lost_on) or any(faulted(r, starts[r][tid], ends.get(r, {}).get(tid, job.due + tolerance))
                                   for r in holders)
        if hit:
            v.on_faulted += 1
            if any(r in dead for r in holders + lost_on):
                v.on_dead += 1
        if rec.state == "delivered":
            v.on_time += 1
        elif rec.state == "late":
            v.late += 1
        else:
            v.failed[_mask(rec.reason)] += 1
        if rec.state != "delivered" and not hit:
            v.healthy_missed.append(f"{tid}: {rec.state} {rec.reason} (robot {rec.robot}; holders {holders})")
    # Zombies the world shows: a robot set off to a task (journaled `started`) whose body then did not move at
    # all for IMMOBILE_S world s, away from the pick-up and under no fault: available in the record, immobile.
    for rid, st in starts.items():
        for tid, t0 in st.items():
            pick = station[jobs[tid].pickup]
            ix = poses.near(t0, 0.1)
            if not ix or faulted(rid, t0 - 1.0, t0 + IMMOBILE_S):
                continue
            p0 = poses.poses[ix[0]].get(rid)
            end = ends.get(rid, {}).get(tid, math.inf)
            if p0 is None or math.hypot(p0[0] - pick[0], p0[1] - pick[1]) < 0.5 or end < t0 + IMMOBILE_S:
                continue
            later = [poses.poses[i].get(rid) for i in range(ix[0], bisect.bisect_right(poses.t, t0 + IMMOBILE_S))]
            if poses.t[-1] >= t0 + IMMOBILE_S and all(p is not None and math.hypot(p[0] - p0[0], p[1] - p0[1]) < 0.05
                                                      for p in later):
                v.zombies.append(f"{rid}: set off to {tid} at t={t0:.1f} but its body did not move for "
                                 f"{IMMOBILE_S:g} s (world pose record)")
    # Double-booking: a robot started a task while another one it had started was not yet ended by it.
    for rid, st in starts.items():
        iv = sorted((t0, ends.get(rid, {}).get(tid), tid) for tid, t0 in st.items())
        for (a0, a1, ta), (b0, _b1, tb) in zip(iv, iv[1:]):
            if a1 is not None and b0 < a1 - 1e-6:
                v.double_booked.append(f"{rid}: started {tb} at t={b0:.2f} while holding {ta} "
                                       f"(started {a0:.2f}, ended {a1:.2f})")
    return v


# --- the run --------------------------------------------------------------------------------------------------
@dataclass
class RunConfig:
    seed: int = 11
    agents: int = 7
    duration: float = 600.0  # world s of task arrivals and faults
    rate: float = 0.08  # tasks per world s
    lead: tuple[float, float] = (60.0, 120.0)
    speed: str = "10"
    lockstep: bool = True
    kills: int = 3
    coords: int = 2
    freezes: int = 6
    cuts: int = 0
    grace: float = 6.0  # the coordinator's --grace (wall s)
    echo: bool = False


@dataclass
class RunResult:
    cfg: RunConfig
    jobs: dict[str, Job]
    replies: dict[str, object]
    record: dict[str, object]
    faults: list[Fault]
    verdict: Verdict
    wall_s: float
    world_s: float
    notes: list[str]
    t0: float = 0.0  # world time the fleet was up (the stream's and the schedule's zero)


class Chaos:
    """One chaos run on a started FleetHarness-like `fleet` (conftest.FleetHarness), files under `tmp`.

    `cutter`: None (one router on loopback), or tests/bench/chaos_sites.py's SiteCutter (`fleet` is then its
    SitesHarness): `robots` (the ids behind the link it cuts), `cut(site)` / `restore(site)`."""

    def __init__(self, fleet, tmp: Path, cfg: RunConfig, cutter=None, log=print) -> None:
        from shared.maps import OccupancyMap, default_map_path

        self.fleet, self.tmp, self.cfg, self.cutter, self.log = fleet, Path(tmp), cfg, cutter, log
        self.omap = OccupancyMap.load(default_map_path())
        self.rng = random.Random(cfg.seed)
        self.robots = [f"r{i + 1}" for i in range(cfg.agents)]
        self.ledger = self.tmp / "ledger.sqlite"
        self.record_path = self.tmp / "poses.jsonl"
        self.coord_args = ["--ledger", str(self.ledger), "--grace", str(cfg.grace)]
        self.world_t = 0.0
        self._lock = threading.Lock()
        self.replies: dict[str, object] = {}
        self.tries: dict[str, str] = {}  # task id -> the last answer that was not final (busy, no reply)
        self.zombie_seen: dict[str, list[float]] = {}  # robot -> world times seen available with a frozen body
        self.notes: list[str] = []
        self.agent_n: dict[str, int] = {}
        self.dead: set[str] = set()
        self.retired: list = []  # processes killed and replaced (their logs are kept)
        self.chargers = sorted(self.omap.stations["charging"].items())

    # --- processes ---
    def _agent(self, rid: str, pose=None) -> None:
        i = self.robots.index(rid)
        c = self.chargers[(i * 3) % len(self.chargers)][1]
        n = self.agent_n[rid] = self.agent_n.get(rid, 0) + 1
        self.fleet.start_agent(rid, pose or c, name=f"agent-{rid}" if n == 1 else f"agent-{rid}-{n}",
                               charger=f"{c[0]},{c[1]}", journal=str(self.tmp / f"{rid}.journal.jsonl"))

    def proc(self, rid: str):
        n = self.agent_n[rid]
        return self.fleet.by_name[f"agent-{rid}" if n == 1 else f"agent-{rid}-{n}"]

    def start(self) -> None:
        f, c = self.fleet, self.cfg
        world = ["--record", str(self.record_path)] + (["--lockstep"] if c.lockstep else [])
        f.start_router()  # with a cutter: two routers on two sites (tests/bench/chaos_sites.py)
        f.start_world(c.speed, *world)
        f.start_coordinator(*self.coord_args)
        self._clock()
        for rid in self.robots:
            self._agent(rid)
        f.wait_for(lambda: (st := f.status()) is not None and all(
            (r := st.robots.get(rid)) is not None and r.live and r.speed for rid in self.robots), 90,
            "every agent registered")

    def _clock(self) -> None:
        from shared.msgs_world import WorldClock
        from shared.wire import WireError, decode

        def on_clock(s):
            try:
                m = decode(s.payload.to_bytes(), WorldClock)
            except WireError:
                return
            self.world_t = max(self.world_t, m.t)

        self.fleet._decl.append(self.fleet.session.declare_subscriber(self.fleet.keys.world_clock, on_clock))

    # --- the task stream ---
    def _submitter(self, jobs: queue.Queue, stop: threading.Event) -> None:
        from shared.msgs_fleet import SubmitTask

        station = {n: p for named in self.omap.stations.values() for n, p in named.items()}
        while not stop.is_set():
            try:
                job = jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            if job is None:
                return
            msg = SubmitTask(station[job.pickup], station[job.delivery], job.due, False, 2.0, 2.0, [], job.id)
            # An identical retry (same id, absolute times) gets the original answer: retry while the coordinator
            # is down or busy, until the task could no longer be done.
            while not stop.is_set() and self.world_t < job.due - 20.0:
                try:
                    rep = self.fleet.submit(msg, timeout=6.0)
                except BaseException:  # noqa: BLE001 - no reply (the harness asserts): the coordinator is down
                    rep = None
                if rep is not None and rep.code not in ("busy", "not_ready"):  # both say: try again
                    self.replies[job.id] = rep
                    break
                self.tries[job.id] = f"{'busy' if rep is not None else 'no reply'} at t={self.world_t:.1f}"
                stop.wait(0.5)

    # --- zombies: a robot the coordinator may plan whose body is frozen in the world ---
    def _watch(self, stop: threading.Event) -> None:
        while not stop.wait(1.0):
            try:
                st = self.fleet.status(timeout=2.0)
                ws = self.fleet.world_status()
            except BaseException:  # noqa: BLE001 - the coordinator or world not answering now
                continue
            if st is None:
                continue
            frozen = {b.id for b in ws.robots if b.failed}
            for rid, r in st.robots.items():
                if r.live and r.mode != "failed" and not r.decommissioned and r.unreachable_since is None \
                        and rid in frozen:
                    self.zombie_seen.setdefault(rid, []).append(st.t)

    def zombies(self) -> list[str]:
        """Robots seen available with a frozen body in at least 5 samples spanning more than 5 world s."""
        out = []
        for rid, ts in self.zombie_seen.items():
            if len(ts) >= 5 and ts[-1] - ts[0] > 5.0:
                out.append(f"{rid}: available in the record while its body was frozen, {len(ts)} samples "
                           f"t={ts[0]:.1f}..{ts[-1]:.1f}")
        return out

    # --- faults ---
    def _fire(self, f: Fault, pending: list) -> None:
        f.fired, f.fired_wall = self.world_t, time.time()
        self.log(f"   chaos t={self.world_t:.1f}: {f.describe()}")
        if f.kind == "coord":
            c = self.fleet.by_name["coordinator"]
            c.signal(signal.SIGKILL)
            c.proc.wait(10)
            pending.append((time.monotonic() + f.dur, "coord", f))
        elif f.kind == "kill":
            p = self.proc(f.target)
            p.signal(signal.SIGKILL)
            p.proc.wait(10)
            if f.restart is not None:
                pending.append((f.fired + f.restart, "agent", f))
        elif f.kind == "freeze":
            self.proc(f.target).signal(signal.SIGSTOP)
            pending.append((time.monotonic() + f.dur, "cont", f))
        elif f.kind == "cut":
            f.robots = list(self.cutter.robots)
            self.cutter.cut(f.target)
            pending.append((time.monotonic() + f.dur, "restore", f))

    def _undo(self, what: str, f: Fault) -> None:
        if what == "coord":
            old = self.fleet.by_name["coordinator"]
            self.fleet.children.remove(old)
            self.retired.append(old)
            self.fleet.start_coordinator(*self.coord_args)
        elif what == "agent":
            body = {b.id: b for b in self.fleet.world_status().robots}.get(f.target)
            pose = (round(body.x, 3), round(body.y, 3)) if body is not None else None
            self._agent(f.target, pose)
        elif what == "cont":
            self.proc(f.target).signal(signal.SIGCONT)
        elif what == "restore":
            self.cutter.restore(f.target)
        f.ended, f.ended_wall = self.world_t, time.time()
        self.log(f"   chaos t={self.world_t:.1f}: undone ({what}) {f.target or 'coordinator'}")

    def _pick_target(self, f: Fault, busy: set[str]) -> bool:
        """Retarget a robot fault to a live robot not under another fault (deterministic order); False if none."""
        if f.kind == "coord":
            return "coordinator" not in busy
        if f.kind == "cut":
            return f.target not in busy
        pool = [r for r in self.robots if r not in busy]
        if not pool:
            return False
        if f.target not in pool:
            f.note = f"retargeted from {f.target}"
            f.target = pool[self.robots.index(f.target) % len(pool)] if f.target in self.robots else pool[0]
        return True

    def run(self) -> RunResult:
        c = self.cfg
        wall0 = time.monotonic()
        self.start()
        t_start = self.world_t
        jobs = task_stream(self.rng, self.omap, c.duration, c.rate, c.lead)
        faults = schedule(self.rng, self.robots, c.duration, c.kills, c.coords, c.freezes, c.cuts)
        for j in jobs:  # the stream and the schedule are relative to the fleet being up
            j.arrive += t_start
            j.due += t_start
        for f in faults:
            f.at += t_start
        q: queue.Queue = queue.Queue()
        stop = threading.Event()
        threads = [threading.Thread(target=self._submitter, args=(q, stop), daemon=True, name=f"submit-{i}")
                   for i in range(3)]
        threads.append(threading.Thread(target=self._watch, args=(stop,), daemon=True, name="zombie-watch"))
        todo_jobs = list(jobs)

        def feed() -> None:  # arrivals by world time, also while the loop below restarts a process
            while todo_jobs and not stop.is_set():
                while todo_jobs and todo_jobs[0].arrive <= self.world_t:
                    q.put(todo_jobs.pop(0))
                stop.wait(0.05)

        threads.append(threading.Thread(target=feed, daemon=True, name="feed"))
        for th in threads:
            th.start()
        pending: list[tuple[float, str, Fault]] = []  # (when: wall for cont/coord/restore, world for agent)
        busy: set[str] = set()
        todo_faults = list(faults)
        end = t_start + c.duration
        try:
            while self.world_t < end or pending:
                now = time.monotonic()
                for item in sorted(pending, key=lambda p: p[0]):
                    when, what, f = item
                    if (what == "agent" and self.world_t >= when) or (what != "agent" and now >= when):
                        pending.remove(item)
                        self._undo(what, f)
                        busy.discard(f.target or "coordinator")
                if todo_faults and todo_faults[0].at <= self.world_t and self.world_t < end:
                    f = todo_faults[0]  # fired once its target is free of the fault before it
                    if self._pick_target(f, busy | self.dead):
                        todo_faults.pop(0)
                        busy.add(f.target or "coordinator")
                        if f.kind == "kill" and f.restart is None:
                            self.dead.add(f.target)  # never a target again
                        self._fire(f, pending)
                time.sleep(0.05)  # the run's own pacing loop (faults and arrivals are due by world time)
            # Every accepted task must end: wait past the last delivery time + tolerance + the overdue grace.
            last_due = max((j.due for j in jobs), default=self.world_t)
            self.fleet.wait_for(lambda: self.world_t > last_due + 15.0 and self._all_ended(),
                                timeout=max(120.0, (last_due + 60.0 - self.world_t) / 2.0),
                                what="every accepted task in a terminal state")
        finally:
            for item in pending:  # never leave a process stopped
                if item[1] == "cont":
                    self.proc(item[2].target).signal(signal.SIGCONT)
                elif item[1] == "restore" and self.cutter is not None:
                    self.cutter.restore(item[2].target)
            stop.set()
            for _ in threads:
                q.put(None)
            for th in threads:
                th.join(10)
            self.write_logs()
        end_t = self.world_t
        st = self.fleet.status(timeout=10.0)
        record = dict(st.tasks) if st is not None else {}
        self.fleet.by_name["world"].stop()  # flushes the pose record
        journals = {rid: self._journal(rid) for rid in self.robots}
        poses = PoseRecord.load(self.record_path)
        byid = {j.id: j for j in jobs}
        verdict = check(byid, self.replies, record, journals, poses, self.omap, faults, end_t,
                        zombies=self.zombies(), history=self._history())
        verdict.unanswered_ids = [f"{t}: last try {self.tries.get(t, 'none')} (due {byid[t].due:.1f}; the "
                                  "client gives up 20 s before)" for t in verdict.unanswered_ids]
        self._dump(byid, record, faults, verdict, journals)
        return RunResult(c, byid, dict(self.replies), record, faults, verdict, time.monotonic() - wall0,
                         end_t - t_start, self.notes, t_start)

    def _dump(self, jobs, record, faults, verdict, journals) -> None:
        """Everything the checker saw, as JSON in the run's directory (for a person to look into a finding)."""
        from dataclasses import asdict

        from shared.wire import plain

        out = {"jobs": {k: asdict(j) for k, j in jobs.items()},
               "replies": {k: plain(r) for k, r in self.replies.items()},
               "record": {k: plain(r) for k, r in record.items()},
               "faults": [asdict(f) for f in faults], "verdict": asdict(verdict), "journals": journals}
        def keyed(o):  # JSON wants string keys
            if isinstance(o, dict):
                return {str(k): keyed(x) for k, x in o.items()}
            if isinstance(o, (list, tuple)):
                return [keyed(x) for x in o]
            return o

        (self.tmp / "chaos.json").write_text(json.dumps(keyed(out), indent=1, default=str))

    def write_logs(self) -> None:
        """Every process's output so far, one file each under logs/ in the run's directory."""
        d = self.tmp / "logs"
        d.mkdir(exist_ok=True)
        for c in [*self.retired, *self.fleet.children]:
            (d / f"{c.name}-{c.pid}.log").write_text("\n".join(c.lines) + "\n")

    def _history(self) -> dict[str, list[tuple[str, str | None, float]]]:
        """The ledger's history table: task id -> (state, robot, wall time) in order."""
        import sqlite3

        out: dict[str, list[tuple[str, str | None, float]]] = {}
        db = sqlite3.connect(f"file:{self.ledger}?mode=ro", uri=True)
        try:
            for tid, state, robot, wall in db.execute("SELECT id, state, robot, wall FROM history ORDER BY rowid"):
                out.setdefault(tid, []).append((state, robot, float(wall)))
        finally:
            db.close()
        return out

    def _all_ended(self) -> bool:
        st = self.fleet.status(timeout=3.0)
        if st is None:
            return False
        return all(st.tasks.get(tid) is None or st.tasks[tid].state in TERMINAL for tid in self.replies)

    def _journal(self, rid: str) -> list[dict]:
        path = self.tmp / f"{rid}.journal.jsonl"
        out = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    out.append(json.loads(line))
                except ValueError:
                    continue
        return out
