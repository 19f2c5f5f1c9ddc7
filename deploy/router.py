"""`jitfleet router`: a Zenoh router as a plain Python session in router mode (no zenohd binary)."""

from __future__ import annotations

import argparse
import sys

import zenoh

from shared.bus.node import StopFlag, ready
from shared.bus.session import DEFAULT_ENDPOINT, router_config


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="jitfleet router",
                                 description="Run a Zenoh router that every jitfleet process connects to.")
    ap.add_argument("--listen", default=DEFAULT_ENDPOINT, help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})")
    return ap.parse_args(argv)


def run(cfg) -> int:

    stop = StopFlag()
    try:
        session = zenoh.open(router_config(cfg.listen))
    except Exception as e:  # zenoh raises ZError for a busy or bad endpoint
        print(f"jitfleet router: cannot listen on {cfg.listen}: {e}", file=sys.stderr)
        return 1
    try:
        ready("router", listen=cfg.listen, zid=session.zid())
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def main(argv=None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
