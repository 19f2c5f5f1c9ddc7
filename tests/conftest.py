"""Suite-wide settings: hypothesis runs derandomised (one fixed seed, echoed in the header and the summary).

`make test` draws the same examples on every run (HYPOTHESIS_SEED, no example database); the random
search with fresh seeds and more examples is `make bench` (tests/bench/bench_properties.py), which
passes its own `--hypothesis-seed` and `--hypothesis-profile=search`.
"""

from __future__ import annotations

import os

from hypothesis import settings

HYPOTHESIS_SEED = 1515  # also in pyproject's addopts (--hypothesis-seed), which is what applies it

settings.register_profile("ci", database=None, print_blob=True)
settings.register_profile("search", database=None, print_blob=True)
settings.load_profile(os.environ.get("JITFLEET_HYPOTHESIS_PROFILE", "ci"))


def _seed_line(config) -> str:
    seed = config.getoption("hypothesis_seed", default=None)
    how = "fixed" if str(seed) == str(HYPOTHESIS_SEED) else "given on the command line"
    return (f"hypothesis seed: {seed} ({how}; profile {settings.get_current_profile_name()!r}; "
            f"the random search is `make bench`)")


def pytest_report_header(config):
    return _seed_line(config)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    terminalreporter.write_line(_seed_line(config))
