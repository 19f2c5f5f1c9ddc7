"""Fleet benchmark (issue 4): replan latency with real processes, and failure detection after kill -9.

    .venv/bin/python -m tests.bench.bench_fleet [--agents 5,10,20] [--tasks 50,200] [--samples 15]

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
Failure detection: `kill -9` of one agent -> the coordinator's `robot_failed` event (and SIGSTOP -> the
same event once the agent's 1 s lease runs out). Prints a markdown table.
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

    def __init__(self, endpoint: str, ns: str) -> None:
        from shared.bus.session import open_client
        from shared.keys import Keys
        from shared.msgs_fleet import AgentReport, Assignment, CostRows, FleetEvent, PlanRequest
        from shared.wire import WireError, decode

        self.keys = Keys(ns)
        self.s = open_client(endpoint)
        self.lock = threading.Lock()
        self.cv = threading.Condition(self.lock)
        self.requests: dict[int, float] = {}
        self.assignments: dict[int, float] = {}
        self.held: dict[int, dict[str, float]] = {}  # plan id -> robot -> when it reported holding it
        self.plan_events: dict[int, dict] = {}
        self.rows: dict[int, dict[str, tuple[float, float]]] = {}  # plan id -> robot -> (arrived, compute_ms)
        self.failed: dict[str, float] = {}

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
                    elif kind == "rows":
                        self.rows.setdefault(m.plan_id, {}).setdefault(m.robot, (now, m.compute_ms))
                    elif kind == "asg":
                        self.assignments.setdefault(m.plan_id, now)
                    elif kind == "rep" and m.kind == "state" and m.detail.startswith("plan "):
                        self.held.setdefault(m.plan_id, {}).setdefault(m.robot, now)
                    elif kind == "ev":
                        if m.kind == "plan" and "plan_id" in m.data and not m.data.get("error"):
                            self.plan_events[int(m.data["plan_id"])] = dict(m.data)
                        elif m.kind == "robot_failed" and m.robot:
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


def make_task(rng, omap, t_deliver: float, tid: str):
    from shared.msgs_fleet import SubmitTask

    picks = list(omap.station_points("pickup").values())
    packs = list(omap.station_points("packing").values())
    return SubmitTask(rng.choice(picks), rng.choice(packs), t_deliver, False, 2.0, 2.0, [], tid)


def open_count(st) -> int:
    return sum(1 for t in st.tasks.values() if t["state"] in ("accepted", "planned"))


def run_config(n_agents: int, task_counts: list[int], samples: int, rng, omap, out: list, det: list,
               echo: bool = False) -> None:

    ep = f"tcp/127.0.0.1:{free_port()}"
    ns = f"bench{n_agents}"
    procs: list[Child] = []
    bus = None
    try:
        procs.append(Child("router", python_module("deploy.router", "--listen", ep), echo=echo))
        procs[-1].wait_ready(20)
        bus = Bus(ep, ns)
        procs.append(Child("coordinator", python_module("coordinator.service", "--connect", ep, "--ns", ns,
                                                        "--no-world", "--ledger", ":memory:",
                                                        "--log-level", "WARNING", "--submit-timeout", "20"),
                           echo=echo))
        procs[-1].wait_ready(30)
        chargers = list(omap.station_points("charging").values())
        agents = []
        for i in range(n_agents):
            c = chargers[i % len(chargers)]
            a = Child(f"agent-a{i}", python_module("robot_agent.agent", "--id", f"a{i}", "--connect", ep, "--ns", ns,
                                                 "--no-world", "--pose", f"{c[0]},{c[1]}",
                                                 "--charger", f"{c[0]},{c[1]}"), echo=echo)
            agents.append(a)
            procs.append(a)
        for a in agents:
            a.wait_ready(60)
        ok = bus.wait(lambda: (st := bus.status()) is not None and
                      sum(1 for r in st.robots.values() if r.live) == n_agents, 30)
        if not ok:
            raise RuntimeError("agents did not all register")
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
            for _ in range(samples):
                seq += 1
                horizon += rng.uniform(8.0, 14.0)
                msg = make_task(rng, omap, horizon, f"s{seq}")
                with bus.cv:
                    before = max(bus.requests, default=0)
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
                if worst is None or totals[-1] > worst[0]:
                    worst = (totals[-1], reqs[-1], float(ev.get("rows_ms", float("nan"))), (last - asg_t) * 1e3,
                             ev.get("missing"), len(totals) - 1, got - pid, slow)
                rows.append(float(ev.get("rows_ms", float("nan"))))
                solves.append(float(ev.get("solve_ms", float("nan"))))
                pubs.append((last - asg_t) * 1e3)
            out.append({"agents": n_agents, "open": m_open, "n": len(totals), "total": totals, "rows": rows,
                        "solve": solves, "publish": pubs,
                        "request": reqs, "lost": lost})
            print(f"  N={n_agents} open={m_open}: {len(totals)} samples, p50 {pct(totals, 50):.0f} ms, "
                  f"p99 {pct(totals, 99):.0f} ms, {lost} lost", file=sys.stderr, flush=True)
            if worst is not None:
                print("    slowest: sample %d, total %.0f ms = request %.0f + rows %.0f + ... + publish->held %.0f; "
                      "missing %s; rounds discarded before it %d; last rows (robot, request->rows ms, its compute ms) %s"
                      % (worst[5], worst[0], worst[1], worst[2], worst[3], worst[4], worst[6], worst[7]),
                      file=sys.stderr,
                      flush=True)
        # failure detection: kill -9 one agent, SIGSTOP another
        victim = agents[0]
        t_kill = time.monotonic()
        os.kill(victim.pid, signal.SIGKILL)
        got = bus.wait(lambda: bus.failed.get("a0"), 5)
        det.append(("kill -9", n_agents, (got - t_kill) * 1e3 if got else float("nan")))
        frozen = agents[1]
        t_stop = time.monotonic()
        os.kill(frozen.pid, signal.SIGSTOP)
        got = bus.wait(lambda: bus.failed.get("a1"), 10)
        det.append(("SIGSTOP", n_agents, (got - t_stop) * 1e3 if got else float("nan")))
        os.kill(frozen.pid, signal.SIGCONT)
    finally:
        if bus is not None:
            bus.close()
        for p in reversed(procs):
            p.stop(grace=5.0)


def main(argv=None) -> int:
    from shared.maps import OccupancyMap, default_map_path

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="5,10,20")
    ap.add_argument("--tasks", default="50,200")
    ap.add_argument("--samples", type=int, default=15)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--echo", action="store_true")
    a = ap.parse_args(argv)
    rng = random.Random(a.seed)
    omap = OccupancyMap.load(default_map_path())
    out, det = [], []
    t0 = time.monotonic()
    for n in [int(x) for x in a.agents.split(",")]:
        run_config(n, [int(x) for x in a.tasks.split(",")], a.samples, rng, omap, out, det, a.echo)
    print(f"\n### Fleet replan latency (trigger -> every agent holds its new chain), {os.cpu_count()} CPUs\n")
    print("| agents | open tasks | samples | lost | total p50 ms | total p90 ms | total p99 ms | request p50 ms | "
          "rows p50 ms | solve p50 ms | publish->held p50 ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in out:
        print(f"| {r['agents']} | {r['open']} | {r['n']} | {r['lost']} | {pct(r['total'], 50):.1f} | "
              f"{pct(r['total'], 90):.1f} | {pct(r['total'], 99):.1f} | {pct(r['request'], 50):.1f} | "
              f"{pct(r['rows'], 50):.1f} | {pct(r['solve'], 50):.1f} | {pct(r['publish'], 50):.1f} |")
    print("\n### Failure detection (signal -> coordinator's robot_failed event)\n")
    print("| signal | agents | detection ms |")
    print("|---|---:|---:|")
    for kind, n, ms in det:
        print(f"| {kind} | {n} | {ms:.0f} |")
    print(f"\n(bench wall time {time.monotonic() - t0:.0f} s; targets: p99 <= 200 ms with 20 agents / 200 open "
          f"tasks, detection <= 2000 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
