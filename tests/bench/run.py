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

BENCHES = ["tests.bench.bench_solver", "tests.bench.bench_world", "tests.bench.bench_fleet",
           "tests.bench.bench_dashboard"]


def splice(readme: str, name: str, section: str) -> str:
    """`readme` with the section of benchmark `name` replaced by `section` (or appended): a section ends with
    its "(NAME took ...)" line and starts after the previous section's end (or the header)."""
    marker = f"({name} took "
    ends = [i for i in range(len(readme)) if readme.startswith("\n(tests.bench.", i)]
    bounds = []  # (start, end) of each section, end just past its closing line
    start = readme.find("\n## ")
    start = 0 if start < 0 else start + 1
    for i in ends:
        j = readme.find("\n", i + 1)
        end = len(readme) if j < 0 else j + 1
        bounds.append((start, end, readme[i + 1:end]))
        start = end
        while readme.startswith("\n", start):  # the blank lines between sections stay
            start += 1
    for a, b, line in bounds:
        if line.startswith(marker):
            return readme[:a] + section + readme[b:]
    return readme.rstrip("\n") + "\n\n" + section


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # `run [NAME...] [OPTIONS...]`: the names pick benchmarks, the options (from the first "-") go to each one
    cut = next((i for i, a in enumerate(argv) if a.startswith("-")), len(argv))
    only, extra = list(argv[:cut]), list(argv[cut:])
    sections, failed, ran = [], [], []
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
        ran.append((name, sections[-1]))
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
    elif readme.exists():  # `run NAME`: replace only the sections of the benchmarks that ran
        text = readme.read_text()
        for name, section in ran:
            text = splice(text, name, section)
        readme.write_text(text)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
