"""Dashboard benchmark (issue 13): staleness of the page, and the dashboard's cost to the fleet.

    .venv/bin/python -m tests.bench.bench_dashboard [--agents 20] [--tasks 50] [--samples 15] [--runs 3]

Both come from the same interleaved runs of tests/bench/bench_fleet.py's `run_config` (a router, a
coordinator and N world-less agents on loopback; tasks far in the future are filled up to M open, then one
more task per sample triggers a replan, timed until every agent holds its chain). Each run is done twice in a
row, same task stream (seed): once with no dashboard, once with `jitfleet dashboard` running and a page of it
open and live in the system's Chromium (Playwright, headless) for the whole measurement.

Cost: replan latency (bench_fleet's `total`: trigger -> the last agent holds its new chain) with and without
the dashboard, p50/p90/p99 and their ratios (with / without), and the coordinator's CPU per round.

Staleness, in the "with" runs: every fleet event the bench's own bus client receives while the page is live is
paired with the moment the page showed it in its event feed (`window.seenLog`: Date.now() when app.js's
addEvent ran), matched on (kind, task, robot, fleet time), and timed from the event's own stamp: its fleet time
`t`, which without a world is the coordinator's wall clock when it made the event (so the coordinator's own
publishing delay counts). Chromium's Date.now() is put on the bench's clock by an NTP-style offset (the
quickest of 15 page.evaluate round trips, at the start and the end of each run). Split: made -> dashboard
server (its own receipt stamp, `wall`) and server -> shown in the page. An event the bench saw that the page
never showed is counted as `not shown` (never dropped silently). Target: p99 <= 1 s with 20 robots.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import shutil
import sys
import threading
import time

from deploy.process import Child, free_port, python_module
from tests.bench.bench_fleet import pct, run_config

CHROMIUM = os.environ.get("JITFLEET_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


class EventClock:
    """The bench's own client of the fleet's events: when (wall) each one arrived, keyed as the page keys it."""

    def __init__(self, endpoint: str, ns: str) -> None:
        from shared.bus.session import open_client
        from shared.keys import Keys
        from shared.msgs_fleet import FleetEvent
        from shared.wire import WireError, decode

        self.lock = threading.Lock()
        self.got: list[tuple[float, tuple[str, str, str, float]]] = []
        self.s = open_client(endpoint)

        def on(sample) -> None:
            now = time.time()
            try:
                ev = decode(sample.payload.to_bytes(), FleetEvent)
            except WireError:
                return
            with self.lock:
                self.got.append((now, (ev.kind.value, ev.task or "", ev.robot or "", float(ev.t))))

        self.decl = [self.s.declare_subscriber(Keys(ns).events, on)]

    def since(self, t0: float, t1: float) -> list[tuple[float, tuple[str, str, str, float]]]:
        with self.lock:
            return [g for g in self.got if t0 <= g[0] <= t1]

    def close(self) -> None:
        self.decl.clear()
        self.s.close()


def pair(sent: list[tuple[float, tuple]], shown: list[list]) -> tuple[list[float], list[float], list[float], int]:
    """Match each event the bench received with the page's first showing of it (same key, in order). Times are
    measured from the event's own stamp `t`: the coordinator's clock when it made the event, which without a
    world (`--no-world`) is wall time (shared/clock.py WallClock: time.time() at its start + monotonic).
    Returns (made -> shown ms, made -> dashboard server's receipt ms, server's receipt -> shown ms, not shown)."""
    pending: dict[tuple, list[tuple[float, float]]] = {}
    for kind, task, robot, t, server_ms, shown_ms in shown:
        pending.setdefault((kind, task, robot, float(t)), []).append((server_ms / 1e3, shown_ms / 1e3))
    total, bus, page, missing = [], [], [], 0
    for _wall, key in sent:
        q = pending.get(key)
        if not q:
            missing += 1
            continue
        server, seen = q.pop(0)
        made = key[3]
        total.append((seen - made) * 1e3)
        bus.append((server - made) * 1e3)
        page.append((seen - server) * 1e3)
    return total, bus, page, missing


def clock_offset(page, tries: int = 15) -> tuple[float, float]:
    """(page's Date.now() - this process's time.time(), its uncertainty), seconds: the NTP way, from the
    quickest of `tries` round trips. The two clocks need not agree."""
    best = None
    for _ in range(tries):
        t0 = time.time()
        js = page.evaluate("() => Date.now()") / 1e3
        t1 = time.time()
        if best is None or t1 - t0 < best[1] * 2:
            best = (js - (t0 + t1) / 2, (t1 - t0) / 2)
    assert best is not None
    return best


class LivePage:
    """`attach` for run_config: a dashboard process and a live page of it in Chromium, plus the event clock."""

    def __init__(self, browser, stale: list[dict], profile: str, echo: bool = False) -> None:
        self.browser, self.stale, self.profile, self.echo = browser, stale, profile, echo

    @contextlib.contextmanager
    def __call__(self, endpoint: str, ns: str):
        port = free_port()
        dash = Child("dashboard", python_module("deploy.dashboard.server", "--connect", endpoint, "--ns", ns,
                                                "--listen", f"127.0.0.1:{port}"),
                     env={"JF_BUS_PROFILE": self.profile}, echo=self.echo)
        clock = page = None
        try:
            dash.wait_ready(30)
            clock = EventClock(endpoint, ns)
            page = self.browser.new_page(viewport={"width": 1400, "height": 1100})
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_function("() => document.querySelector('#health').textContent === 'live' && "
                                   "document.querySelectorAll('#robots tbody tr').length > 0", timeout=30000)
            off0 = clock_offset(page)
            t_live = time.time()
            yield
            t_end = time.time()
            off1 = clock_offset(page)
            off = (off0[0] + off1[0]) / 2
            sent = clock.since(t_live, t_end)
            # give the last events their chance to be shown (a deadline, not a fixed sleep)
            deadline = time.monotonic() + 5.0
            while True:
                shown = [[k, tk, rb, t, srv, seen - off * 1e3] for k, tk, rb, t, srv, seen in
                         page.evaluate("() => window.seenLog")]  # on this process's clock
                total, bus, to_page, missing = pair(sent, shown)
                if not missing or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            self.stale.append({"events": len(sent), "total": total, "bus": bus, "page": to_page, "missing": missing,
                               "robots": page.eval_on_selector_all("#robots tbody tr", "rs => rs.length"),
                               "offset": off * 1e3, "drift": (off1[0] - off0[0]) * 1e3,
                               "uncertainty": max(off0[1], off1[1]) * 1e3})
        finally:
            try:
                if page is not None:
                    page.close()
                if clock is not None:
                    clock.close()
            finally:
                dash.stop(grace=5.0)


def main(argv=None) -> int:
    from shared.maps import OccupancyMap, default_map_path

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", type=int, default=20)
    ap.add_argument("--tasks", default="50", help="open-task counts measured in each run (default 50)")
    ap.add_argument("--samples", type=int, default=15)
    ap.add_argument("--runs", type=int, default=3, help="runs of each side (without, with), interleaved (default 3)")
    ap.add_argument("--bus", default="tuned", help="bus profile (shared/bus/qos.py; default tuned)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--echo", action="store_true")
    a = ap.parse_args(argv)
    if not os.path.exists(CHROMIUM):
        print(f"### Dashboard\n\nnot run: no Chromium at {CHROMIUM} (apt-get install chromium)")
        return 1
    from playwright.sync_api import sync_playwright

    omap = OccupancyMap.load(default_map_path())
    tasks = [int(x) for x in a.tasks.split(",") if x]
    out: list[dict] = []
    stale: list[dict] = []
    t0 = time.monotonic()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            for run in range(a.runs):
                for side in ("without", "with"):  # interleaved: both sides see the same machine load, run by run
                    rows: list[dict] = []
                    attach = LivePage(browser, stale, a.bus, a.echo) if side == "with" else None
                    run_config(a.agents, tasks, a.samples, random.Random(a.seed), omap, rows, [], a.echo, a.bus, run,
                               attach=attach)
                    for r, m in zip(rows, tasks):  # one row per open-task count, in order
                        r["side"], r["target"] = side, m
                    out += rows
                    print(f"  run {run} {side} dashboard: done", file=sys.stderr, flush=True)
        finally:
            browser.close()

    print(f"## Dashboard: staleness and cost to the fleet (`python -m tests.bench.bench_dashboard`), "
          f"{os.cpu_count()} CPUs\n")
    print(f"{a.agents} world-less agents (`--no-world`), bus profile `{a.bus}`; {a.runs} runs of each side, "
          "interleaved (without, with, without, ...), same task stream (seed) in each; `with` = `jitfleet dashboard` "
          "running and one page of it open and live in headless Chromium (Playwright) for the whole run. Chromium, "
          "the dashboard and the fleet share this machine's cores, so the cost includes that contention.\n")
    offsets = ", ".join(format(s["offset"], "+.0f") for s in stale)
    drifts = ", ".join(format(s["drift"], "+.1f") for s in stale)
    print("### Staleness: fleet event -> shown in the page's event feed (measured in the browser)\n")
    print("From each event's own stamp (its fleet time: without a world, the coordinator's wall clock when it made "
          "the event) to `Date.now()` when the page's addEvent showed it (`window.seenLog`), split at the dashboard "
          "server's own receipt stamp; every event the bench's own bus client received while the page was live "
          "counts. Chromium's `Date.now()` need not agree with the bench's clock: their offset is measured here "
          "against the bench's `time.time()` by the quickest of 15 `page.evaluate` round trips at the start and the "
          "end of each run and subtracted (offsets "
          f"{offsets} ms; drift over a run {drifts} ms; uncertainty <= "
          f"{max((s['uncertainty'] for s in stale), default=float('nan')):.1f} ms).\n")
    print("| runs | robots in the page | events | not shown | p50 ms | p90 ms | p99 ms | max ms | "
          "made -> server p99 ms | server -> page p99 ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    tot = [x for s in stale for x in s["total"]]
    bus = [x for s in stale for x in s["bus"]]
    pg = [x for s in stale for x in s["page"]]
    n_ev = sum(s["events"] for s in stale)
    missing = sum(s["missing"] for s in stale)
    robots = sorted({s["robots"] for s in stale})
    print(f"| {len(stale)} | {', '.join(map(str, robots))} | {n_ev} | {missing} | {pct(tot, 50):.0f} | "
          f"{pct(tot, 90):.0f} | {pct(tot, 99):.0f} | {max(tot, default=float('nan')):.0f} | {pct(bus, 99):.0f} | "
          f"{pct(pg, 99):.0f} |")
    stale_ok = bool(tot) and pct(tot, 99) <= 1000 and missing == 0
    print(f"\nTarget: p99 <= 1000 ms with {a.agents} robots, every event shown: "
          f"{'met' if stale_ok else 'missed'} (p99 {pct(tot, 99):.0f} ms, {missing} not shown).\n")
    print("### Replan latency without and with a live dashboard (trigger -> every agent holds its new chain)\n")
    print("| open tasks | side | runs | samples | lost | total p50 ms | total p90 ms | total p99 ms | "
          "p99 of each run ms | coordinator CPU ms/round |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---|---:|")
    ratio_lines = []
    for m in tasks:
        figs = {}
        for side in ("without", "with"):
            rs = [r for r in out if r["side"] == side and r["target"] == m]
            tt = [x for r in rs for x in r["total"]]
            cpu = sum(r["cpu_round_ms"] for r in rs) / max(len(rs), 1)
            each = ", ".join(f"{pct(r['total'], 99):.0f}" for r in rs)
            figs[side] = (pct(tt, 50), pct(tt, 90), pct(tt, 99), cpu)
            print(f"| {m} | {side} | {len(rs)} | {sum(r['n'] for r in rs)} | {sum(r['lost'] for r in rs)} | "
                  f"{pct(tt, 50):.1f} | {pct(tt, 90):.1f} | {pct(tt, 99):.1f} | "
                  f"{each} | {cpu:.1f} |")
        w, o = figs["with"], figs["without"]
        ratio_lines.append(f"| {m} | {w[0] / o[0]:.2f} | {w[1] / o[1]:.2f} | {w[2] / o[2]:.2f} | {w[3] / o[3]:.2f} |")
    print("\nRatios, with / without (1.00 = no cost):\n")
    print("| open tasks | p50 | p90 | p99 | coordinator CPU per round |")
    print("|---:|---:|---:|---:|---:|")
    for line in ratio_lines:
        print(line)
    print(f"\n(bench wall time {time.monotonic() - t0:.0f} s)")
    return 0 if stale_ok else 1


if __name__ == "__main__":
    sys.exit(main())
