"""How many examples a property test draws: its own CI number, or JITFLEET_HYPOTHESIS_EXAMPLES in the
random search (tests/bench/bench_properties.py)."""

from __future__ import annotations

import os


def examples(n: int) -> int:
    return int(os.environ.get("JITFLEET_HYPOTHESIS_EXAMPLES", n))
