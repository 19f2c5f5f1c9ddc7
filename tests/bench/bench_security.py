"""Security benchmark (issue 12): what authentication, access control and TLS cost the fleet's bus.

    .venv/bin/python -m tests.bench.bench_security [--agents 20] [--tasks 50] [--samples 15] [--runs 2]
        [--modes off,acl,tls]

The fleet of tests/bench/bench_fleet.py (a router, a `--no-world` coordinator and N `--no-world` agents on
loopback; its `run_config` measures replan latency, then kill -9 and SIGSTOP detection) in three bus modes,
interleaved run by run (off, acl, tls, off, ...) so that all see the same machine load, same task stream:
  off = an open router (what `--insecure` runs);
  acl = user/password on every link and the router's generated access control, default deny
        (deploy/secrets.py, shared/access.py: what `jitfleet up` runs);
  tls = the same over mutual TLS (`jitfleet up --tls`).
The bench's own observer needs to see plan requests and every agent's rows, which no fleet role may: in the
secured modes it is one extra user, `bench`, added to the generated secrets with subscribe and query rights
on the fleet's namespace (one more subject and two more rules in the router's ACL; the fleet's own rules
are unchanged). Prints a markdown table and the ratios against `off`.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

from tests.bench.bench_fleet import pct, run_config

MODES = ("off", "acl", "tls")
OBSERVER = "bench"


def add_observer(sec_dir: Path, ns: str) -> Path:
    """Add the bench's observer user to secrets made by deploy.secrets.make_secrets; returns its auth file."""
    import secrets as pysecrets

    router_file = sec_dir / "router.json5"
    lines = router_file.read_text().splitlines(keepends=True)
    head = "".join(ln for ln in lines if ln.startswith("//"))
    cfg = json.loads("".join(ln for ln in lines if not ln.startswith("//")))
    acl = cfg["access_control"]
    everything = [f"jitfleet/{ns}/**"]
    acl["rules"] += [
        {"id": "bench.ingress", "messages": ["declare_subscriber", "query"], "flows": ["ingress"],
         "permission": "allow", "key_exprs": everything},
        {"id": "bench.egress", "messages": ["put", "delete", "reply", "declare_queryable"], "flows": ["egress"],
         "permission": "allow", "key_exprs": everything},
    ]
    acl["subjects"].append({"id": f"user.{OBSERVER}", "usernames": [OBSERVER]})
    acl["policies"].append({"id": f"policy.{OBSERVER}", "rules": ["bench.ingress", "bench.egress"],
                            "subjects": [f"user.{OBSERVER}"]})
    router_file.write_text(head + json.dumps(cfg, indent=2) + "\n")
    password = pysecrets.token_urlsafe(24)
    with open(sec_dir / "credentials.txt", "a") as f:
        f.write(f"{OBSERVER}:{password}\n")
    frag_lines = (sec_dir / "operator.json5").read_text().splitlines(keepends=True)
    frag = json.loads("".join(ln for ln in frag_lines if not ln.startswith("//")))
    frag["transport"]["auth"]["usrpwd"] = {"user": OBSERVER, "password": password}  # TLS: the operator's cert
    out = sec_dir / f"{OBSERVER}.json5"
    out.write_text(json.dumps(frag, indent=2) + "\n")
    os.chmod(out, 0o600)
    return out


def securer(mode: str, root: Path):
    """bench_fleet.run_config's `secure` hook for `mode` (None for off): fresh secrets per fleet under `root`."""
    if mode == "off":
        return None
    from deploy.secrets import make_secrets

    def secure(ep: str, ns: str, robots: list[str]):
        d = Path(tempfile.mkdtemp(prefix=f"{mode}-", dir=root))
        sec = make_secrets(d, ns, robots, ep, tls=(mode == "tls"))
        bench_auth = add_observer(d, ns)
        return (sec.endpoint, ["--config", str(sec.router_config)],
                lambda user: ["--auth", str(sec.auth(user))], str(bench_auth))

    return secure


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b and b == b and a == a else "n/a"


def main(argv=None) -> int:
    from shared.maps import OccupancyMap, default_map_path

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", type=int, default=20)
    ap.add_argument("--tasks", default="50", help="open-task counts (default 50)")
    ap.add_argument("--samples", type=int, default=15, help="replan samples per run and task count")
    ap.add_argument("--runs", type=int, default=2, help="runs of each mode, interleaved (default 2)")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--echo", action="store_true")
    a = ap.parse_args(argv)
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    if bad := [m for m in modes if m not in MODES]:
        ap.error(f"--modes: unknown {', '.join(bad)}; known: {', '.join(MODES)}")
    omap = OccupancyMap.load(default_map_path())
    tasks = [int(x) for x in a.tasks.split(",")]
    rows: list[dict] = []
    det: list[tuple[str, str, float]] = []
    root = Path(tempfile.mkdtemp(prefix="jf-bench-security-"))
    t0 = time.monotonic()
    failed: list[str] = []
    try:
        for run in range(a.runs):
            for mode in modes:  # interleaved: every mode sees the same machine load, run by run
                out: list[dict] = []
                d: list[tuple] = []
                try:
                    run_config(a.agents, tasks, a.samples, random.Random(a.seed), omap, out, d, a.echo,
                               "tuned", run, secure=securer(mode, root))
                except Exception as e:  # a fleet that did not come up is reported, not hidden
                    failed.append(f"{mode} run {run}: {e}")
                    print(f"  [{mode} run {run}] FAILED: {e}", file=sys.stderr, flush=True)
                for r in out:
                    r["mode"] = mode
                rows += out
                det += [(kind, mode, ms) for kind, _n, _p, ms in d]
                print(f"  [{mode} run {run}] done", file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)

    print(f"\n## Security on the bus (`python -m tests.bench.bench_security`), {a.agents} agents, "
          f"{os.cpu_count()} CPUs\n")
    print("The fleet of the fleet bench (`--no-world` coordinator and agents, `tuned` bus profile) with the bus "
          "`off` (open router, `--insecure`), `acl` (user/password and the generated access control, default "
          "deny: what `jitfleet up` runs) and `tls` (the same over mutual TLS, `--tls`); runs interleaved (off, acl, "
          "tls, off, ...), the same task stream in each. Replan latency = trigger -> every agent holds its new "
          "chain; detection = signal -> the coordinator's robot_unreachable event (run_config of bench_fleet). "
          "The bench's observer is one extra "
          "user allowed to subscribe to and query the namespace (docstring).\n")
    print("| open tasks | bus | runs | samples | lost | rows missing | total p50 ms | total p99 ms | rows p50 ms | "
          "publish->held p50 ms | coordinator CPU ms/round | p50 / off | p99 / off |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    base: dict[int, tuple[float, float]] = {}
    for m in tasks:
        for mode in modes:
            rs = [r for r in rows if r["mode"] == mode and _task_bucket(r["open"], tasks) == m]
            tot = [x for r in rs for x in r["total"]]
            p50, p99 = pct(tot, 50), pct(tot, 99)
            if mode == "off":
                base[m] = (p50, p99)
            b50, b99 = base.get(m, (float("nan"), float("nan")))
            print(f"| {m} | {mode} | {len(rs)} | {len(tot)} | {sum(r['lost'] for r in rs)} | "
                  f"{sum(r['missing_rows'] for r in rs)} | {p50:.1f} | {p99:.1f} | "
                  f"{pct([x for r in rs for x in r['rows']], 50):.1f} | "
                  f"{pct([x for r in rs for x in r['publish']], 50):.1f} | "
                  f"{sum(r['cpu_round_ms'] for r in rs) / max(len(rs), 1):.1f} | {_ratio(p50, b50)} | "
                  f"{_ratio(p99, b99)} |")
    print("\n| signal | bus | detections | median ms | max ms | median / off |")
    print("|---|---|---:|---:|---:|---:|")
    for kind in ("kill -9", "SIGSTOP"):
        off = pct([ms for k, md, ms in det if k == kind and md == "off" and ms == ms], 50)
        for mode in modes:
            ms = [x for k, md, x in det if k == kind and md == mode and x == x]
            missed = sum(1 for k, md, x in det if k == kind and md == mode and x != x)
            print(f"| {kind} | {mode} | {len(ms)}{f' ({missed} missed)' if missed else ''} | {pct(ms, 50):.0f} | "
                  f"{max(ms, default=float('nan')):.0f} | {_ratio(pct(ms, 50), off)} |")
    if failed:
        print("\nFleets that did not come up: " + "; ".join(failed))
    print(f"\n(bench wall time {time.monotonic() - t0:.0f} s)")
    return 1 if failed else 0


def _task_bucket(m_open: int, tasks: list[int]) -> int:
    """The requested open-task count a run's measured count belongs to (a fill may overshoot a little)."""
    return min(tasks, key=lambda t: abs(t - m_open))


if __name__ == "__main__":
    sys.exit(main())
