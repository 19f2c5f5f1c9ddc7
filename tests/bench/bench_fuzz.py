"""Fuzz bench (issue 11): >= 10,000 bad messages per key into a running fleet, the code path of the CI test.

    .venv/bin/python -m tests.bench.bench_fuzz [--per-key 10000] [--seed 1515] [--rate 0] [--big 1]

A router, a lockstep world at speed 10 (it then also subscribes to holds and watches tokens), the
coordinator and three agents, started as real processes by the integration harness
(tests/integration/conftest.py FleetHarness); tests/integration/test_fuzz.py's warm-up, barrage and
delivery check; generation and categories in tests/integration/fuzz.py. `--per-key` messages per key
(spread over its concrete keys: r1..r3 and a ghost for per-robot keys), `--rate` messages/s in all
(0: as fast as the bus takes them; puts use congestion control BLOCK, queries keep 64 in flight),
`--big` payloads over the decoder's bounds per key that are real (a 1 MiB+1 string; and 32 MiB+1
payloads, --big times the number of keys in all), the other oversized ones msgpack headers claiming more.

Prints one markdown table, a row per key: messages sent by category, how many were bad by construction
(and still decoded anyway), what the receivers counted (coordinator: its bad_message events for the key,
summed over their `count`, as it aggregates a robot that never registered into one event; agents: the
least any agent counted in AgentStatus.bad_messages; world: WorldStatus.bad_messages), how queries were
answered, unanswered queries; then crashes and whether the fleet delivered afterwards. Exit 1 on a crash,
an unanswered query, an uncounted bad message or no delivery.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from tests.integration import fuzz
from tests.integration.conftest import FleetHarness
from tests.integration.test_fuzz import deliver_after, problems, run_barrage, start_fleet

ROBOTS = ("r1", "r2", "r3")
SHORT = {"garbage": "garb", "truncated": "trunc", "mistyped": "type", "oversized": "big", "nonfinite": "nan",
         "negative": "neg", "unknown_id": "id", "stale_epoch": "stale", "replay": "replay"}


def table(b: fuzz.Barrage) -> list[str]:
    out = ["| key | kind | sent | by category | bad by construction (still valid) | counted by receivers | "
           "queries: error / refusal / ok | unanswered |",
           "|---|---|---:|---|---:|---|---|---:|"]
    for name, ks in sorted(b.stats.items()):
        cats = ", ".join(f"{SHORT[c]} {n}" for c, n in sorted(ks.sent.items()))
        if ks.kind == "put":
            cnt = ", ".join(f"{r} {n}" for r, n in ks.counted.items())
            q, un = "", ""
        elif ks.kind == "query":
            cnt = "(answers)"
            q, un = f"{ks.answered_error} / {ks.answered_refusal} / {ks.answered_ok}", str(ks.unanswered)
        else:
            cnt, q, un = "(tokens: no payload)", "", ""
        out.append(f"| {name} | {ks.kind} | {ks.total} | {cats} | {ks.expected_bad} ({ks.still_valid}) | {cnt} | "
                   f"{q} | {un} |")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-key", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=1515)
    ap.add_argument("--rate", type=float, default=0.0, help="messages per second in all (0: unlimited)")
    ap.add_argument("--big", type=int, default=2,
                    help="real oversized payloads per key: strings over MAX_STR_LEN, and as many over "
                         "MAX_MESSAGE_BYTES times the number of keys in all")
    ap.add_argument("--distinct", type=int, default=1000,
                    help="hypothesis draws per concrete key, sent round and round to make --per-key (0: all drawn)")
    a = ap.parse_args(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    h = FleetHarness()
    crashed: list[str] = []
    delivered = "no"
    bad: list[str] = []
    b = None
    try:
        with tempfile.TemporaryDirectory() as tmp:
            record = start_fleet(h, Path(tmp), ROBOTS)
            tg = time.perf_counter()
            b, _, events = run_barrage(h, a.per_key, a.seed, a.big, a.big * len(fuzz.TARGETS), rate=a.rate,
                                       settle=120.0, distinct=a.distinct, robots=ROBOTS)
            barrage_s = time.perf_counter() - tg
            crashed = [c.name for c in h.children if not c.alive()]
            bad = problems(b)
            if events.without_key:
                bad.append(f"{events.without_key} bad_message events without a key")
            if not crashed:
                try:
                    deliver_after(h, record, "after-fuzz")
                    delivered = "yes (delivered on time; the world's pose record puts the robot at the point)"
                except BaseException as e:  # pytest's Failed is a BaseException
                    delivered = f"no: {str(e).splitlines()[0][:200]}"
    finally:
        h.teardown()
    assert b is not None
    how = (f", limited to {a.rate:g}/s" if a.rate else
           ", not rate-limited: puts with congestion control BLOCK, 64 queries in flight")
    drawn = ("every message drawn" if not a.distinct else
             f"at most {a.distinct} distinct draws per concrete key, sent round and round")
    put_keys = sum(1 for ks in b.stats.values() if ks.kind != "token")
    print(f"## Fuzzing every handler (`python -m tests.bench.bench_fuzz --per-key {a.per_key}`), issue 11\n")
    print(" ".join([
        f"A router, a lockstep world (speed 10), the coordinator and 3 agents as real processes; {put_keys} keys",
        f"with payloads and 2 liveliness keys, {b.sent_total} messages in all, hypothesis seed {a.seed}, {drawn}.",
        f"Sent in {b.wall:.0f} s ({b.sent_total / max(b.wall, 1e-9):.0f} messages/s{how}); the barrage with drawing",
        f"and counting took {barrage_s:.0f} s. Categories: garb(age), trunc(ated), (mis)type(d), big (oversized:",
        f"headers claiming more than the decoder's bounds; {b.big_sent} were real: {a.big} 1 MiB+1 strings per key",
        "and 32 MiB+1 payloads), nan (NaN/inf), neg(ative), (unknown) id, stale (epoch), replay (the fleet's own",
        "messages, captured, sent again out of order: may be accepted). 'Counted by receivers' is what each",
        "receiver says it refused on the key: the coordinator's bad_message events (their `count` summed: it",
        "aggregates the reports of a robot that never registered into one event), the least any agent counted",
        "(AgentStatus.bad_messages), the world's WorldStatus.bad_messages; it includes refused replays (stale",
        "plans, a map older than the agent's).\n"]))
    print("\n".join(table(b)))
    print()
    print(f"Crashes: {len(crashed)}{' (' + ', '.join(crashed) + ')' if crashed else ''}. Unanswered queries: "
          f"{sum(ks.unanswered for ks in b.stats.values())}. Bad messages not counted or queries not refused: "
          f"{'none' if not bad else '; '.join(bad)}. Fleet delivered afterwards: {delivered}. "
          f"Total {time.perf_counter() - t0:.0f} s.")
    return 0 if not crashed and not bad and delivered.startswith("yes") else 1


if __name__ == "__main__":
    sys.exit(main())
