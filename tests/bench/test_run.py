"""tests/bench/run.py: `run NAME [OPTIONS]` replaces only that benchmark's README section (or adds it) and
passes the options on."""

from __future__ import annotations

from tests.bench import run

README = ("# Benchmarks\n\nheader\n## A\n\nfigures a\n\n(tests.bench.bench_solver took 3 s; exit 0)\n\n"
          "### B\n\nfigures b\n\n(tests.bench.bench_fleet took 4 s; exit 0. a note)\n")


def test_merge_replaces_only_the_named_section_and_adds_a_new_one():
    new = "## A again\n\nnew a\n\n(tests.bench.bench_solver took 5 s; exit 0)\n"
    out = run.merge(README, {"tests.bench.bench_solver": new})
    assert "figures a" not in out and "new a" in out and "figures b" in out and "a note" in out
    d = "## D\n\n(tests.bench.bench_dashboard took 2 s; exit 0)\n"
    out = run.merge(README, {"tests.bench.bench_dashboard": d})
    assert out.startswith(README.rstrip("\n")) and out.endswith(d)


def test_options_after_the_names_go_to_the_benchmark(monkeypatch, tmp_path):
    import types

    got = []
    fake = types.SimpleNamespace(main=lambda argv: got.append(argv) or print("## D") or 0)
    monkeypatch.setattr(run.importlib, "import_module", lambda name: fake)
    monkeypatch.setattr(run, "__file__", str(tmp_path / "run.py"))
    (tmp_path / "README.md").write_text(README)
    assert run.main(["dashboard", "--runs", "1", "--agents", "5"]) == 0
    assert got == [["--runs", "1", "--agents", "5"]]
    assert "## D" in (tmp_path / "README.md").read_text() and "figures b" in (tmp_path / "README.md").read_text()


def test_help_goes_to_the_terminal_and_leaves_the_readme_alone(monkeypatch, tmp_path, capsys):
    import argparse
    import types

    def bench_main(argv):
        argparse.ArgumentParser(description="the fake bench").parse_args(argv)
        return 0

    monkeypatch.setattr(run.importlib, "import_module", lambda name: types.SimpleNamespace(main=bench_main))
    monkeypatch.setattr(run, "__file__", str(tmp_path / "run.py"))
    (tmp_path / "README.md").write_text(README)
    assert run.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "replaces just their sections" in out and "bench_chaos" in out and "bench_mutants" in out
    assert run.main(["dashboard", "--help"]) == 0
    assert "the fake bench" in capsys.readouterr().out
    assert (tmp_path / "README.md").read_text() == README
