"""tests/bench/run.py's README splice: `run NAME` replaces only that benchmark's section, or appends it."""

from __future__ import annotations

from tests.bench.run import splice

README = ("# Benchmarks\n\nheader\n## A\n\nfigures a\n\n(tests.bench.bench_a took 3 s; exit 0)\n\n"
          "### B\n\nfigures b\n\n(tests.bench.bench_b took 4 s; exit 0. a note)\n")


def test_splice_replaces_only_the_named_section():
    new = "## A again\n\nnew a\n\n(tests.bench.bench_a took 5 s; exit 0)\n"
    out = splice(README, "tests.bench.bench_a", new)
    assert out == "# Benchmarks\n\nheader\n" + new + README[README.index("\n### B") :]
    out = splice(README, "tests.bench.bench_b", "B2\n\n(tests.bench.bench_b took 1 s; exit 1)\n")
    assert out == README[: README.index("### B")] + "B2\n\n(tests.bench.bench_b took 1 s; exit 1)\n"
    assert "figures b" not in out and "figures a" in out


def test_splice_appends_a_new_section():
    out = splice(README, "tests.bench.bench_c", "## C\n\n(tests.bench.bench_c took 2 s; exit 0)\n")
    assert out == README + "\n## C\n\n(tests.bench.bench_c took 2 s; exit 0)\n"
