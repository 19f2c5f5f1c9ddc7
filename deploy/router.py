"""`jitfleet router`: a Zenoh router as a plain Python session in router mode (no zenohd binary).

A secured fleet's router runs with `--config DIR/router.json5` (made by `jitfleet secrets` or `jitfleet up`):
the credentials dictionary, the access-control rules and, with TLS, its certificate. Access control filters
only links from other processes, so this process hosts nothing but the router. Secured routers of several
sites link (`--connect`) only over mutual TLS, all with the same file (shared/access.py, acl_config).
"""

from __future__ import annotations

import argparse
import json
import sys

import zenoh

from shared.bus.errors import BusError
from shared.bus.node import StopFlag, ready
from shared.bus.session import DEFAULT_ENDPOINT, router_config
from shared.keys import DEFAULT_NS, Keys


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="jitfleet router",
                                 description="Run a Zenoh router that every jitfleet process connects to.")
    ap.add_argument("--listen", default=None,
                    help=f"endpoint to listen on (default: the --config file's, else {DEFAULT_ENDPOINT})")
    ap.add_argument("--config", metavar="FILE", default=None,
                    help="router config of a secured fleet, DIR/router.json5 from `jitfleet secrets` "
                         "(credentials, access control, TLS); default: an open router")
    ap.add_argument("--ns", action="append", default=None, metavar="NAME",
                    help=f"fleet namespace this router serves, for its presence token (repeatable; default "
                         f"{DEFAULT_NS})")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="another site's router to link to (repeatable): one router per site, linked, e.g. "
                         "tcp/10.0.0.1:7447; a lost link is retried by itself; a secured router links only "
                         "with --tls secrets (every site's router with the same router.json5, tls/ endpoints)")
    ap.add_argument("--lease-ms", type=int, default=None,
                    help="lease announced on this router's links, ms (default Zenoh's 10000): how soon a "
                         "linked site notices a cut")
    a = ap.parse_args(argv)
    if a.lease_ms is not None and a.lease_ms <= 0:
        ap.error(f"--lease-ms takes a number of ms > 0, got {a.lease_ms}")
    return a


def run(cfg) -> int:

    stop = StopFlag()
    try:
        zcfg = router_config(cfg.listen, cfg.config, cfg.connect, cfg.lease_ms)
    except BusError as e:
        print(f"jitfleet router: {e}", file=sys.stderr)
        return 1
    try:
        listen = json.loads(zcfg.get_json("listen/endpoints"))
    except Exception:  # not readable back: report what was asked for
        listen = [cfg.listen]
    shown = ",".join(listen) if isinstance(listen, list) else str(listen)
    try:
        session = zenoh.open(zcfg)
    except Exception as e:  # zenoh raises ZError for a busy or bad endpoint, or a bad security section
        print(f"jitfleet router: cannot listen on {shown}: {str(e).split(' at /')[0]}", file=sys.stderr)
        return 1
    try:
        tokens = [session.liveliness().declare_token(Keys(ns).router_alive(str(session.zid())))
                  for ns in (cfg.ns or [DEFAULT_NS])]  # kept referenced: undeclared when collected
        ready("router", listen=shown, zid=session.zid(), secured="yes" if cfg.config else "no")
        while not stop.wait(0.5):
            pass
        del tokens
    finally:
        session.close()
    return 0


def main(argv=None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
