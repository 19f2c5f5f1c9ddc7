"""`make bench`: run every benchmark and write their tables to tests/bench/README.md.

Each benchmark module has `main(argv) -> int` printing a markdown section. Figures are measured in
this run on this machine; compare ratios measured side by side, not absolute times across machines.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import platform
import sys
import time
from pathlib import Path

BENCHES = ["tests.bench.bench_solver", "tests.bench.bench_world", "tests.bench.bench_fleet"]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    only = [a for a in argv if not a.startswith("-")]
    sections, failed = [], []
    for name in BENCHES:
        if only and not any(o in name for o in only):
            continue
        print(f"== {name}", file=sys.stderr, flush=True)
        buf = io.StringIO()
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(name)
            with contextlib.redirect_stdout(buf):
                rc = mod.main([])
        except ModuleNotFoundError as e:
            print(f"   skipped: {e}", file=sys.stderr)
            continue
        out = buf.getvalue()
        print(out)
        sections.append(out.rstrip() + f"\n\n({name} took {time.perf_counter() - t0:.0f} s; exit {rc})\n")
        if rc:
            failed.append(name)
    header = [
        "# Benchmarks",
        "",
        "Written by `make bench` (`python -m tests.bench.run`), on "
        f"{time.strftime('%Y-%m-%d')}: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}. Absolute times on this 2-core machine are noisy (other jobs share "
        "it); the ratios are measured side by side in one run. A benchmark exits non-zero when it misses a target "
        "it checks, and says which.",
        "",
    ]
    if not only:
        Path(__file__).with_name("README.md").write_text("\n".join(header) + "\n".join(sections))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
