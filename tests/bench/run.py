"""`make bench`: run every benchmark and write their tables to tests/bench/README.md.

Each benchmark module has `main(argv) -> int` printing a markdown section. Figures are measured in
this run on this machine; compare ratios measured side by side, not absolute times across machines.

`python -m tests.bench.run NAME ... [OPTIONS]` runs only the benchmarks whose module name contains a NAME,
passes the options on, and replaces just their sections in the README. EXTRA benchmarks (mutation testing:
`make mutants`) run only when named; a full `make bench` keeps their last section.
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
           "tests.bench.bench_security", "tests.bench.bench_dashboard", "tests.bench.bench_properties",
           "tests.bench.bench_fuzz", "tests.bench.bench_chaos"]
EXTRA = ["tests.bench.bench_mutants"]  # long: only when named (`make mutants`)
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
    return (head or "") + "\n".join(kept[n] for n in BENCHES + EXTRA if n in kept)


def _sections(text: str) -> dict[str, str]:
    """The README's sections by the benchmark that wrote them (the name in their `(NAME took ...)` line)."""
    out, start = {}, 0
    for m in FOOTER.finditer(text):
        chunk = text[start:m.end()]
        i = chunk.find("## ")
        out[m.group(1)] = (chunk[i:] if i >= 0 else chunk).strip("\n") + "\n"
        start = m.end()
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # `run [NAME...] [OPTIONS...]`: the names pick benchmarks, the options (from the first "-") go to each one
    cut = next((i for i, a in enumerate(argv) if a.startswith("-")), len(argv))
    only, extra = list(argv[:cut]), list(argv[cut:])
    if "-h" in extra or "--help" in extra:  # help text to the terminal, never into the README
        if not only:
            print(__doc__.strip() + "\n\nbenchmarks: " + ", ".join(n.rsplit(".", 1)[1] for n in BENCHES)
                  + "; only when named: " + ", ".join(n.rsplit(".", 1)[1] for n in EXTRA))
            return 0
        for name in BENCHES + EXTRA:
            if any(o in name for o in only):
                print(f"== {name}")
                with contextlib.suppress(SystemExit):
                    importlib.import_module(name).main(extra)
        return 0
    sections, failed = [], []
    by_name: dict[str, str] = {}
    for name in BENCHES + EXTRA:
        if (not only and name in EXTRA) or (only and not any(o in name for o in only)):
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
    old = readme.read_text() if readme.exists() else ""
    if not only:  # a full run: every section anew, but the last EXTRA ones (not run) are kept
        kept = {n: s for n, s in _sections(old).items() if n in EXTRA}
        readme.write_text("\n".join(header) + "\n".join([*sections, *(kept[n] for n in EXTRA if n in kept)]))
    elif by_name:  # `run.py bench_security`: only that section is replaced
        readme.write_text(merge(old, by_name) if old else "\n".join(header) + "\n".join(sections))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
