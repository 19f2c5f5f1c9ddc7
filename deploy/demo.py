"""`jitfleet demo` (what `make demo` runs): the whole fleet locally on the bundled warehouse, twice, then
the paper's resource-utilisation study offline.

1. deploy/scenarios/paper.toml: the seed paper's simulation study (T0-T6, 4 identical robots), its
   coordinates shifted onto the bundled map (printed);
2. deploy/scenarios/stream.toml: a Poisson stream for a heterogeneous fleet (2 classes), one agent killed
   part-way, one road closed for a while;
3. `jitfleet ruf` offline at Q = 0.05, 0.1, 0.2 /s (RUF(n) per arrival rate, like the paper's figure).

Each scenario starts router, world, coordinator and one process per robot (deploy.scenario), and writes
OUT/<name>/report.json, map.png, active.png, ruf.png, poses.jsonl; `jitfleet replay OUT/<name>` animates it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from deploy.errors import ConfigError
from deploy.launcher import add_dashboard_arguments, add_security_arguments
from deploy.ruf import run_study
from deploy.scenario import run_scenario
from shared.bus.node import StopFlag

SCENARIOS = Path(__file__).resolve().parent / "scenarios"
DEMO = ("paper.toml", "stream.toml")


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="jitfleet demo",
                                 description="Run the paper's simulation study and a Poisson stream with a killed "
                                             "agent and a closed road on a real local fleet (router, world, "
                                             "coordinator, one agent process per robot), then the offline RUF "
                                             "study; write a report with plots per scenario.")
    ap.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    ap.add_argument("--speed", default=None,
                    help="world speed for both scenarios (default: each file's, 10x in lockstep; 'max': lockstep as "
                         "fast as the fleet can follow)")
    ap.add_argument("--only", choices=[Path(d).stem for d in DEMO], default=None, help="run one scenario only")
    ap.add_argument("--no-ruf", action="store_true", help="skip the offline RUF study")
    add_dashboard_arguments(ap)
    add_security_arguments(ap)
    return ap.parse_args(argv)


def main(argv=None) -> int:

    a = parse_args(sys.argv[1:] if argv is None else argv)
    out = Path(a.out)
    stop = StopFlag()
    wall0 = time.monotonic()
    rc = 0
    done = []
    for name in DEMO:
        if a.only and Path(name).stem != a.only:
            continue
        if stop.is_set():
            break
        print(f"\n=== jitfleet demo: scenario {SCENARIOS / name} ===", flush=True)
        try:
            sec = a if a.secrets is None else argparse.Namespace(insecure=a.insecure, tls=a.tls,
                                                                 secrets=a.secrets / Path(name).stem)
            code, run_dir = run_scenario(SCENARIOS / name, out / Path(name).stem, a.speed, stop=stop,
                                         dashboard=None if a.no_dashboard else a.dashboard_listen, security=sec)
        except ConfigError as e:
            print(f"jitfleet demo: {name}: " + "; ".join(e.errors), file=sys.stderr)
            return 2
        rc = rc or code
        done.append((name, code, run_dir))
    if not a.no_ruf and not a.only and not stop.is_set():

        print("\n=== jitfleet demo: RUF(n) per arrival rate (offline, planning core; `jitfleet ruf --help`) ===",
              flush=True)
        run_study([0.05, 0.1, 0.2], 300.0, 1, out / "ruf")
    print(f"\n=== jitfleet demo finished in {time.monotonic() - wall0:.0f} s wall ===")
    for name, code, run_dir in done:
        result = "report " + str(run_dir / "report.json") if code == 0 else "FAILED, see " + str(run_dir / "logs")
        print(f"  {Path(name).stem}: {result}"
              f"; plots {run_dir}/map.png, active.png, ruf.png; animate: jitfleet replay {run_dir}")
    if not a.no_ruf and not a.only:
        print(f"  ruf: {out / 'ruf' / 'ruf.json'}, {out / 'ruf' / 'ruf.png'}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
