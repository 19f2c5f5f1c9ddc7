"""The bus's QoS table (shared/bus/qos.py) and the per-publisher sequence gaps (shared/bus/seq.py)."""

from __future__ import annotations

import pytest
import zenoh

from shared.bus import qos
from shared.bus.qos import LEGACY, TUNED, Role
from shared.bus.seq import SeqGaps


def test_every_role_has_a_setting_in_both_profiles():
    assert set(TUNED) == set(Role) == set(LEGACY)


def test_tuned_never_mixes_block_and_drop_on_one_priority():
    # zenoh#2584: a BLOCK message waiting for room holds its priority's pipeline and stalls DROP traffic
    # of that priority. Queries and replies are BLOCK at DATA: so DATA carries no DROP publisher either.
    by_priority: dict = {}  # zenoh's enums are not hashable: keyed by int(priority), str(congestion)
    for q in TUNED.values():
        by_priority.setdefault(int(q.priority), set()).add(str(q.congestion))
    by_priority.setdefault(int(zenoh.Priority.DATA), set()).add(str(zenoh.CongestionControl.BLOCK))
    mixed = {p: c for p, c in by_priority.items() if len(c) > 1}
    assert not mixed, mixed


def test_tuned_orders_commands_and_state_ahead_of_rows():
    def p(role: Role) -> int:
        return int(TUNED[role].priority)  # a lower value is served first

    assert p(Role.COMMAND) < p(Role.STATE) < p(Role.PLAN) < p(Role.ROWS) < p(Role.EVENT)
    assert p(Role.ROWS) == p(Role.REPORT)
    for role in (Role.PLAN, Role.ROWS, Role.REPORT):  # what a round or the ledger cannot lose
        assert TUNED[role].congestion == zenoh.CongestionControl.BLOCK
    for role in (Role.COMMAND, Role.STATE, Role.EVENT):  # newest-wins, or observers that must not hold us
        assert TUNED[role].congestion == zenoh.CongestionControl.DROP
    assert TUNED[Role.COMMAND].express


def test_legacy_is_zenoh_defaults():
    assert {(int(q.priority), str(q.congestion), q.express) for q in LEGACY.values()} == {
        (int(zenoh.Priority.DEFAULT), str(zenoh.CongestionControl.DEFAULT), False)}


def test_profile_from_environment(monkeypatch):
    monkeypatch.delenv(qos.PROFILE_ENV, raising=False)
    assert qos.profile() == "tuned" and qos.qos(Role.ROWS) == TUNED[Role.ROWS]
    monkeypatch.setenv(qos.PROFILE_ENV, "Legacy")
    assert qos.profile() == "legacy" and qos.qos(Role.ROWS) == LEGACY[Role.ROWS]
    monkeypatch.setenv(qos.PROFILE_ENV, "fast")
    with pytest.raises(ValueError, match="JF_BUS_PROFILE='fast'.*tuned, legacy"):
        qos.profile()


def test_runtime_threads_only_in_tuned_never_over_the_users_and_not_inherited(monkeypatch):
    import os
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    monkeypatch.setenv(qos.PROFILE_ENV, "legacy")
    with qos.runtime_env():
        assert "ZENOH_RUNTIME" not in os.environ
    monkeypatch.setenv(qos.PROFILE_ENV, "tuned")
    with qos.runtime_env():
        assert os.environ["ZENOH_RUNTIME"] == qos.RUNTIME
    assert "ZENOH_RUNTIME" not in os.environ  # children started later choose their own
    monkeypatch.setenv("ZENOH_RUNTIME", "(app: (worker_threads: 3))")
    with qos.runtime_env():
        assert os.environ["ZENOH_RUNTIME"] == "(app: (worker_threads: 3))"
    assert os.environ["ZENOH_RUNTIME"] == "(app: (worker_threads: 3))"


def test_seq_gaps_counts_lost_messages_per_source():
    g = SeqGaps()
    assert [g.see("a", s) for s in (1, 2, 5, 6)] == [0, 0, 2, 0]
    assert g.see("b", 3) == 0  # the first one seen from a source: nothing known before it
    assert g.see("b", 4) == 0
    assert (g.lost, g.lost_by, g.received) == (2, {"a": 2}, 6)


def test_seq_gaps_restart_duplicate_and_unnumbered_are_not_losses():
    g = SeqGaps()
    g.see("a", 7)
    assert g.see("a", 7) == 0  # duplicate
    assert g.see("a", 1) == 0  # the agent restarted: its counter starts again
    assert g.see("a", 2) == 0
    assert g.see("a", 0) == 0  # an old agent that does not number its rows
    assert g.lost == 0


def _shm(c: zenoh.Config) -> bool:
    import json
    return bool(json.loads(c.get_json("transport/shared_memory/enabled")))


def test_tuned_turns_shared_memory_off_on_every_session_and_legacy_keeps_zenohs_default(monkeypatch, tmp_path):
    from shared.bus.session import client_config, router_config

    fragment = tmp_path / "router.json5"
    fragment.write_text("{}")
    monkeypatch.setenv(qos.PROFILE_ENV, "tuned")
    assert not _shm(client_config()) and not _shm(router_config()) and not _shm(router_config(config=str(fragment)))
    monkeypatch.setenv(qos.PROFILE_ENV, "legacy")
    assert _shm(client_config()) and _shm(router_config()) and _shm(zenoh.Config())
    assert set(qos.SESSION_CONFIG) == set(qos.PROFILES)
