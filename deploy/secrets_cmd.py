"""`jitfleet secrets CONFIG --out DIR [--tls]`: write a fleet's secrets (deploy/secrets.py says what they are).

For a deployment where the processes start on different hosts: make the secrets once, copy DIR/router.json5
and DIR/credentials.txt to the router's host and each user's DIR/<user>.json5 (and, with TLS, ca.pem and its
certificate and key) to the host of that process; README.md "Run across hosts" and deploy/configs/multihost.toml.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deploy.errors import ConfigError
from deploy.launcher import load_config
from deploy.secrets import make_secrets
from shared.access import AccessError


def parse_args(argv):
    ap = argparse.ArgumentParser(
        prog="jitfleet secrets",
        description="Make the secrets of a fleet config for a deployment where the processes start on different "
                    "hosts: one credential per role and robot, the router's dictionary and config (access "
                    "control: each user may use only the keys its role needs), one client auth file per user, "
                    "and with --tls a CA and a certificate per user (mutual TLS).")
    ap.add_argument("config", help="fleet TOML (its ns, router endpoint and robots)")
    ap.add_argument("--out", required=True, type=Path, help="directory to write (created; mode 0700)")
    ap.add_argument("--tls", action="store_true", help="TLS links with mutual authentication (tls/ endpoint)")
    ap.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                    help="another name or address the router's certificate must be valid for (repeatable)")
    ap.add_argument("--router", default=None, help="override the config's router endpoint")
    ap.add_argument("--spec", type=Path, default=None, metavar="FILE",
                    help="also write the resolved fleet spec the agents read (`jitfleet agent --fleet FILE`), "
                         "as `jitfleet up` writes its run directory's fleet.json")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        cfg = load_config(a.config)
    except ConfigError as e:
        for err in e.errors:
            print(f"jitfleet secrets: {a.config}: {err}", file=sys.stderr)
        return 2
    try:
        sec = make_secrets(a.out, cfg.ns, [r.id for r in cfg.robots], a.router or cfg.router, a.tls, tuple(a.host))
    except AccessError as e:
        print(f"jitfleet secrets: {a.config}: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"jitfleet secrets: cannot write {a.out}: {e.strerror}", file=sys.stderr)
        return 1
    if a.spec is not None:
        try:
            a.spec.parent.mkdir(parents=True, exist_ok=True)
            cfg.fleet.save(a.spec)
        except OSError as e:
            print(f"jitfleet secrets: cannot write {a.spec}: {e.strerror}", file=sys.stderr)
            return 1
        print(f"fleet spec: {a.spec} (jitfleet agent --fleet {a.spec} --id ROBOT)")
    print(f"secrets for ns={cfg.ns} ({len(sec.users)} users{', mutual TLS' if a.tls else ''}) in {sec.dir}/")
    print(f"  router:  jitfleet router --config {sec.router_config}   (listens on {sec.endpoint})")
    for u in sec.users:
        print(f"  {u:<12} --auth {sec.auth(u)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
