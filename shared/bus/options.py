"""The command-line options every jitfleet process shares, and argparse converters.

Each converter turns bad input into one clear line (argparse prints it with the usage and exits 2).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from shared.bus.session import AUTH_ENV, DEFAULT_ENDPOINT, BusConfig, auth_from_env
from shared.keys import DEFAULT_NS


def point(text: str) -> tuple[float, float]:
    """'X,Y' in metres."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a point is X,Y (two numbers, e.g. 10,4.5), got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"a point must be finite, got {text!r}")
    return (x, y)


def positive(name: str) -> Callable[[str], float]:
    """A converter for a finite number > 0; errors name the option."""

    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} takes a number > 0, got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name} takes a number > 0, got {text!r}")
        return v

    return conv


AUTH_HELP = (f"client auth file of a secured fleet, DIR/<user>.json5 from `jitfleet secrets` or `jitfleet up` "
             f"(default: ${AUTH_ENV}; none: connect without credentials)")


def add_auth_argument(ap: argparse.ArgumentParser) -> None:
    """`--auth FILE`, defaulting to $JITFLEET_AUTH: the same option on every command that opens a session."""
    ap.add_argument("--auth", metavar="FILE", default=auth_from_env(), help=AUTH_HELP)


def add_bus_arguments(ap: argparse.ArgumentParser) -> None:
    """`--connect ENDPOINT`, `--ns NAME` and `--auth FILE`, with the same defaults and help on every command."""
    ap.add_argument("--connect", default=DEFAULT_ENDPOINT,
                    help=f"the fleet's Zenoh router endpoint (default {DEFAULT_ENDPOINT})")
    ap.add_argument("--ns", default=DEFAULT_NS,
                    help=f"fleet namespace: every key lives under jitfleet/<ns>/ (default {DEFAULT_NS})")
    add_auth_argument(ap)


def bus_from_args(a: argparse.Namespace, *, lease_ms: int | None = None,
                  connect_timeout_ms: int = 10000) -> BusConfig:
    """The BusConfig of parsed `add_bus_arguments` options."""
    return BusConfig(a.connect, a.ns, lease_ms, connect_timeout_ms, getattr(a, "auth", None))
