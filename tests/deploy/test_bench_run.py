"""tests/bench/run.py: a partial run replaces only its own sections of the README; a full run keeps the
mutation-testing section it did not run."""

from __future__ import annotations

from tests.bench.run import merge, split_sections

OLD = "# Benchmarks\n\nheader\n## A (a)\n\nold a\n\n### sub\nx\n## Mutation testing (`make mutants`)\n\nold m\n"


def test_split_keeps_subsections_inside_their_section():
    head, secs = split_sections(OLD)
    assert head == "# Benchmarks\n\nheader\n"
    assert secs == ["## A (a)\n\nold a\n\n### sub\nx\n", "## Mutation testing (`make mutants`)\n\nold m\n"]


def test_a_partial_run_replaces_only_its_section_and_appends_new_ones():
    out = merge(OLD, ["## Mutation testing (`make mutants`)\n\nnew m\n", "## B (b)\n\nnew b\n"], keep_others=True)
    assert out == ["## A (a)\n\nold a\n\n### sub\nx\n", "## Mutation testing (`make mutants`)\n\nnew m\n",
                   "## B (b)\n\nnew b\n"]


def test_a_full_run_writes_its_sections_and_keeps_only_the_mutants_one():
    out = merge(OLD + "## Gone (g)\n\nstale\n", ["## A (a)\n\nnew a\n"], keep_others=False)
    assert out == ["## A (a)\n\nnew a\n", "## Mutation testing (`make mutants`)\n\nold m\n"]
