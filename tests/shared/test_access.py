"""The fleet's roles and access rules (shared/access.py), derived from the one key registry (shared/keys.py)."""

from __future__ import annotations

import pytest

from shared.access import (
    ACCESS,
    AGENTS,
    SELF,
    SERVICE_ROLES,
    VERBS,
    AccessError,
    acl_config,
    allowed,
    grants,
    key_members,
    users,
)
from shared.keys import Keys

K = Keys("t")
ROBOTS = ["r1", "r2"]


def test_every_key_of_the_registry_has_a_rule_deciding_who_may_use_it():
    members = key_members()
    assert "world_cmd" in members and "assignment" in members  # the introspection finds methods and properties
    missing = [m for m in members if m not in ACCESS]
    stale = [m for m in ACCESS if m not in members]
    assert not missing, f"keys without an access rule in shared/access.py ACCESS: {missing}"
    assert not stale, f"ACCESS names keys that shared/keys.py no longer has: {stale}"


def test_a_key_added_to_the_registry_without_a_rule_is_caught(monkeypatch):
    monkeypatch.setattr(Keys, "new_topic", property(lambda self: f"{self.root}/new"), raising=False)
    assert "new_topic" in key_members()
    assert "new_topic" not in ACCESS


def test_roles_and_verbs_in_the_table_are_known():
    for name, table in ACCESS.items():
        for role, verbs in table.items():
            assert role in (*SERVICE_ROLES, SELF, AGENTS), (name, role)
            assert set(verbs) <= set(VERBS), (name, verbs)


@pytest.mark.parametrize("user,verb,key,ok", [
    ("coordinator", "pub", K.assignment, True),
    ("r1", "pub", K.assignment, False),
    ("r1", "sub", K.assignment, True),
    ("r1", "pub", K.plan_rows("r1"), True),
    ("r1", "pub", K.plan_rows("r2"), False),
    ("r1", "pub", K.world_cmd("r1"), True),
    ("r1", "pub", K.world_cmd("r2"), False),
    ("r1", "ask", K.world_control, False),  # no road closures, no failing other robots
    ("r1", "ask", K.world_body("r1"), True),
    ("r1", "ask", K.world_body("r2"), False),
    ("r1", "ask", K.tasks, False),
    ("r1", "token", K.alive("r1"), True),
    ("r1", "token", K.alive("r2"), False),
    ("r1", "serve", K.agent_status("r1"), True),
    ("r1", "serve", K.agent_status("r2"), False),
    ("viewer", "ask", K.tasks, False),
    ("viewer", "ask", K.status, True),
    ("viewer", "sub", K.events, True),
    ("viewer", "pub", K.world_hold, False),
    ("operator", "ask", K.tasks, True),
    ("operator", "ask", K.world_control, True),
    ("operator", "pub", K.assignment, False),
    ("world", "sub", K.world_cmd("r2"), True),  # through world_cmd_all
    ("world", "pub", K.world_cmd("r2"), False),
    ("world", "serve", K.world_control, True),
    ("coordinator", "serve", K.tasks, True),
    ("coordinator", "pub", K.world_cmd("r1"), False),
    ("operator", "ask", K.control, True),  # cancel, decommission, clear, roads
    ("viewer", "ask", K.control, False),
    ("r1", "ask", K.control, False),
    ("coordinator", "serve", K.control, True),
])
def test_least_privilege(user, verb, key, ok):
    assert allowed("t", ROBOTS, user, verb, key) is ok


def test_a_robot_may_use_only_its_own_per_robot_keys():
    g = grants("t", ROBOTS)
    shared = {Keys("t").router_alive_all}  # which routers serve the fleet: no robot's data
    own = [k for keys in g["r1"].values() for k in keys if ("/r2" in k or "*" in k) and k not in shared]
    assert own == [], own


def test_acl_config_is_default_deny_with_one_policy_and_subject_per_user():
    acl = acl_config("t", ROBOTS, tls=True)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    *people, router = acl["subjects"]
    assert [s["usernames"] for s in people] == [[u] for u in users(ROBOTS)]
    assert all(s["cert_common_names"] == s["usernames"] for s in people)
    assert router == {"id": "router", "cert_common_names": ["router"]}  # another router: by its certificate
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    for p in acl["policies"]:
        assert set(p["rules"]) <= set(ids)
    assert "cert_common_names" not in acl_config("t", ROBOTS)["subjects"][0]


def test_with_tls_a_linked_router_may_carry_every_message_of_the_namespace_and_nothing_else():
    acl = acl_config("t", ROBOTS, tls=True)
    (policy,) = [p for p in acl["policies"] if p["subjects"] == ["router"]]
    (rule,) = [r for r in acl["rules"] if r["id"] in policy["rules"]]
    assert rule["key_exprs"] == [f"{Keys('t').root}/**"] and set(rule["flows"]) == {"ingress", "egress"}
    assert set(rule["messages"]) == {m for ingress, egress in VERBS.values() for m in (*ingress, *egress)}
    plain = acl_config("t", ROBOTS)  # without TLS no router can prove who it is: none is let in
    assert all("router" not in s["id"] for s in plain["subjects"]) and len(plain["policies"]) == len(users(ROBOTS))


@pytest.mark.parametrize("robots", [["operator"], ["router"], ["r:1"], ["r 1"], ["r1", "r1"], [""]])
def test_robot_ids_that_cannot_be_users_are_refused_with_a_reason(robots):
    with pytest.raises(AccessError, match="cannot be users"):
        users(robots)
