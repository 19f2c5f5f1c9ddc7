"""tests/bench/bench_replan.py's replay of the coordinator's two refresh policies, on a small stream: every
plan it compares passes the verifier (asserted inside), the inline policy solves every REFRESH-th round from
scratch, and the background one sends only repaired rounds, so its published plan is the replan."""

from __future__ import annotations

import pytest

from tests.bench import bench_replan as br

MIX = {"arrival": 0.6, "cancellation": 0.3, "robot lost": 0.1}


@pytest.mark.parametrize("refresh", br.REFRESH_POLICIES)
def test_the_stream_replays_each_policy(refresh):
    rows = br.stream(40, br.REFRESH + 2, 3, 3, MIX, lambda m: None, refresh)
    assert len(rows) == br.REFRESH + 2 and {r[0] for r in rows} <= set(MIX)
    for kind, cpu, wall, full_cpu, round_cpu, d_robots, d_rejected, drift, adopted, grew, known in rows:
        assert cpu > 0 and full_cpu > 0 and round_cpu >= cpu
        if refresh == "inline" and not adopted:  # a round without a full solve publishes its repair
            assert round_cpu == cpu
    if refresh == "inline":  # at least every REFRESH-th round is solved from scratch in the round
        since = 0
        for r in rows:
            since = 0 if r[8] else since + 1
            assert since < br.REFRESH
            if r[8] and r[9] <= 0:  # the periodic one, not the check of a grown repair: the full solve itself
                assert r[4] == r[3] and r[5:7] == (0, 0)
