"""Who may use which key: the fleet's roles and Zenoh access-control rules, generated from shared/keys.py.

Pure: builds the dicts `deploy/secrets.py` writes into the router's config (Zenoh's `access_control`
section, default deny). Zenoh rules cannot be templated per user, so each robot gets its own rules and
subject, generated here from the fleet's robot ids.

Roles (one user each; robots are users by their id):
- `coordinator`: publishes plan requests, assignments, events and world holds; serves task submission and
  status; reads registrations, reports and rows of every robot, the clock and the map; marks robots failed
  in the world.
- each robot `rN`: only its own liveliness token, registration, reports, rows, world commands, body
  (spawn/remove) and status queryable; it reads what every agent needs (plan requests, assignments, poses,
  clock, map, the world's status).
- `world`: publishes poses, clock, map and contacts; serves its status, control and body queryables; reads
  every robot's commands, holds and liveliness.
- `operator`: what the CLI, the launcher, scenarios and a dashboard use: submit, status, events, road and
  robot controls, holds, and reading the world's state.
- `viewer`: read-only: status (coordinator, world, agents) and events.

`ACCESS` decides, for EVERY member of `Keys`, which roles may do what on it (an empty table: nobody);
tests/shared/test_access.py fails when a key is added to `Keys` without an entry here.

Verbs (each a set of Zenoh messages on the ingress flow, from the client into the router, and on the egress
flow, from the router to the client):
- `pub`: put and delete it (and learn of its subscribers: a publisher sends only where one is declared);
  `sub`: subscribe to it (and receive its puts and deletes);
- `serve`: declare a queryable on it, receive queries, send replies;  `ask`: query it, receive replies;
- `token`: declare a liveliness token;  `watch`: subscribe to and query liveliness tokens.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable
from typing import Any

from shared.keys import Keys

COORDINATOR, WORLD, OPERATOR, VIEWER = "coordinator", "world", "operator", "viewer"
SERVICE_ROLES = (COORDINATOR, WORLD, OPERATOR, VIEWER)
ROUTER = "router"  # the routers' own name (certificate common name, usrpwd user of their links): not a robot id
SELF = "self"  # on a per-robot key: the robot the key names
AGENTS = "agents"  # every robot (on a per-robot key: every robot for every robot's key)

# verb -> (ingress messages, egress messages)
VERBS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # a publisher's session must learn of the subscribers (and a querier's of the queryables) to send at all
    "pub": (("put", "delete"), ("declare_subscriber",)),
    "sub": (("declare_subscriber",), ("put", "delete")),
    "serve": (("declare_queryable", "reply"), ("query",)),
    "ask": (("query",), ("reply", "declare_queryable")),
    "token": (("liveliness_token",), ()),
    "watch": (("declare_liveliness_subscriber", "liveliness_query"), ("liveliness_token", "reply")),
}

# Keys member -> {role: verbs}. Roles: the service roles, AGENTS, and SELF on a per-robot key.
ACCESS: dict[str, dict[str, tuple[str, ...]]] = {
    "root": {},  # the namespace prefix, never a message key
    # world
    "world_cmd": {SELF: ("pub",)},
    "world_cmd_all": {WORLD: ("sub",)},
    "world_poses": {WORLD: ("pub",), AGENTS: ("sub",), OPERATOR: ("sub",)},
    "world_clock": {WORLD: ("pub",), COORDINATOR: ("sub",), AGENTS: ("sub",), OPERATOR: ("sub",)},
    "world_contacts": {WORLD: ("pub",), OPERATOR: ("sub",)},
    "world_map": {WORLD: ("pub",), COORDINATOR: ("sub",), AGENTS: ("sub",), OPERATOR: ("sub",)},
    "world_hold": {COORDINATOR: ("pub",), OPERATOR: ("pub",), WORLD: ("sub",)},
    "world_status": {WORLD: ("serve",), AGENTS: ("ask",), OPERATOR: ("ask",), VIEWER: ("ask",)},
    "world_control": {WORLD: ("serve",), COORDINATOR: ("ask",), OPERATOR: ("ask",)},
    "world_body": {SELF: ("ask",)},
    "world_body_all": {WORLD: ("serve",)},
    # fleet
    "alive": {SELF: ("token",)},
    "alive_all": {COORDINATOR: ("watch",), WORLD: ("watch",), OPERATOR: ("watch",)},
    "coordinator_alive": {COORDINATOR: ("token",), AGENTS: ("watch",), OPERATOR: ("watch",)},
    # declared by the routers' own sessions, which access control does not filter: nobody else may
    "router_alive": {},
    "router_alive_all": {AGENTS: ("watch",), OPERATOR: ("watch",)},
    "agent_register": {SELF: ("pub",)},
    "agent_register_all": {COORDINATOR: ("sub",)},
    "agent_report": {SELF: ("pub",)},
    "agent_report_all": {COORDINATOR: ("sub",), OPERATOR: ("sub",)},
    "agent_status": {SELF: ("serve",), OPERATOR: ("ask",), VIEWER: ("ask",)},
    "plan_request": {COORDINATOR: ("pub",), AGENTS: ("sub",)},
    "plan_rows": {SELF: ("pub",)},
    "plan_rows_all": {COORDINATOR: ("sub",)},
    "assignment": {COORDINATOR: ("pub",), AGENTS: ("sub",), OPERATOR: ("sub",)},
    "tasks": {COORDINATOR: ("serve",), OPERATOR: ("ask",)},
    "status": {COORDINATOR: ("serve",), OPERATOR: ("ask",), VIEWER: ("ask",)},
    "control": {COORDINATOR: ("serve",), OPERATOR: ("ask",)},  # cancel, decommission, clear, roads
    "events": {COORDINATOR: ("pub",), OPERATOR: ("sub",), VIEWER: ("sub",)},
}


class AccessError(ValueError):
    """Robot ids that cannot be users (a role's name, a ':' or white space, a duplicate)."""


def key_members() -> list[str]:
    """Every public key of `Keys`: its properties and its methods (per-robot keys), in definition order."""
    out = []
    for name, member in vars(Keys).items():
        if name.startswith("_") or name == "ns":
            continue
        if isinstance(member, property) or inspect.isfunction(member):
            out.append(name)
    return out


def per_robot(name: str) -> bool:
    """True for a key that is a method of one robot id (e.g. `world_cmd(robot)`)."""
    return inspect.isfunction(vars(Keys)[name])


def users(robots: Iterable[str]) -> list[str]:
    """The fleet's users: the four service roles then each robot by its id; raises AccessError for bad ids."""
    robots = list(robots)
    bad = [r for r in robots if r in SERVICE_ROLES or r in (SELF, AGENTS, ROUTER) or not r
           or any(c in r for c in ":/*$?# \t\n")]
    dup = sorted({r for r in robots if robots.count(r) > 1})
    if bad or dup:
        raise AccessError("robot ids that cannot be users: "
                          + ", ".join([*(f"{r!r} (a role name or a bad character)" for r in bad),
                                       *(f"{r!r} (duplicate)" for r in dup)]))
    return [*SERVICE_ROLES, *robots]


def grants(ns: str, robots: Iterable[str]) -> dict[str, dict[str, list[str]]]:
    """user -> verb -> the key expressions it may use that way, for the fleet in namespace `ns`."""
    robots = list(robots)
    keys = Keys(ns)
    out: dict[str, dict[str, list[str]]] = {u: {} for u in users(robots)}

    def add(user: str, verbs: Iterable[str], key: str) -> None:
        for v in verbs:
            lst = out[user].setdefault(v, [])
            if key not in lst:
                lst.append(key)

    for name in key_members():
        table = ACCESS[name]
        member: Any = getattr(keys, name)
        for role, verbs in table.items():
            if per_robot(name):
                for rid in robots:
                    key = member(rid)
                    if role == SELF:
                        add(rid, verbs, key)
                    elif role == AGENTS:
                        for other in robots:
                            add(other, verbs, key)
                    else:
                        add(role, verbs, key)
            else:
                for user in (robots if role == AGENTS else [role]):
                    add(user, verbs, str(member))
    return out


def acl_config(ns: str, robots: Iterable[str], tls: bool = False) -> dict[str, Any]:
    """Zenoh's `access_control` section for the fleet: default deny, one policy per user.

    A user is matched by its user name (usrpwd) and, with `tls`, also by its certificate's common name
    (both must hold).

    With `tls`, another router of the fleet (the same config, linked with `jitfleet router --connect`) is
    matched by its certificate alone (common name ROUTER, signed by the fleet's CA) and may carry every
    message of the namespace both ways: each router enforces these rules on its own clients, so what a
    linked router forwards was allowed where it came in. The certificate alone, because on the link a
    router opened the other side proved nothing else (user/password authenticates only the opener);
    without TLS no router can prove who it is, and none is let in."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    g = grants(ns, robots)
    # the declarations a publisher (querier) is told of may be wildcards (`agent/*/register`): a rule allows
    # a declaration only when one of its key expressions includes the declared one, so list those too
    declared = {"pub": sorted({e for by in g.values() for e in by.get("sub", [])}),
                "ask": sorted({e for by in g.values() for e in by.get("serve", [])})}
    for user, by_verb in g.items():
        ids = []
        for verb, key_exprs in by_verb.items():
            ingress, egress = VERBS[verb]
            for flow, messages in (("ingress", ingress), ("egress", egress)):
                if not messages:
                    continue
                exprs = list(key_exprs)
                if flow == "egress" and verb in declared:
                    exprs += [e for e in declared[verb] if e not in exprs and any(_matches(e, k) for k in key_exprs)]
                rid = f"{user}.{verb}.{flow}"
                rules.append({"id": rid, "messages": list(messages), "flows": [flow], "permission": "allow",
                              "key_exprs": exprs})
                ids.append(rid)
        subject: dict[str, Any] = {"id": f"user.{user}", "usernames": [user]}
        if tls:
            subject["cert_common_names"] = [user]
        subjects.append(subject)
        if ids:
            policies.append({"id": f"policy.{user}", "rules": ids, "subjects": [subject["id"]]})
    if tls:
        every = sorted({m for ingress, egress in VERBS.values() for m in (*ingress, *egress)})
        rules.append({"id": f"{ROUTER}.link", "messages": every,
                      "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": [f"{Keys(ns).root}/**"]})
        subjects.append({"id": ROUTER, "cert_common_names": [ROUTER]})
        policies.append({"id": f"policy.{ROUTER}", "rules": [f"{ROUTER}.link"], "subjects": [ROUTER]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def allowed(ns: str, robots: Iterable[str], user: str, verb: str, key: str) -> bool:
    """True when `user` may `verb` the concrete `key` (a key expression listed for it, or one of its
    wildcards `*` / `**` matching it)."""
    return any(_matches(expr, key) for expr in grants(ns, robots).get(user, {}).get(verb, []))


def _matches(expr: str, key: str) -> bool:
    e, k = expr.split("/"), key.split("/")

    def go(i: int, j: int) -> bool:
        if i == len(e):
            return j == len(k)
        if e[i] == "**":
            return any(go(i + 1, jj) for jj in range(j, len(k) + 1))
        return j < len(k) and (e[i] == "*" or e[i] == k[j]) and go(i + 1, j + 1)

    return go(0, 0)

