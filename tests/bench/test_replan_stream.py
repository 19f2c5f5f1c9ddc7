"""tests/bench/bench_replan.py's replay of the coordinator's two refresh policies, on a small stream: every
plan it compares passes the verifier (asserted inside); the inline policy solves at least every REFRESH-th
round from scratch in the round; the background one publishes the repair (or, checked, the better of it and
the full solve) and adopts background full solves only from REPLAN_FULL_BELOW tasks up, as rounds.py does.
Also its table of the distance Lagrangian's longer steps beside its default ones (`table_extend`)."""

from __future__ import annotations

import pytest

from coordinator.solver.incremental import REPLAN_FULL_BELOW
from tests.bench import bench_replan as br

MIX = {"arrival": 0.6, "cancellation": 0.3, "robot lost": 0.1}


@pytest.mark.parametrize("m", [40, REPLAN_FULL_BELOW + 10])
@pytest.mark.parametrize("refresh", br.REFRESH_POLICIES)
def test_the_stream_replays_each_policy(refresh, m):
    rows, refresh_cpu = br.stream(m, br.REFRESH + 2, 3, 3, MIX, lambda msg: None, refresh)
    assert len(rows) == br.REFRESH + 2 and {r[0] for r in rows} <= set(MIX)
    since = 0
    for (kind, cpu, _wall, full_cpu, round_cpu, _dr, _dj, _drift, adopted, _grew, _known, checked, probe, said,
         _extra) in rows:
        assert cpu > 0 and full_cpu > 0
        assert probe == 0 or (kind == "cancellation" and m >= REPLAN_FULL_BELOW)  # the fleet probe's rounds
        assert (said is None) == (probe == 0) and (not said or checked)  # a yes checks the repair at once
        if refresh == "background" or not adopted:  # the repair (and probe), plus the full solve when checked
            assert round_cpu == (cpu + probe + full_cpu if checked else cpu + probe)
        elif not checked:  # inline, the periodic one: the full solve instead of the repair
            assert round_cpu == full_cpu
        since = 0 if adopted and refresh == "inline" else since + 1
        assert since < br.REFRESH or refresh == "background"
    if refresh == "inline" or m < REPLAN_FULL_BELOW:  # nothing goes to the background solver below the threshold
        assert refresh_cpu == [] and (refresh == "inline" or not any(r[8] for r in rows))
    else:
        assert len(refresh_cpu) >= sum(r[8] for r in rows)  # (two may land between the same two events)
        assert bool(refresh_cpu) == any(r[8] for r in rows)


def test_the_lagrangian_table_compares_both_step_rules_and_puts_the_constant_back():
    from coordinator.solver import lagrangians

    before = lagrangians.DISTANCE_EXTEND
    (row,) = br.table_extend([(240, [4])], lambda m: None)[2:]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:3] == ["240", "1 (4-4)", "1"]  # seed 4 plans differently (tests/coordinator/solver/test_solver.py)
    assert float(cells[3].split()[0]) < -3.0 and cells[4] == "0"
    assert lagrangians.DISTANCE_EXTEND == before


def test_the_seeds_table_counts_the_probes_verdicts_against_the_full_solves():
    lines = br.table_seeds([3], lambda msg: None, REPLAN_FULL_BELOW + 10, br.REFRESH + 2)
    assert len(lines) == 3 and lines[2].startswith("| 3 | ")
    cells = [c.strip() for c in lines[2].strip("|").split("|")]
    arrivals, more, above, cancellations = int(cells[1]), int(cells[2]), int(cells[3]), int(cells[5])
    yes, right, missed = (int(x) for x in cells[6].split(" / "))
    assert arrivals + cancellations <= br.REFRESH + 2 and more <= arrivals and above <= arrivals
    assert right <= yes <= cancellations and missed <= cancellations - yes
