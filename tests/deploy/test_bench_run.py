"""tests/bench/run.py: a full `make bench` keeps the mutation-testing section it did not run; naming that
benchmark (`make mutants`) runs it alone and replaces only its section."""

from __future__ import annotations

import types

from tests.bench import run

OLD = ("# Benchmarks\n\nheader\n## A\n\nold a\n\n(tests.bench.bench_solver took 3 s; exit 0)\n\n"
       "## Mutation testing (`make mutants`)\n\nold m\n\n(tests.bench.bench_mutants took 9 s; exit 0)\n")


def _fake(monkeypatch, tmp_path, ran):
    def module(name):
        return types.SimpleNamespace(main=lambda argv: ran.append(name) or print(f"## {name} new") or 0)
    monkeypatch.setattr(run.importlib, "import_module", module)
    monkeypatch.setattr(run, "__file__", str(tmp_path / "run.py"))
    (tmp_path / "README.md").write_text(OLD)


def test_a_full_run_skips_the_mutants_and_keeps_their_last_section(monkeypatch, tmp_path):
    ran: list[str] = []
    _fake(monkeypatch, tmp_path, ran)
    assert run.main([]) == 0
    text = (tmp_path / "README.md").read_text()
    assert ran == run.BENCHES and "tests.bench.bench_mutants" not in ran
    assert "old a" not in text and "## tests.bench.bench_solver new" in text
    assert text.rstrip().endswith("(tests.bench.bench_mutants took 9 s; exit 0)") and "old m" in text


def test_make_mutants_runs_only_them_and_replaces_only_their_section(monkeypatch, tmp_path):
    ran: list[str] = []
    _fake(monkeypatch, tmp_path, ran)
    assert run.main(["mutants"]) == 0
    text = (tmp_path / "README.md").read_text()
    assert ran == ["tests.bench.bench_mutants"]
    assert "old a" in text and "old m" not in text and "## tests.bench.bench_mutants new" in text
