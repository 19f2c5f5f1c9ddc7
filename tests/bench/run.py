"""`make bench`: run every benchmark and write their tables to tests/bench/README.md.

Each benchmark module has `main(argv) -> int` printing a markdown section. Figures are measured in
this run on this machine; compare ratios measured side by side, not absolute times across machines.

`python -m tests.bench.run NAME ...` runs only the benchmarks whose module name contains a NAME and
replaces just their sections in the README (the others are kept). EXTRA benchmarks (mutation testing:
`make mutants`) run only when named; a full `make bench` keeps their last section.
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
           "tests.bench.bench_properties"]
EXTRA = ["tests.bench.bench_mutants"]  # long: only when named (`make mutants`)
README = Path(__file__).with_name("README.md")


def split_sections(text: str) -> tuple[str, list[str]]:
    """(the header, the "## " sections in order), each section from its title line to the next one."""
    head, sections = [], []
    for line in text.splitlines(keepends=True):
        if line.startswith("## "):
            sections.append(line)
        elif sections:
            sections[-1] += line
        else:
            head.append(line)
    return "".join(head), sections


def _title(section: str) -> str:
    return section.split("\n", 1)[0]


def merge(old: str, new_sections: list[str], keep_others: bool) -> list[str]:
    """The old README's sections with `new_sections` put in place of the ones of the same title; other new
    ones appended. Without keep_others only sections of EXTRA benchmarks survive from the old file."""
    _, old_sections = split_sections(old)
    by_title = {_title(s): s for s in new_sections}
    out, used = [], set()
    for s in old_sections:
        t = _title(s)
        if t in by_title:
            out.append(by_title[t])
            used.add(t)
        elif keep_others or "make mutants" in t:
            out.append(s)
    if not keep_others:  # a full run: its own sections in BENCHES order, then what was kept
        kept = [s for s in out if _title(s) not in by_title]
        return new_sections + [s.rstrip("\n") + "\n" for s in kept]
    return out + [s for s in new_sections if _title(s) not in used]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    only = [a for a in argv if not a.startswith("-")]
    sections, failed = [], []
    for name in BENCHES + EXTRA:
        if (not only and name in EXTRA) or (only and not any(o in name for o in only)):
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
    old = README.read_text() if README.exists() else ""
    if not only:
        README.write_text("\n".join(header) + "\n".join(merge(old, sections, keep_others=False)))
    elif sections:
        head = split_sections(old)[0] or "\n".join(header)
        README.write_text(head + "\n".join(s.rstrip("\n") + "\n" for s in merge(old, sections, keep_others=True)))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
