"""Chaos run (issue 11): a real fleet under a seeded task stream and a seeded schedule of faults; the
coordinator's final record checked against the robots' journals and the world's pose record.

    .venv/bin/python -m tests.bench.bench_chaos [--seed 11] [--duration 600] [--agents 7] [--rate 0.08]
        [--speed 10] [--no-lockstep] [--kills 3] [--coords 2] [--freezes 6] [--cuts 3] [--echo]

Router, sim2d world (in lockstep paced to --speed: it runs as fast as the agents follow, no faster; its pose
record on), coordinator (SQLite ledger file, restarted on it after each kill -9 as `jitfleet up`'s supervisor
would), --agents agent processes with journals: tests/integration/conftest.py's FleetHarness. For --duration
world seconds tasks arrive (Poisson, --rate per world s, random shelf pick-up and packing station, delivery
60-120 s after arrival) while the faults fire (tests/integration/chaos.py: `kill -9` of agents, all but the
last restarted later with the same id and journal where their body stands; `kill -9` + restart of the
coordinator; SIGSTOP/SIGCONT shorter and longer than the 1 s lease; link cuts when network namespaces can be
made). Then every accepted task must end, and per task the record is compared with what the robots journaled
and the world saw (tests/integration/chaos.py `check`). Exits non-zero when an accepted task was lost, a record
disagrees with the world, a robot was double-booked, a zombie seen, or an accepted task that no faulted robot
held was not delivered on time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path


def table(res, cut_note: str) -> list[str]:
    v, c = res.verdict, res.cfg
    lines = [f"\n### Chaos run: {res.world_s:.0f} world s ({res.wall_s:.0f} wall s), seed {c.seed}, "
             f"{c.agents} agents\n",
             f"World {'in lockstep paced to' if c.lockstep else 'at'} {c.speed}x "
             f"({res.world_s / max(res.wall_s, 1e-9):.1f}x achieved over the whole run, start-up and the final "
             f"drain included); tasks Poisson at {c.rate}/world s, delivery {c.lead[0]:.0f}-{c.lead[1]:.0f} s after "
             f"arrival; coordinator `--grace {c.grace:g}`, tolerance 1 s, overdue grace 10 s. {cut_note}\n",
             "Schedule (world time since the fleet was up; a fault fires at its time, or once its target is free of "
             "the fault before it; undone = SIGCONT, link restored, process started again):\n"]
    t0 = res.t0
    for f in res.faults:
        fired = "not fired" if f.fired is None else f"fired at {f.fired - t0:.0f}" + (
            f", undone at {f.ended - t0:.0f}" if f.ended is not None else "")
        lines.append(f"- {f.describe().split(' ', 1)[1]} ({fired}{'; ' + f.note if f.note else ''})")
    kinds = {k: sum(1 for f in res.faults if f.kind == k and f.fired is not None) for k in
             ("kill", "coord", "freeze", "cut")}
    lines += ["", "| measure | value | target |", "|---|---:|---|",
              f"| tasks submitted | {len(res.jobs)} | |",
              f"| accepted | {v.accepted} | |",
              f"| rejected at submission | {v.rejected} | with a reason |",
              f"| no final answer before the client gave up (coordinator down or busy) | {v.unanswered} | |",
              f"| **accepted tasks lost** | **{len(v.lost)}** | 0 |",
              f"| **record mismatches** | **{len(v.mismatches)}** | 0 |",
              f"| double-booked robots | {len(v.double_booked)} | 0 |",
              f"| zombies (available, body frozen) | {len(v.zombies)} | 0 |",
              f"| delivered on time | {v.on_time} | |",
              f"| delivered late | {v.late} | |",
              f"| failed | {sum(v.failed.values())} | with a reason |",
              f"| planned for or held by a robot while it was killed, frozen past its lease or cut off | "
              f"{v.on_faulted} | |",
              f"| of those, on robots that died for good | {v.on_dead} | |",
              f"| not on a faulted robot and not on time | {len(v.healthy_missed)} | 0 when the fleet has the "
              "capacity |",
              f"| faults fired: agent kills / coordinator kills / freezes / link cuts | {kinds['kill']} / "
              f"{kinds['coord']} / {kinds['freeze']} / {kinds['cut']} | |"]
    if v.failed:
        lines.append("\nFailed tasks by reason (numbers masked): " +
                     "; ".join(f"{n}x \"{r}\"" for r, n in v.failed.most_common()) + ".")
    if v.rejected_reasons:
        lines.append("\nRejections by reason: " +
                     "; ".join(f"{n}x \"{r}\"" for r, n in v.rejected_reasons.most_common()) + ".")
    for title, items in (("No final answer", v.unanswered_ids), ("Lost", v.lost), ("Mismatches", v.mismatches),
                         ("Double-booked", v.double_booked),
                         ("Zombies", v.zombies), ("Not on a faulted robot, not on time", v.healthy_missed)):
        if items:
            lines.append(f"\n{title}:\n" + "\n".join(f"- {x}" for x in items[:20]) +
                         (f"\n- ... and {len(items) - 20} more" if len(items) > 20 else ""))
    verdict = "met" if v.ok else "MISSED"
    lines.append(f"\nTargets (lost = 0, mismatches = 0, no double-booking, no zombie): {verdict}. Every accepted task "
                 "not planned for or held by a faulted robot delivered on time: "
                 f"{'met' if not v.healthy_missed else 'MISSED'} "
                 f"({len(v.healthy_missed)} not).")
    return lines


def main(argv=None) -> int:
    from tests.integration.chaos import Chaos, RunConfig
    from tests.integration.conftest import FleetHarness

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--duration", type=float, default=600.0, help="world s of arrivals and faults (default 600)")
    ap.add_argument("--agents", type=int, default=7)
    ap.add_argument("--rate", type=float, default=0.08, help="tasks per world s (default 0.08)")
    ap.add_argument("--speed", default="10", help="world speed factor (default 10, in lockstep)")
    ap.add_argument("--no-lockstep", dest="lockstep", action="store_false", default=True)
    ap.add_argument("--kills", type=int, default=3)
    ap.add_argument("--coords", type=int, default=2)
    ap.add_argument("--freezes", type=int, default=6)
    ap.add_argument("--cuts", type=int, default=3, help="link cuts (network namespaces; skipped if unavailable)")
    ap.add_argument("--keep", default=None, help="keep the run's files (ledger, journals, poses) in this dir")
    ap.add_argument("--echo", action="store_true", help="echo every process's output")
    a = ap.parse_args(argv)
    cfg = RunConfig(seed=a.seed, agents=a.agents, duration=a.duration, rate=a.rate, speed=a.speed,
                    lockstep=a.lockstep, kills=a.kills, coords=a.coords, freezes=a.freezes, cuts=0, echo=a.echo)
    cut_note = "No link cuts (--cuts 0)." if a.cuts == 0 else ""
    tmp = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="chaos-"))
    tmp.mkdir(parents=True, exist_ok=True)
    cutter = None
    if a.cuts:
        try:
            from tests.bench.chaos_sites import make_cutter
            cutter, why = make_cutter(a.agents)
        except ImportError as e:
            cutter, why = None, f"no two-site topology in this tree ({e})"
        if cutter is None:
            cut_note = f"Link cuts skipped: {why}."
            print(f"bench_chaos: link cuts skipped: {why}", file=sys.stderr)
        else:
            cfg.cuts = a.cuts
            cut_note = cutter.describe()
    fleet = cutter.harness(tmp) if cutter is not None else FleetHarness()
    res = None
    try:
        res = Chaos(fleet, tmp, cfg, cutter, log=lambda s: print(s, file=sys.stderr, flush=True)).run()
    finally:
        fleet.teardown()
        if cutter is not None:
            cutter.close()
        if res is None:
            print(fleet.output(40), file=sys.stderr)
    for line in table(res, cut_note):
        print(line)
    if a.keep:
        print(f"\n(the run's files, chaos.json with every record the checker read: {tmp})")
    return 0 if res.verdict.ok and not res.verdict.healthy_missed else 1


if __name__ == "__main__":
    sys.exit(main())
