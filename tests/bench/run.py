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
import re
import sys
import time
from pathlib import Path

BENCHES = ["tests.bench.bench_solver", "tests.bench.bench_world", "tests.bench.bench_fleet",
           "tests.bench.bench_security",
           "tests.bench.bench_dashboard"]
FOOTER = re.compile(r"^\((tests\.bench\.\w+) took [^\n]*\)\n?", re.M)


def merge(old: str, new: dict[str, str]) -> str:
    """README text with the sections of the benchmarks in `new` replaced (or added, in BENCHES order) and
    every other section kept as it was. A section is the text up to and including its `(NAME took ...)` line."""
    start = 0
    head = None
    kept: dict[str, str] = {}
    for m in FOOTER.finditer(old):
        text = old[start:m.end()]
        if head is None:  # the header ends at the first section's heading
            i = text.find("\n## ")
            head, text = (text[:i + 1], text[i + 1:]) if i >= 0 else ("", text)
        kept[m.group(1)] = text.strip("\n") + "\n"  # the blank line between sections is the join's
        start = m.end()
    kept.update(new)
    return (head or "") + "\n".join(kept[n] for n in BENCHES if n in kept)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # `run [NAME...] [OPTIONS...]`: the names pick benchmarks, the options (from the first "-") go to each one
    cut = next((i for i, a in enumerate(argv) if a.startswith("-")), len(argv))
    only, extra = list(argv[:cut]), list(argv[cut:])
    sections, failed = [], []
    by_name: dict[str, str] = {}
    for name in BENCHES:
        if only and not any(o in name for o in only):
            continue
        print(f"== {name}", file=sys.stderr, flush=True)
        buf = io.StringIO()
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(name)
            with contextlib.redirect_stdout(buf):
                rc = mod.main(extra)
        except ModuleNotFoundError as e:
            print(f"   skipped: {e}", file=sys.stderr)
            continue
        out = buf.getvalue()
        print(out)
        sections.append(out.rstrip() + f"\n\n({name} took {time.perf_counter() - t0:.0f} s; exit {rc})\n")
        by_name[name] = sections[-1]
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
    readme = Path(__file__).with_name("README.md")
    if not only:
        readme.write_text("\n".join(header) + "\n".join(sections))
    elif by_name and readme.exists():  # `run.py bench_security`: only that section is replaced
        readme.write_text(merge(readme.read_text(), by_name))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
