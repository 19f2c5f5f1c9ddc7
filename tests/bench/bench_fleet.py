"""Fleet benchmark (issue 4): replan latency with real processes, and failure detection after kill -9.

    .venv/bin/python -m tests.bench.bench_fleet [--agents 20] [--large 50] [--tasks 50,200] [--samples 15]
        [--runs 5] [--bus legacy,tuned] [--diag FILE]

For each agent count N a router, a coordinator (--no-world: wall clock) and N agent processes
(--no-world: kinematic bodies, no sim2d) run on loopback. Tasks far in the future are submitted until
M are open (accepted, not started), then one more task is submitted per sample: that submission is the
replan trigger, and the sample ends when every agent has reported holding the resulting plan (each
agent publishes a `state` report when it applies an assignment). Split:
  rows    = the coordinator's row collection for that plan (its `plan` event: rows_ms)
  solve   = the coordinator's solve time (solve_ms)
  publish = assignment received on the bus -> the last agent holds its chain
  request = trigger sent -> the plan request seen on the bus (the submission's queue and round start)
  total   = trigger sent -> the last agent holds its chain
A sample whose plan request or chains do not all arrive within 10 s is not dropped silently: it is
counted in the `lost` column (and would be a latency of more than 10 s).
`--diag FILE` writes one JSON line per sample: the machine's TCP counters that moved during it (zero-window
advertisements, tail-loss probes, delayed ACKs, ...), CPU and run-queue wait per process group and per
thread name (Zenoh's rx-/tx-/app- pools; /proc/<pid>/task/*/schedstat), the rows' arrival times, and an
`ss -tmnio` of the router's sockets for a sample still open after 200 ms (how issue 14's stall was found).
Failure detection: `kill -9` of one agent -> the coordinator's `robot_unreachable` event, its first word
that the robot is out (or `robot_failed`, whichever comes first; docs/design.md section 4: unreachable
is not dead), and SIGSTOP -> the same event once the agent's 1 s lease runs out. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import sys
import threading
import time

from deploy.process import Child, free_port, python_module


def pct(xs, p):
    if not xs:
        return float("nan")
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, int(round(p / 100 * (len(xs) - 1)))))
    return xs[k]


class Bus:
    """The benchmark's own client: records when plan requests, assignments, reports and events arrive."""

    def __init__(self, endpoint: str, ns: str, auth: str | None = None) -> None:
        from shared.bus.session import open_client
        from shared.keys import Keys
        from shared.msgs_fleet import AgentReport, Assignment, CostRows, FleetEvent, PlanRequest
        from shared.wire import WireError, decode

        self.keys = Keys(ns)
        self.s = open_client(endpoint, auth=auth)
        self.lock = threading.Lock()
        self.cv = threading.Condition(self.lock)
        self.requests: dict[int, float] = {}
        self.assignments: dict[int, float] = {}
        self.held: dict[int, dict[str, float]] = {}  # plan id -> robot -> when it reported holding it
        self.plan_events: dict[int, dict] = {}
        self.rows: dict[int, dict[str, tuple[float, float]]] = {}  # plan id -> robot -> (arrived, compute_ms)
        self.failed: dict[str, float] = {}
        from shared.bus.seq import SeqGaps
        self.row_seq = SeqGaps()  # rows messages lost on the bus on their way to this client
        self.row_bytes = self.row_msgs = 0
        self.request_bytes: dict[int, int] = {}

        def on(kind, types):
            def cb(sample):
                now = time.monotonic()
                try:
                    m = decode(sample.payload.to_bytes(), *types)
                except WireError:
                    return
                with self.cv:
                    if kind == "req" and isinstance(m, PlanRequest):
                        self.requests.setdefault(m.plan_id, now)
                        self.request_bytes[m.plan_id] = len(sample.payload)
                    elif kind == "rows":
                        self.rows.setdefault(m.plan_id, {}).setdefault(m.robot, (now, m.compute_ms))
                        self.row_seq.see(m.robot, m.seq)
                        self.row_bytes += len(sample.payload)
                        self.row_msgs += 1
                    elif kind == "asg":
                        self.assignments.setdefault(m.plan_id, now)
                    elif kind == "rep" and m.kind == "state" and m.detail.startswith("plan "):
                        self.held.setdefault(m.plan_id, {}).setdefault(m.robot, now)
                    elif kind == "ev":
                        if m.kind == "plan" and "plan_id" in m.data and not m.data.get("error"):
                            self.plan_events[int(m.data["plan_id"])] = dict(m.data)
                        elif m.kind in ("robot_unreachable", "robot_failed") and m.robot:  # the first one
                            self.failed.setdefault(m.robot, now)
                    self.cv.notify_all()
            return cb

        from shared.msgs_fleet import Hello

        self.decl = [
            self.s.declare_subscriber(self.keys.plan_request, on("req", (PlanRequest, Hello))),
            self.s.declare_subscriber(self.keys.assignment, on("asg", (Assignment,))),
            self.s.declare_subscriber(self.keys.plan_rows_all, on("rows", (CostRows,))),
            self.s.declare_subscriber(self.keys.agent_report_all, on("rep", (AgentReport,))),
            self.s.declare_subscriber(self.keys.events, on("ev", (FleetEvent,))),
        ]

    def wait(self, pred, timeout: float):
        deadline = time.monotonic() + timeout
        with self.cv:
            while True:
                v = pred()
                if v:
                    return v
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cv.wait(left)

    def submit(self, msg, timeout: float = 10.0):
        from shared.msgs_fleet import SubmitReply
        from shared.wire import decode, encode

        for r in self.s.get(self.keys.tasks, payload=encode(msg), timeout=timeout):
            if r.ok is not None:
                return decode(r.ok.payload.to_bytes(), SubmitReply)
        return None

    def status(self):
        from shared.msgs_fleet import StatusQuery, StatusReply
        from shared.wire import decode, encode

        for r in self.s.get(self.keys.status, payload=encode(StatusQuery()), timeout=5.0):
            if r.ok is not None:
                return decode(r.ok.payload.to_bytes(), StatusReply)
        return None

    def close(self):
        self.decl.clear()
        self.s.close()


# the TCP counters that tell a stall in the kernel from one in a process: retransmissions and tail-loss
# probes, zero-window advertisements (a receiver that does not read), receive-queue pruning and drops, and
# delayed ACKs
TCP_KEYS = ("RetransSegs", "TCPTimeouts", "TCPLossProbes", "TCPToZeroWindowAdv", "TCPFromZeroWindowAdv",
            "TCPWantZeroWindowAdv", "TCPZeroWindowDrop", "DelayedACKs", "TCPRcvQDrop", "PruneCalled",
            "TCPBacklogDrop", "TCPSpuriousRtxHostQueues", "TCPLossProbeRecovery", "TCPDSACKRecv")


def tcp_delta(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    """The counters that moved from `a` to `b`."""
    return {k: b[k] - a.get(k, 0) for k in b if b[k] != a.get(k, 0)}


def ss_snapshot(port: int) -> str:
    """`ss -tmni` of the sockets to and from the router's port (Linux; empty elsewhere)."""
    import subprocess

    try:
        return subprocess.run(["ss", "-tmnio", "state", "established", f"( sport = :{port} or dport = :{port} )"],
                              capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def sched(pids: dict[str, list[int]], threads: bool = True) -> dict[str, tuple[float, float]]:
    """Per group of processes: (CPU seconds run, seconds waited runnable on a run queue) so far, summed over
    their threads (/proc/<pid>/task/*/schedstat; Linux), also per group and thread name ("agents:rx-") with
    `threads`, and the machine's busy and idle CPU seconds ("machine")."""
    out: dict[str, tuple[float, float]] = {}
    for name, ps in pids.items():
        run = wait = 0.0
        for pid in ps:
            try:
                for t in os.listdir(f"/proc/{pid}/task"):
                    a, b, _ = open(f"/proc/{pid}/task/{t}/schedstat").read().split()
                    run += int(a) / 1e9
                    wait += int(b) / 1e9
                    if threads:  # and per thread name (Zenoh's pools are app-N, rx-N, tx-N, ...)
                        comm = open(f"/proc/{pid}/task/{t}/comm").read().strip()
                        comm = comm.rstrip("0123456789")
                        r0, w0 = out.get(f"{name}:{comm}", (0.0, 0.0))
                        out[f"{name}:{comm}"] = (r0 + int(a) / 1e9, w0 + int(b) / 1e9)
            except (OSError, ValueError):
                continue
        out[name] = (run, wait)
    try:
        f = [int(x) / os.sysconf("SC_CLK_TCK") for x in open("/proc/stat").readline().split()[1:]]
        out["machine"] = (sum(f) - f[3] - f[4], f[3] + f[4])  # (busy, idle + iowait)
    except (OSError, ValueError):
        pass
    return out


def tcp_counters() -> dict[str, int]:
    """The machine's TCP retransmission counters (Linux /proc/net; empty elsewhere). Machine-wide: other
    jobs on the machine add to them, so they are a hint, not a count of this bench's own segments."""
    out: dict[str, int] = {}
    try:
        for f in ("/proc/net/netstat", "/proc/net/snmp"):
            lines = open(f).read().splitlines()
            for a, b in zip(lines[::2], lines[1::2]):
                for k, v in zip(a.split()[1:], b.split()[1:]):
                    if k in TCP_KEYS:
                        out[k] = int(v)
    except OSError:
        pass
    return out


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds so far of a process and of its live descendants (the coordinator's background
    solver, coordinator/refresh.py, is its child): Linux /proc; nan elsewhere."""
    try:
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        own = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")
    kids: list[int] = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as fh:
                kids += [int(x) for x in fh.read().split()]
    except OSError:
        pass
    return own + sum(c for c in map(cpu_seconds, kids) if c == c)


def make_task(rng, omap, t_deliver: float, tid: str):
    from shared.msgs_fleet import SubmitTask

    picks = list(omap.station_points("pickup").values())
    packs = list(omap.station_points("packing").values())
    return SubmitTask(rng.choice(picks), rng.choice(packs), t_deliver, False, 2.0, 2.0, [], tid)


def open_count(st) -> int:
    return sum(1 for t in st.tasks.values() if t.state in ("accepted", "planned"))


def run_config(n_agents: int, task_counts: list[int], samples: int, rng, omap, out: list, det: list,
               echo: bool = False, profile: str = "tuned", run: int = 0, secure=None,
               attach=None, diag: str | None = None) -> None:
    """One fleet of `n_agents`: replan samples per open-task count into `out`, failure detection into `det`.

    `secure`: None for an open bus, else a callable (endpoint, ns, robot ids) -> (endpoint, router argv
    extra, user -> client argv extra, the bench client's auth file) that writes the fleet's secrets
    (tests/bench/bench_security.py).

    `attach(endpoint, ns)`: None, or a context manager entered once the agents have registered and left before
    the fleet stops (tests/bench/bench_dashboard.py runs a dashboard with a live page in it, so the same
    measurement runs with and without one)."""
    import contextlib

    env = {"JF_BUS_PROFILE": profile}
    attached = contextlib.ExitStack()

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    ns = f"bench{n_agents}"
    router_args: list[str] = []
    auth = (lambda user: [])
    bus_auth = None
    if secure is not None:
        ep, router_args, auth, bus_auth = secure(ep, ns, [f"a{i}" for i in range(n_agents)])
    procs: list[Child] = []
    bus = None
    try:
        procs.append(Child("router", python_module("deploy.router", "--listen", ep, *router_args), env=env,
                           echo=echo))
        procs[-1].wait_ready(20)
        saved = os.environ.get("JF_BUS_PROFILE")
        os.environ["JF_BUS_PROFILE"] = profile  # the bench's own client runs the same profile as the fleet
        try:
            bus = Bus(ep, ns, bus_auth)
        finally:
            if saved is None:
                os.environ.pop("JF_BUS_PROFILE", None)
            else:
                os.environ["JF_BUS_PROFILE"] = saved
        procs.append(Child("coordinator", python_module("coordinator.service", "--connect", ep, "--ns", ns,
                                                        *auth("coordinator"),
                                                        "--no-world", "--ledger", ":memory:",
                                                        "--log-level", "WARNING", "--submit-timeout", "20"),
                           env=env, echo=echo))
        coord_pid = procs[-1].pid
        procs[-1].wait_ready(30)
        chargers = list(omap.station_points("charging").values())
        agents = []
        for i in range(n_agents):
            c = chargers[i % len(chargers)]
            a = Child(f"agent-a{i}", python_module("robot_agent.agent", "--id", f"a{i}", "--connect", ep, "--ns", ns,
                                                 *auth(f"a{i}"),
                                                 "--no-world", "--pose", f"{c[0]},{c[1]}",
                                                 "--charger", f"{c[0]},{c[1]}"), env=env, echo=echo)
            agents.append(a)
            procs.append(a)
        for a in agents:
            a.wait_ready(180)  # 50 agents starting on 2 cores shared with other jobs take a while
        ok = bus.wait(lambda: (st := bus.status()) is not None and
                      sum(1 for r in st.robots.values() if r.live) == n_agents, 30)
        if not ok:
            raise RuntimeError("agents did not all register")
        if attach is not None:
            attached.enter_context(attach(ep, ns))
        groups = {"router": [procs[0].pid], "coordinator": [coord_pid], "agents": [a.pid for a in agents],
                  "bench": [os.getpid()]}
        t0 = time.time()
        seq = 0
        horizon = t0 + 120.0
        for m in task_counts:
            # fill up to m open tasks, in small concurrent batches (each batch is decided by one plan)
            while True:
                st = bus.status()
                have = open_count(st)
                if have >= m:
                    break
                need = min(10, m - have)
                threads = []
                for _ in range(need):
                    seq += 1
                    horizon += rng.uniform(8.0, 14.0)
                    msg = make_task(rng, omap, horizon, f"f{seq}")
                    th = threading.Thread(target=bus.submit, args=(msg, 30.0), daemon=True)
                    th.start()
                    threads.append(th)
                for th in threads:
                    th.join(35)
            st = bus.status()
            m_open = open_count(st)
            totals, rows, solves, pubs, reqs, lost, worst = [], [], [], [], [], 0, None
            missing_rows = 0
            slow_tcp: list[dict[str, int]] = []  # TCP counter deltas during samples over 150 ms, and the others
            fast_tcp: list[dict[str, int]] = []
            slow_share: list[float] = []  # per sample over 150 ms: the fleet's CPU / the machine's busy CPU
            with bus.lock:
                rounds0, seq_lost0, rb0, rm0 = len(bus.plan_events), bus.row_seq.lost, bus.row_bytes, bus.row_msgs
            tcp0, cpu0, wall0 = tcp_counters(), cpu_seconds(coord_pid), time.monotonic()
            load0 = os.getloadavg()[0]
            for _ in range(samples):
                seq += 1
                horizon += rng.uniform(8.0, 14.0)
                msg = make_task(rng, omap, horizon, f"s{seq}")
                with bus.cv:
                    before = max(bus.requests, default=0)
                tcp_s = tcp_counters()
                sch_s = sched(groups, threads=diag is not None)
                snap: list[str] = []
                done = threading.Event()
                if diag is not None:  # an `ss` snapshot of the router's sockets if the sample is still open at 200 ms
                    def _snap():
                        if not done.wait(0.2):
                            snap.append(ss_snapshot(port))
                    threading.Thread(target=_snap, daemon=True).start()
                t_trig = time.monotonic()
                th = threading.Thread(target=bus.submit, args=(msg, 30.0), daemon=True)
                th.start()
                pid = bus.wait(lambda: next((p for p, t in sorted(bus.requests.items())
                                             if p > before and t >= t_trig), None), 10)
                if pid is None:
                    th.join(30)
                    lost += 1
                    continue
                live = n_agents

                def held_by_all():  # the first plan from this request on that every agent holds (a round
                    # discarded because a task started meanwhile is followed by another: that one counts)
                    return next((p for p in sorted(bus.plan_events) if p >= pid and
                                 len(bus.held.get(p, {})) >= live), None)

                got = bus.wait(held_by_all, 10)
                th.join(30)
                if not got:
                    lost += 1
                    continue
                with bus.lock:
                    last = max(bus.held[got].values())
                    asg_t = bus.assignments.get(got, last)
                    ev = bus.plan_events[got]
                    reqs.append((bus.requests[pid] - t_trig) * 1e3)
                    rws = bus.rows.get(got, {})
                    slow = max(rws.items(), key=lambda kv: kv[1][0], default=None)
                    slow = (slow[0], (slow[1][0] - bus.requests[got]) * 1e3, slow[1][1]) if slow else None
                totals.append((last - t_trig) * 1e3)
                done.set()
                tcp_d = tcp_delta(tcp_s, tcp_counters())
                sch_e = sched(groups, threads=diag is not None)
                sch_d = {k: (round(sch_e[k][0] - v[0], 3), round(sch_e[k][1] - v[1], 3)) for k, v in sch_s.items()
                         if k in sch_e}
                (slow_tcp if totals[-1] > 150 else fast_tcp).append(tcp_d)
                fleet_cpu = sum(sch_d[g][0] for g in groups if g in sch_d)  # < 0 if a thread exited meanwhile
                if totals[-1] > 150 and sch_d.get("machine", (0.0, 0.0))[0] > 0 and fleet_cpu >= 0:  # whose CPU?
                    slow_share.append(min(1.0, fleet_cpu / sch_d["machine"][0]))
                if diag is not None:
                    import json
                    with open(diag, "a") as f:
                        f.write(json.dumps({"profile": profile, "run": run, "open": m_open, "sample": len(totals) - 1,
                                            "total_ms": round(totals[-1], 1), "tcp": tcp_d,
                                            "rows_ms": ev.get("rows_ms"), "missing": ev.get("missing"),
                                            "slow_rows": slow, "plan": got, "t_trig": t_trig,
                                            "t_req": bus.requests.get(got), "sched": sch_d,
                                            "rows_at": {r: v[0] for r, v in bus.rows.get(got, {}).items()},
                                            "ss": snap[0] if snap else ""}) + "\n")
                if worst is None or totals[-1] > worst[0]:
                    worst = (totals[-1], reqs[-1], float(ev.get("rows_ms", float("nan"))), (last - asg_t) * 1e3,
                             ev.get("missing"), len(totals) - 1, got - pid, slow)
                missing_rows += len(ev.get("missing") or [])
                rows.append(float(ev.get("rows_ms", float("nan"))))
                solves.append(float(ev.get("solve_ms", float("nan"))))
                pubs.append((last - asg_t) * 1e3)
            tcp1, cpu1, wall1 = tcp_counters(), cpu_seconds(coord_pid), time.monotonic()
            with bus.lock:
                n_rounds = len(bus.plan_events) - rounds0
                seq_lost = bus.row_seq.lost - seq_lost0
                rbytes, rmsgs = bus.row_bytes - rb0, bus.row_msgs - rm0
                req_bytes = [b for p, b in bus.request_bytes.items() if p in bus.plan_events][-max(n_rounds, 1):]
            out.append({"agents": n_agents, "open": m_open, "n": len(totals), "total": totals, "rows": rows,
                        "solve": solves, "publish": pubs, "profile": profile, "run": run,
                        "request": reqs, "lost": lost, "missing_rows": missing_rows, "seq_lost": seq_lost,
                        "retrans": {k: tcp1.get(k, 0) - tcp0.get(k, 0) for k in tcp1},
                        "rounds": n_rounds, "cpu_round_ms": (cpu1 - cpu0) * 1e3 / max(n_rounds, 1),
                        "coord_cpu_share": (cpu1 - cpu0) / max(wall1 - wall0, 1e-9),
                        "row_bytes_round": rbytes / max(n_rounds, 1),
                        "request_bytes": sum(req_bytes) / max(len(req_bytes), 1), "wall_s": wall1 - wall0,
                        "row_msgs_round": rmsgs / max(n_rounds, 1), "slow_tcp": slow_tcp, "fast_tcp": fast_tcp,
                        "load": (load0, os.getloadavg()[0]), "slow_share": slow_share})
            print(f"  [{profile} run {run}] N={n_agents} open={m_open}: {len(totals)} samples, p50 "
                  f"{pct(totals, 50):.0f} ms, p99 {pct(totals, 99):.0f} ms, load {load0:.1f}-{os.getloadavg()[0]:.1f}, "
                  f"{lost} lost, {missing_rows} rows missing "
                  f"at the deadline, {seq_lost} rows lost on the bus, coordinator {out[-1]['cpu_round_ms']:.1f} ms "
                  f"CPU/round, tcp {out[-1]['retrans']}", file=sys.stderr, flush=True)
            if worst is not None:
                print(f"    slowest: sample {worst[5]}, total {worst[0]:.0f} ms = request {worst[1]:.0f} + rows "
                      f"{worst[2]:.0f} + ... + publish->held {worst[3]:.0f}; missing {worst[4]}; rounds discarded "
                      f"before it {worst[6]}; last rows (robot, request->rows ms, its compute ms) {worst[7]}",
                      file=sys.stderr,
                      flush=True)
            if slow_tcp:
                print(f"    TCP counters per sample over 150 ms: {_mean_counters(slow_tcp)}; per other sample: "
                      f"{_mean_counters(fast_tcp)}", file=sys.stderr, flush=True)
        # failure detection: kill -9 one agent, SIGSTOP another
        victim = agents[0]
        t_kill = time.monotonic()
        os.kill(victim.pid, signal.SIGKILL)
        got = bus.wait(lambda: bus.failed.get("a0"), 5)
        det.append(("kill -9", n_agents, profile, (got - t_kill) * 1e3 if got else float("nan")))
        frozen = agents[1]
        t_stop = time.monotonic()
        os.kill(frozen.pid, signal.SIGSTOP)
        got = bus.wait(lambda: bus.failed.get("a1"), 10)
        det.append(("SIGSTOP", n_agents, profile, (got - t_stop) * 1e3 if got else float("nan")))
        os.kill(frozen.pid, signal.SIGCONT)
    finally:
        attached.close()
        if bus is not None:
            bus.close()
        for p in reversed(procs):
            p.stop(grace=5.0)


def _mean_counters(ds: list[dict[str, int]]) -> dict[str, float]:
    keys = sorted({k for d in ds for k in d})
    return {k: round(sum(d.get(k, 0) for d in ds) / max(len(ds), 1), 1) for k in keys}


def _loads(rs) -> str:
    """The 1-minute load average at the start and the end of each run's samples."""
    return ", ".join(f"{a:.0f}-{b:.0f}" for a, b in (r["load"] for r in rs))


def _shares(rs) -> str:
    """How many samples took over 150 ms, and the range of the fleet's share of the machine's busy CPU
    during them: a low share means other jobs on the machine had the cores."""
    xs = sorted(x for r in rs for x in r["slow_share"])
    return f"{len(xs)}: {xs[0] * 100:.0f}-{xs[-1] * 100:.0f} %" if xs else "0"


def _runs_p99(rs) -> str:
    return ", ".join(f"{pct(r['total'], 99):.0f}" for r in rs)


def _group(out, **kw):
    return [r for r in out if all(r[k] == v for k, v in kw.items())]


def _fit(xs, ys):
    """Least-squares line y = a + b x through the measured points (one point: through the origin)."""
    if len(set(xs)) < 2:
        return 0.0, (ys[0] / xs[0] if xs and xs[0] else 0.0)
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    return my - b * mx, b


def projection(out, profile: str, n_target: int = 500) -> list[str]:
    """Markdown lines: per-agent and per-round costs measured here, extrapolated linearly to n_target robots."""
    lines = [f"\n### Projection to a {n_target}-robot fleet (from the `{profile}` rows above)\n",
             "Linear fits over the agent counts measured in this run, per open-task count: bytes of cost rows per "
             "round, plan request size, and the coordinator's CPU per round (all its work for a round: rows "
             "intake, solve, verification, publishing, and its background full solve; `/proc/<pid>/stat` of it and "
             "its child). One round per arrival; rates are "
             "given at 1 arrival per second.\n",
             "| open tasks | measured at agents | rows per round (msgs) | row bytes per round | request bytes | "
             f"coordinator CPU ms/round | at {n_target}: row bytes/round | request fan-out bytes/round | "
             f"coordinator CPU ms/round | rounds/s one core sustains |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    worst = None
    for m_open in sorted({r["open"] for r in _group(out, profile=profile)}):
        rs = [r for r in _group(out, profile=profile) if r["open"] == m_open and r["rounds"]]
        if not rs:
            continue
        ns = [r["agents"] for r in rs]
        a_b, b_b = _fit(ns, [r["row_bytes_round"] for r in rs])
        a_q, b_q = _fit(ns, [r["request_bytes"] for r in rs])
        a_c, b_c = _fit(ns, [r["cpu_round_ms"] for r in rs])
        bytes_n = a_b + b_b * n_target
        req_n = a_q + b_q * n_target
        cpu_n = a_c + b_c * n_target
        sustain = 1000.0 / cpu_n if cpu_n > 0 else float("inf")
        worst = (m_open, cpu_n, sustain, req_n * n_target, bytes_n)
        lines.append(f"| {m_open} | {sorted(set(ns))} | {sum(r['row_msgs_round'] for r in rs) / len(rs):.0f} | "
                     f"{sum(r['row_bytes_round'] for r in rs) / len(rs) / 1e3:.0f} kB | "
                     f"{sum(r['request_bytes'] for r in rs) / len(rs) / 1e3:.1f} kB | "
                     f"{sum(r['cpu_round_ms'] for r in rs) / len(rs):.1f} | {bytes_n / 1e6:.2f} MB | "
                     f"{req_n * n_target / 1e6:.1f} MB | {cpu_n:.0f} | {sustain:.1f} |")
    if worst:
        m_open, cpu_n, sustain, fan, rows_b = worst
        lines.append(
            f"\nAt {n_target} robots and {m_open} open tasks, one round costs the coordinator about {cpu_n:.0f} ms of "
            f"CPU (so one core sustains {sustain:.1f} rounds/s), the router sends each robot the whole plan request "
            f"({fan / 1e6:.1f} MB per round in all, {fan * 8 / 1e9:.2f} Gbit/s at one round per second) and receives "
            f"{n_target} rows messages ({rows_b / 1e6:.2f} MB). What saturates first is the part whose cost grows with "
            "robots x tasks: the request fan-out (every robot receives every open task and every robot's availability) "
            "and the coordinator's per-round CPU; both are linear extrapolations from at most 50 agents on a 2-core "
            "machine shared with other jobs, so read them as orders of magnitude. The remedy for the fan-out is a "
            "delta request (only what changed since the last round) or per-robot candidate subsets.")
    return lines


def main(argv=None) -> int:
    from shared.bus.qos import PROFILES
    from shared.maps import OccupancyMap, default_map_path

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="20", help="agent counts compared across bus profiles (default 20)")
    ap.add_argument("--large", default="50", help="agent counts run once, with the last --bus profile, for "
                                                   "fleet size (default 50; empty: none)")
    ap.add_argument("--tasks", default="50,200")
    ap.add_argument("--samples", type=int, default=15)
    ap.add_argument("--runs", type=int, default=5, help="runs of each profile at --agents (default 5)")
    ap.add_argument("--bus", default="legacy,tuned",
                    help="bus profiles to compare side by side, interleaved run by run (shared/bus/qos.py; "
                         "default legacy,tuned)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--echo", action="store_true")
    ap.add_argument("--diag", metavar="FILE", default=None,
                    help="append one JSON line per sample to FILE: its TCP counter deltas (/proc/net/netstat, "
                         "machine-wide), CPU and run-queue wait per process and Zenoh thread pool, and, for a "
                         "sample still open after 200 ms, `ss -tmnio` of the router's sockets")
    a = ap.parse_args(argv)
    profiles = [p.strip() for p in a.bus.split(",") if p.strip()]
    bad = [p for p in profiles if p not in PROFILES]
    if bad:
        ap.error(f"--bus: unknown profile(s) {', '.join(bad)}; known: {', '.join(PROFILES)}")
    omap = OccupancyMap.load(default_map_path())
    tasks = [int(x) for x in a.tasks.split(",")]
    out, det = [], []
    t0 = time.monotonic()
    for n in [int(x) for x in a.agents.split(",") if x]:
        for run in range(a.runs):
            for prof in profiles:  # interleaved: both profiles see the same machine load, run by run
                run_config(n, tasks, a.samples, random.Random(a.seed), omap, out, det, a.echo, prof, run,
                           diag=a.diag)
    not_run = []
    for n in [int(x) for x in a.large.split(",") if x]:  # fleet size: the last profile, once
        try:
            run_config(n, tasks, a.samples, random.Random(a.seed), omap, out, det, a.echo, profiles[-1], 0)
        except (TimeoutError, RuntimeError) as e:  # a fleet that did not start: said in the table, not lost
            not_run.append(f"{n} agents: not measured, the fleet did not start ({str(e).splitlines()[0][:200]})")
            print(f"  {not_run[-1]}", file=sys.stderr, flush=True)
    print(f"\n### Fleet replan latency (trigger -> every agent holds its new chain), {os.cpu_count()} CPUs\n")
    print("Bus profiles side by side in this one run (`JF_BUS_PROFILE`, shared/bus/qos.py): `legacy` = Zenoh's "
          "defaults (DATA, DROP, six runtime threads per process, shared memory on), `tuned` = the per-role table "
          "(commands and state ahead of plan messages ahead of rows; BLOCK for plan messages, rows and reports; "
          "fewer runtime threads; shared memory off: why, in docs/bus-stall.md). "
          "Runs are interleaved (legacy, tuned, legacy, ...), same task stream (seed) in each. `rows missing` = "
          "agents whose rows were not in by the coordinator's 500 ms row deadline (its plan events); `rows lost on "
          "the bus` = gaps in the agents' rows sequence numbers (CostRows.seq) as this bench receives them; TCP "
          "retransmits are machine-wide (/proc/net/snmp), other jobs included. The machine is shared: the load "
          "average (1 min) at the start and end of each run's samples, and for the samples over 150 ms the "
          "fleet's processes' share (router, coordinator, agents, this bench) of all the CPU the machine spent "
          "meanwhile (/proc/<pid>/task/*/schedstat against /proc/stat), show how much of a tail is other jobs'.\n")
    print("| agents | open tasks | bus | runs | samples | lost samples | rows missing | rows lost on the bus | "
          "total p50 ms | total p90 ms | total p99 ms | p99 of each run ms | request p50 ms | rows p50 ms | "
          "solve p50 ms | publish->held p50 ms | coordinator CPU ms/round | TCP retransmits | "
          "load average of each run | samples > 150 ms: the fleet's share of the busy CPU |")
    print("|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---|---|")
    keys = sorted({(r["agents"], r["open"], r["profile"]) for r in out},
                  key=lambda k: (k[0], k[1], profiles.index(k[2])))
    for n, m, prof in keys:
        rs = [r for r in out if (r["agents"], r["profile"]) == (n, prof) and r["open"] == m]
        cat = {k: [x for r in rs for x in r[k]] for k in ("total", "request", "rows", "solve", "publish")}
        print(f"| {n} | {m} | {prof} | {len(rs)} | {sum(r['n'] for r in rs)} | {sum(r['lost'] for r in rs)} | "
              f"{sum(r['missing_rows'] for r in rs)} | {sum(r['seq_lost'] for r in rs)} | "
              f"{pct(cat['total'], 50):.1f} | "
              f"{pct(cat['total'], 90):.1f} | {pct(cat['total'], 99):.1f} | {_runs_p99(rs)} | "
              f"{pct(cat['request'], 50):.1f} | {pct(cat['rows'], 50):.1f} | {pct(cat['solve'], 50):.1f} | "
              f"{pct(cat['publish'], 50):.1f} | {sum(r['cpu_round_ms'] for r in rs) / len(rs):.1f} | "
              f"{sum(r['retrans'].get('RetransSegs', 0) for r in rs)} | "
              f"{_loads(rs)} | {_shares(rs)} |")
    for line in not_run:
        print(f"\n{line}")
    verdicts = []
    for prof in profiles:
        for n in [int(x) for x in a.agents.split(",") if x]:
            rs = _group(out, profile=prof, agents=n)
            ok = bool(rs) and all(pct(r["total"], 99) <= 150 and r["lost"] == 0 and r["missing_rows"] == 0
                                  and r["seq_lost"] == 0 for r in rs)
            verdicts.append(f"{prof} at {n} agents: {'met' if ok else 'missed'}")
    print("\nTarget (issue 14): every run p99 <= 150 ms and zero lost rows, at both task counts: " +
          "; ".join(verdicts) + ".")
    for line in projection(out, profiles[-1]):
        print(line)
    print("\n### Failure detection (signal -> coordinator's robot_unreachable event)\n")
    print("| signal | agents | bus | detection ms |")
    print("|---|---:|---|---:|")
    for kind, n, prof, ms in det:
        print(f"| {kind} | {n} | {prof} | {ms:.0f} |")
    print(f"\n(bench wall time {time.monotonic() - t0:.0f} s; detection target <= 2000 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
