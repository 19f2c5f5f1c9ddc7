"""`make mutants`: mutation testing (mutmut, pinned in pyproject's `mutants` extra) of the checks the
project relies on most, each against only its own fast, non-integration tests.

    python -m tests.bench.bench_mutants [TARGET ...]      # prints the markdown section
    python -m tests.bench.run mutants                       # the same, written into tests/bench/README.md

Each target runs in a scratch copy of the working tree (runs/mutants/<target>/, where mutmut keeps its
`mutants/` folder and results), so the tree itself is never mutated. A surviving mutant is either killed
by a test or listed in EQUIVALENT below with why no test can tell it from the original; the section
lists any other survivor, and the run exits 1 when a target's score is under GOAL.
"""

from __future__ import annotations

import fnmatch
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRATCH = ROOT / "runs" / "mutants"
GOAL = 0.90
COPY = ["shared", "coordinator", "robot_agent", "sim2d", "deploy", "tests", "pyproject.toml"]
SOURCES = ["shared", "coordinator", "robot_agent", "sim2d", "deploy"]


@dataclass(frozen=True)
class Target:
    name: str
    files: tuple[str, ...]  # the first that exists is mutated (the layout before and after the restructure)
    functions: tuple[str, ...]  # fnmatch patterns over mutmut's mangled names after the module ("*": all)
    tests: tuple[str, ...]  # pytest arguments: the fast tests of this module
    what: str

    def file(self) -> str:
        for f in self.files:
            if (ROOT / f).exists():
                return f
        raise FileNotFoundError(f"{self.name}: none of {self.files}")

    def module(self) -> str:
        return self.file().removesuffix(".py").removesuffix("/__init__").replace("/", ".")


TARGETS = [
    Target("verifier", ("shared/verify.py",), ("*",),
           ("tests/shared/test_verify_negative.py",), "the independent plan verifier"),
    Target("masks", ("shared/costs.py",), ("x_first_row__*", "x_subsequent_rows__*", "x_skills_mask__*"),
           ("tests/coordinator/solver/test_masks.py",), "first-row and subsequent-row feasibility masks"),
    Target("ledger", ("coordinator/ledger.py",), ("*",),
           ("tests/coordinator/test_ledger.py", "tests/coordinator/test_ledger_crash.py", "-k", "not sigkill"),
           "the SQLite ledger (save, load, history, meta)"),
    Target("explanations", ("coordinator/solver/explanations.py", "coordinator/solver.py"),
           ("x_explain__*", "x__busy__*"),
           ("tests/coordinator/solver/test_explanations.py",), "the solver's rejection explanations"),
    Target("rounds", ("coordinator/rounds.py",),
           ("*ǁbegin_round__*", "*ǁadd_rows__*", "*ǁround_ready__*", "*ǁ_solve__*", "*ǁ_verified__*",
            "*ǁfinish_round__*", "*ǁshards__*"),
           ("tests/coordinator/test_rounds.py", "tests/coordinator/test_state.py"),
           "the coordinator's round handling (request, shards, rows, readiness, solve with its local recompute)"),
    Target("assembly", ("coordinator/assembly.py",), ("x_assemble__*",),
           ("tests/coordinator/test_rounds.py", "tests/coordinator/test_state.py"),
           "the problem assembled from the agents' rows, missing shard rows computed locally"),
    Target("map", ("coordinator/state.py",), ("*ǁon_map__*",),
           ("tests/coordinator/test_rounds.py", "tests/coordinator/test_state.py"), "map changes"),
    Target("expiry", ("coordinator/taskbook.py",), ("*ǁexpire_pending__*",),
           ("tests/coordinator/test_rounds.py", "tests/coordinator/test_state.py"), "expiry of pending submissions"),
]

_VERIFIED_CACHE = ("_verified only reuses the verdict _solve kept for (plan, problem); when the cache test fails it "
                   "computes the same verify(plan, problem), and (plan, other problem) is never kept")
_CONVERSION = "CostRows fields are already float64 arrays of length m (checked on decode and by add_rows)"

# Survivors no test can kill, keyed by (target, the mutated line as mutmut writes it), with why.
EQUIVALENT: dict[tuple[str, str], str] = {
    ("masks", "legs = task_legs(tasks, oracle) if (legs is None) or True else legs"):
        "`legs` is only ever task_legs(tasks, oracle) passed in to share it between rows: recomputing gives the same",
    ("masks", "with np.errstate(invalid=None):"): "errstate only silences a floating-point warning",
    ("masks", "return np.array([t.skills <= s for t in tasks], dtype=None)"): "an array of bools is bool anyway",
    ("masks", "return np.array([t.skills <= s for t in tasks], )"): "an array of bools is bool anyway",
    ("masks", "rows = np.asarray(list(rows), dtype=None)"):
        "row indices are ints (int64 anyway); an empty list returns before they index anything",
    ("masks", "rows = np.asarray(list(rows), )"):
        "row indices are ints (int64 anyway); an empty list returns before they index anything",
    ("masks", "if M == 0 and rows.size == 0:"):
        "rows index tasks, so M == 0 means no rows; no rows with M > 0 gives the same empty (0, M) result below",
    ("masks", 'if hasattr(None, "matrix"):'):
        "both branches compute the same distances (test_an_oracle_without_a_matrix_gives_the_same_rows)",
    ("masks", 'if hasattr(oracle, "XXmatrixXX"):'):
        "both branches compute the same distances (test_an_oracle_without_a_matrix_gives_the_same_rows)",
    ("masks", 'if hasattr(oracle, "MATRIX"):'):
        "both branches compute the same distances (test_an_oracle_without_a_matrix_gives_the_same_rows)",
    ("rounds", "want = set(rnd.request.shards.get(rows.robot, None))"):
        "every candidate has an entry in the shards (begin_round deals one to each, possibly empty)",
    ("rounds", "want = set(rnd.request.shards.get(rows.robot, ))"):
        "every candidate has an entry in the shards (begin_round deals one to each, possibly empty)",
    ("rounds", "plan = solve(problem, self.cfg.method, check=None)"): "None is as false as False",
    ("rounds", "plan = solve(problem, self.cfg.method, check=True)"):
        "solve's own check raises the same PlanRejected, caught by the same fallback",
    ("rounds", "plan = solve(problem, self.cfg.method, )"):
        "solve's own check (default True) raises the same PlanRejected, caught by the same fallback",
    ("rounds", "self._verdict = None"): "_verified then recomputes the same verify(plan, problem): a cache only",
    ("rounds", "if kept is not None and kept[1] is plan and kept[1] is problem:"): _VERIFIED_CACHE,
    ("rounds", "if kept is not None and kept[0] is not plan and kept[1] is problem:"): _VERIFIED_CACHE,
    ("rounds", "if kept is not None and kept[0] is plan and kept[2] is problem:"): _VERIFIED_CACHE,
    ("rounds", "if kept is not None and kept[0] is plan and kept[1] is not problem:"): _VERIFIED_CACHE,
    ("assembly", "sub[todo] = subsequent_rows(c, tasks, todo, oracles[ci], speed_factor, )"):
        "KAPPA is subsequent_rows' default kappa",
    ("explanations", "best = problem.robots[int(able[int(np.argmin(score))])].id if (len(able)) or True else None"):
        "a fleet_busy task is feasible alone, so some robot is always able",
    ("explanations", "first_late = cast(None, problem.first_late)  # set whenever first_distance is"):
        "typing.cast does nothing at run time",
    ("assembly", "todo = [k for k in range(m) if np.isnan(sub[k, 0])] if (m) or True else []"):
        "with m == 0 the range is empty either way",
    ("ledger", 'if self.path != "XX:memory:XX":'): "making the parent of ':memory:' (the current folder) is a no-op",
    ("ledger", 'if self.path != ":MEMORY:":'): "making the parent of ':memory:' (the current folder) is a no-op",
}


def _equivalent_by_rule(target: str, old: str, new: str) -> str | None:
    """Whole families of equivalent mutants, recognised from the original and the mutated line."""
    conversion = r"np\.asarray\(cr\.\w+, dtype=float\)\.reshape\(m\)|np\.asarray\(row, dtype=float\)"
    dropped = "dtype=None" in new or ".reshape(None)" in new or re.search(r"np\.asarray\((cr\.\w+|row), \)", new)
    if target == "assembly" and re.search(conversion, old) and dropped:
        return _CONVERSION
    if new != old and new.lower() == old.lower() and re.search(r"(?i)\b(select|insert|update|begin|commit|rollback|"
                                                               r"order by|excluded)\b", old):
        return "SQL keywords and SQLite identifiers are case-insensitive"
    return None


def _scratch(t: Target) -> Path:
    d = SCRATCH / t.name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis", ".pytest_cache")
    for item in COPY:
        src = ROOT / item
        if src.is_dir():
            shutil.copytree(src, d / item, ignore=ignore)
        else:
            shutil.copy2(src, d / item)
    tests = "\n    ".join(t.tests)
    (d / "setup.cfg").write_text(
        "[mutmut]\n"
        f"source_paths =\n    {chr(10).join('    ' + s for s in SOURCES).strip()}\n"
        f"only_mutate =\n    {t.file()}\n"
        f"pytest_add_cli_args_test_selection =\n    {tests}\n"
        "pytest_add_cli_args =\n    -p\n    no:cacheprovider\n    -p\n    no:randomly\n"
        "use_git_change_detection = False\n"
    )
    return d


def _mutmut(d: Path, *args: str, timeout: float) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("mutmut")
    env = dict(os.environ, PYTHONHASHSEED="0")
    return subprocess.run([str(exe), *args], cwd=d, env=env, capture_output=True, text=True, timeout=timeout)


def run_target(t: Target, timeout: float = 3600.0) -> dict:
    d = _scratch(t)
    t0 = time.perf_counter()
    patterns = [f"{t.module()}.{f}" for f in t.functions]
    run = _mutmut(d, "run", "--max-children", str(max(1, (os.cpu_count() or 2) - 1)), *patterns, timeout=timeout)
    res = _mutmut(d, "results", "--all", "true", timeout=600)
    status: dict[str, str] = {}
    for line in res.stdout.splitlines():
        m = re.match(r"\s+(\S+): (.+)$", line)
        if m and any(fnmatch.fnmatchcase(m.group(1), p) for p in patterns):
            status[m.group(1)] = m.group(2).strip()
    if not status:
        raise RuntimeError(f"{t.name}: no mutants found; mutmut said:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}")
    survivors = []
    for name, s in sorted(status.items()):
        if s in ("killed", "timeout", "caught by type check"):
            continue
        diff = _mutmut(d, "show", name, timeout=120).stdout
        added = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
        removed = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("-") and not ln.startswith("---")]
        line = added[0] if added else ""
        why = EQUIVALENT.get((t.name, line)) or _equivalent_by_rule(t.name, removed[0] if removed else "", line)
        survivors.append((name, s, line, why))
    killed = sum(1 for s in status.values() if s in ("killed", "timeout", "caught by type check"))
    equivalent = sum(1 for *_, why in survivors if why)
    return {"target": t, "total": len(status), "killed": killed, "equivalent": equivalent,
            "survivors": survivors, "seconds": time.perf_counter() - t0}


def section(results: list[dict]) -> str:
    out = ["## Mutation testing (`make mutants`: `python -m tests.bench.run mutants`)", "",
           "mutmut 3.8.1 on each module against only its own fast tests (scratch copies under runs/mutants/). "
           "Score = killed / (mutants - listed equivalent ones); goal >= 90 %.", "",
           "| target | module (functions) | tests | mutants | killed | equivalent | score | time |",
           "|---|---|---|---:|---:|---:|---:|---:|"]
    for r in results:
        t = r["target"]
        funcs = "all" if t.functions == ("*",) else ", ".join(f.strip("*").removeprefix("x_").rstrip("_")
                                                               for f in t.functions)
        denom = r["total"] - r["equivalent"]
        score = r["killed"] / denom if denom else 1.0
        r["score"] = score
        out.append(f"| {t.name} | `{t.file()}` ({funcs}) | {' '.join(t.tests)} | {r['total']} | {r['killed']} | "
                   f"{r['equivalent']} | {score:.1%} | {r['seconds']:.0f} s |")
    for r in results:
        if not r["survivors"]:
            continue
        out += ["", f"Survivors in {r['target'].name}:", ""]
        for name, s, line, why in r["survivors"]:
            out.append(f"- `{name}` ({s}): `{line}`: " + (f"equivalent: {why}" if why else "**not killed**"))
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    chosen = [t for t in TARGETS if not argv or t.name in argv]
    results = []
    for t in chosen:
        print(f"   mutants: {t.name} ({t.file()})", file=sys.stderr, flush=True)
        results.append(run_target(t))
    print(section(results))
    return 0 if all(r["score"] >= GOAL for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
