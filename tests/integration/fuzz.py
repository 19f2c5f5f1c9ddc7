"""Fuzz every handler of a running fleet (issue 11): one code path for the CI test
(tests/integration/test_fuzz.py) and the bench (tests/bench/bench_fuzz.py).

`TARGETS` names, for every key of shared/keys.py that a fleet process subscribes to, answers or watches,
who receives it and how to make bad messages for it; `ALIASES` are the wildcards those processes declare
(covered by the per-robot key they match) and `EXEMPT` the keys no fleet process listens to, with the
reason. `uncovered()` is what a new key without a strategy would show up in (the tests fail on it).

Messages are drawn with hypothesis (`draw`: a fixed seed, generation only) in categories:
  garbage      random bytes, msgpack that is no jitfleet message, an unknown kind, a wrong schema version
  truncated    a valid message cut short
  mistyped     one field of a valid message given a value of another type
  oversized    msgpack headers claiming more than the decoder's bounds (shared/wire.py), a string longer
               than MAX_STR_LEN, a payload over MAX_MESSAGE_BYTES (the last two: a few per key)
  nonfinite    one float field NaN or +-inf (where inf means nothing)
  negative     one field that is a count, a duration or a size made negative
  unknown_id   a well-formed message naming a robot, task, coordinator or body nobody has
  stale_epoch  a well-formed message of an older plan or map
  replay       a real message captured from the fleet's own traffic, sent again, out of order
Every category but replay is bad by construction: a put must be counted as a bad message by each
receiver (the coordinator's `bad_message` events carry the key and a count; agents and the world count
per key in their status replies, AgentStatus/WorldStatus.bad_messages), a query must be answered with an
error reply or a refusal. A replay may be accepted (it is the fleet's own message) but must not crash
anyone. A mutation that still decodes (e.g. None for an optional field) is counted `still_valid` and not
expected to be refused.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import zenoh
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from shared.access import key_members
from shared.costs import KAPPA
from shared.keys import Keys
from shared.msgs_fleet import (
    AgentReport,
    AgentStatus,
    Assignment,
    ControlRequest,
    ControlResult,
    CostRows,
    FleetEvent,
    Hello,
    PlanRequest,
    Register,
    ReportKind,
    StatusQuery,
    StatusReply,
    SubmitReply,
    SubmitTask,
    TaskTable,
)
from shared.msgs_world import (
    ControlReply,
    FailRobot,
    MapChange,
    RemoveRobot,
    RobotState,
    SpawnRobot,
    StatusRequest,
    VelocityCmd,
    WorldClock,
    WorldHold,
    WorldPoses,
    WorldStatus,
)
from shared.spec import RobotSpec
from shared.wire import MAX_ITEMS, MAX_MESSAGE_BYTES, MAX_STR_LEN, SCHEMA_VERSION, ErrorReply, decode, encode, plain

CATEGORIES = ("garbage", "truncated", "mistyped", "oversized", "nonfinite", "negative", "unknown_id",
              "stale_epoch", "replay")
BAD_BY_CONSTRUCTION = frozenset(CATEGORIES) - {"replay"}


@dataclass
class Ctx:
    """What the generators know of the running fleet."""

    keys: Keys
    robots: list[str]  # the real agents
    coordinator: str = ""  # the coordinator's id (its Hello's)
    t: float = 0.0  # world time when the barrage was drawn
    plan_id: int = 1  # the newest plan id seen (stale epochs are older)
    map_version: int = 0
    captured: dict[str, list[bytes]] = field(default_factory=dict)  # key -> real payloads seen on it

    def ghost(self, i: int) -> str:
        return f"ghost{i}"


@dataclass(frozen=True)
class Target:
    """One key member of `Keys` and how to fuzz it.

    kind: put | query | token; receivers: coordinator, agents, world (for puts: who must count them);
    types: what the receiver decodes; concrete(ctx): the keys to send on; template(ctx, key): a valid
    message; categories: which apply (others are N/A for this key: `na` says why); nonneg: field paths
    that a negative value makes invalid; inf_ok: float fields where inf is meaningful (only NaN there);
    specials: category -> (ctx, key) -> strategy of well-formed bad messages (unknown ids, stale epochs)."""

    member: str
    kind: str
    receivers: tuple[str, ...]
    types: tuple[type, ...]
    concrete: Callable[[Ctx], list[str]]
    template: Callable[[Ctx, str], Any]
    categories: tuple[str, ...]
    na: str = ""
    nonneg: tuple[str, ...] = ()
    inf_ok: tuple[str, ...] = ()
    specials: dict[str, Callable[[Ctx, str], Any]] = field(default_factory=dict)
    empty_ok: bool = False  # an empty payload is a valid query (status)


GENERIC = ("garbage", "truncated", "mistyped", "oversized")


def _per_robot(method: str, ghosts: int = 1) -> Callable[[Ctx], list[str]]:
    def keys(ctx: Ctx) -> list[str]:
        f = getattr(ctx.keys, method)
        return [f(r) for r in ctx.robots] + [f(ctx.ghost(i)) for i in range(ghosts)]
    return keys


def _one(member: str) -> Callable[[Ctx], list[str]]:
    return lambda ctx: [getattr(ctx.keys, member)]


def _rid(key: str) -> str:
    parts = key.split("/")
    for marker in ("agent", "rows", "cmd", "body", "alive"):
        if marker in parts:
            return parts[parts.index(marker) + 1]
    return ""


def _spec(rid: str) -> RobotSpec:
    return RobotSpec(rid, (2.0, 2.0), 1.0, 1.0, 0.3, (), "active", (2.0, 2.0))


def _rows(ctx: Ctx, key: str, plan: int | None = None) -> CostRows:
    return CostRows(ctx.plan_id if plan is None else plan, _rid(key), ctx.map_version, [1.0], [1.0], [0.0], {},
                    KAPPA, 0.1)


def _empty_table() -> TaskTable:
    return TaskTable.of([])


def _unknown_task_report(ctx: Ctx, key: str) -> Any:
    """A delivery report of a task nobody has, from the robot of the key."""
    return st.integers(0, 10**6).map(lambda i: AgentReport(_rid(key), ReportKind.DELIVERED, ctx.t, (2.0, 2.0),
                                                           f"no-such-task-{i}", detail=f"actual={ctx.t}"))


def _stale_request(ctx: Ctx, key: str) -> Any:
    return st.integers(0, max(0, ctx.plan_id - 1000)).map(lambda p: PlanRequest(
        p, ctx.t, 0.5, ctx.map_version, 0.7, _empty_table(), {}, {}, ctx.coordinator))


TARGETS: dict[str, Target] = {t.member: t for t in [
    # --- the coordinator's subscriptions ------------------------------------------------------------
    Target("agent_register", "put", ("coordinator",), (Register,), _per_robot("agent_register"),
           lambda ctx, k: Register(_spec(_rid(k)), 1234),
           GENERIC + ("nonfinite", "negative", "unknown_id", "replay"), "stale epochs: a Register has none",
           nonneg=("spec.speed", "spec.accel", "spec.radius"),
           specials={"unknown_id": lambda ctx, k: st.integers(0, 10**6).map(
               lambda i: Register(_spec(f"other{i}"), 1))}),  # names another robot than its key's
    Target("agent_report", "put", ("coordinator",), (AgentReport,), _per_robot("agent_report"),
           lambda ctx, k: AgentReport(_rid(k), ReportKind.STATE, ctx.t, (2.0, 2.0)),
           GENERIC + ("nonfinite", "negative", "unknown_id", "replay"),
           "stale epochs: a report's plan id is informational (the ownership rules decide)",
           nonneg=("t",),
           specials={"unknown_id": lambda ctx, k: _unknown_task_report(ctx, k)}),
    Target("plan_rows", "put", ("coordinator",), (CostRows,), _per_robot("plan_rows"),
           lambda ctx, k: _rows(ctx, k),
           GENERIC + ("nonfinite", "negative", "unknown_id", "stale_epoch", "replay"),
           nonneg=("kappa", "compute_ms", "plan_id"),
           specials={"unknown_id": lambda ctx, k: st.integers(0, 10**6).map(
               lambda i: dataclasses.replace(_rows(ctx, k), robot=f"other{i}")),
               "stale_epoch": lambda ctx, k: st.integers(1, max(1, ctx.plan_id - 1)).map(
                   lambda p: _rows(ctx, k, p))}),
    Target("world_clock", "put", ("coordinator", "agents"), (WorldClock,), _one("world_clock"),
           lambda ctx, k: WorldClock(ctx.t, 10.0, 10.0),
           GENERIC + ("nonfinite", "negative", "replay"),
           "unknown ids, stale epochs: a clock has neither (an old sample replayed is the replay category)",
           nonneg=("speed", "target")),
    Target("world_map", "put", ("coordinator", "agents"), (MapChange,), _one("world_map"),
           lambda ctx, k: MapChange(ctx.t, ctx.map_version + 10**6, [[1.0, 1.0, 2.0, 2.0]], ["fuzz-road"]),
           ("garbage", "truncated", "mistyped", "oversized", "nonfinite", "stale_epoch", "replay"),
           "negative, unknown ids: a map change's only number that matters is its version (stale epochs); its "
           "mistyped/NaN variants carry a far future version, so only the decoder stands between them and the map",
           specials={"stale_epoch": lambda ctx, k: st.integers(-10, ctx.map_version - 1).map(
               lambda v: MapChange(ctx.t, v, [[1.0, 1.0, 39.0, 19.0]], ["stale"]))}),
    # --- the agents' subscriptions --------------------------------------------------------------------
    Target("world_poses", "put", ("agents",), (WorldPoses,), _one("world_poses"),
           lambda ctx, k: WorldPoses(ctx.t, [RobotState("ghost0", 1.0, 1.0, 0.0, 0.0, 0.3)], 0),
           GENERIC + ("nonfinite", "negative", "replay"),
           "unknown ids: bodies an agent does not know are its neighbours; stale epochs: poses have none",
           nonneg=("robots.0.radius",)),
    Target("plan_request", "put", ("agents",), (PlanRequest, Hello), _one("plan_request"),
           lambda ctx, k: PlanRequest(ctx.plan_id, ctx.t, 0.5, ctx.map_version, 0.7, _empty_table(), {}, {},
                                      "fuzz-coordinator"),
           GENERIC + ("nonfinite", "unknown_id", "replay"),
           "negative: numbers are validated by the round, and the template names a coordinator nobody follows "
           "(unknown id); stale epochs: an agent answers any request of its coordinator (the coordinator "
           "refuses rows of an old plan: plan_rows stale_epoch)",
           specials={"unknown_id": lambda ctx, k: st.integers(0, 10**6).map(lambda i: PlanRequest(
               ctx.plan_id, ctx.t, 0.5, ctx.map_version, 0.7, _empty_table(), {}, {}, f"coordinator-ghost{i}"))}),
    Target("assignment", "put", ("agents",), (Assignment,), _one("assignment"),
           lambda ctx, k: Assignment(ctx.plan_id + 10**6, ctx.t, {}, {}, _empty_table(), [], [],
                                     coordinator="fuzz-coordinator"),
           GENERIC + ("nonfinite", "unknown_id", "stale_epoch", "replay"),
           "negative: a negative plan id is a stale epoch",
           specials={"unknown_id": lambda ctx, k: st.integers(0, 10**6).map(lambda i: Assignment(
               ctx.plan_id + 10**6, ctx.t, {r: "no-such-task" for r in ctx.robots}, {}, _empty_table(), [], [],
               coordinator=f"coordinator-ghost{i}")),
               "stale_epoch": lambda ctx, k: st.integers(-10, 1).map(lambda p: Assignment(
                   p, ctx.t, {}, {}, _empty_table(), [], list(ctx.robots), coordinator=ctx.coordinator))}),
    # --- the world's subscriptions --------------------------------------------------------------------
    Target("world_cmd", "put", ("world",), (VelocityCmd,), _per_robot("world_cmd"),
           lambda ctx, k: VelocityCmd(_rid(k), 0.0, 0.0, ctx.t, -1),
           GENERIC + ("nonfinite", "unknown_id", "replay"),
           "negative: negative velocities are velocities; stale epochs: a command's step only counts forward",
           specials={"unknown_id": lambda ctx, k: st.integers(0, 10**6).map(
               lambda i: VelocityCmd(f"other{i}", 0.5, 0.0, ctx.t, -1))}),  # another robot than its key's
    Target("world_hold", "put", ("world",), (WorldHold,), _one("world_hold"),
           lambda ctx, k: WorldHold("fuzz", math.inf, 5.0),  # a release: harmless when valid
           GENERIC + ("nonfinite", "negative", "replay"),
           "unknown ids: any holder may hold (a well-formed hold is obeyed by design, and lapses); "
           "stale epochs: holds have none",
           nonneg=("lease",), inf_ok=("until",)),
    # --- queryables -------------------------------------------------------------------------------------
    Target("tasks", "query", ("coordinator",), (SubmitTask,), _one("tasks"),
           lambda ctx, k: SubmitTask((5.0, 5.0), (30.0, 15.0), 60.0, True, 1.0, 1.0, ["fuzz-skill"], None),
           GENERIC + ("nonfinite", "negative", "unknown_id", "replay"),
           "stale epochs: submissions have none (a replay of a decided one must get its first answer)",
           nonneg=("load_time", "unload_time", "delivery_time"),
           specials={"unknown_id": lambda ctx, k: st.integers(0, 10**6).map(lambda i: SubmitTask(
               (5.0, 5.0), (30.0, 15.0), 60.0, True, 0.0, 0.0, [f"no-such-skill-{i}"], f"fuzz-u{i}"))}),
    Target("status", "query", ("coordinator",), (StatusQuery,), _one("status"),
           lambda ctx, k: StatusQuery(True), GENERIC + ("replay",),
           "numbers, ids, epochs: a status query has none", empty_ok=True),
    Target("control", "query", ("coordinator",), (ControlRequest,), _one("control"),
           lambda ctx, k: ControlRequest("cancel", "no-such-task", []),
           GENERIC + ("nonfinite", "unknown_id", "replay"),
           "negative: a rectangle with negative corners is a rectangle; stale epochs: controls have none",
           specials={"unknown_id": lambda ctx, k: st.tuples(
               st.sampled_from(["cancel", "decommission", "recommission", "clear", "open_road"]),
               st.integers(0, 10**6)).map(lambda a: ControlRequest(a[0], f"no-such-{a[1]}", [])),
               "nonfinite": lambda ctx, k: st.sampled_from([math.nan, math.inf, -math.inf]).map(
                   lambda v: ControlRequest("close_road", "fuzz", [1.0, 1.0, v, 2.0]))}),
    Target("world_status", "query", ("world",), (StatusRequest,), _one("world_status"),
           lambda ctx, k: StatusRequest(), GENERIC + ("replay",),
           "numbers, ids, epochs: a status request has none", empty_ok=True),
    Target("world_control", "query", ("world",), (SpawnRobot, FailRobot, RemoveRobot), _one("world_control"),
           lambda ctx, k: FailRobot("no-such-robot"),
           GENERIC + ("unknown_id", "replay"),
           "numbers: the mutations of a spawn are fuzzed on world_body; epochs: none",
           specials={"unknown_id": lambda ctx, k: st.tuples(st.sampled_from([FailRobot, RemoveRobot]),
                                                            st.integers(0, 10**6)).map(
               lambda a: a[0](f"no-such-{a[1]}"))}),
    Target("world_body", "query", ("world",), (SpawnRobot, RemoveRobot), _per_robot("world_body"),
           # an agent's spawn of the body it has (refused: exists); on a ghost's key, the removal of none
           lambda ctx, k: (SpawnRobot(_rid(k), 2.0, 2.0) if _rid(k) in ctx.robots else RemoveRobot(_rid(k))),
           GENERIC + ("nonfinite", "negative", "unknown_id", "replay"), "epochs: none",
           nonneg=("radius", "max_speed", "max_accel", "mass"),
           specials={"unknown_id": lambda ctx, k: st.integers(0, 10**6).map(lambda i: RemoveRobot(f"other{i}"))}),
    Target("agent_status", "query", ("agents",), (StatusQuery,),
           lambda ctx: [ctx.keys.agent_status(r) for r in ctx.robots],
           lambda ctx, k: StatusQuery(True), GENERIC + ("replay",),
           "numbers, epochs: none; unknown ids: a ghost's status key has no queryable (nothing to answer)",
           empty_ok=True),
    # --- liveliness -----------------------------------------------------------------------------------
    Target("alive", "token", ("coordinator", "world"), (), lambda ctx: [], lambda ctx, k: None, ("unknown_id",),
           "payload categories: a token has no payload; replay: a second token of a real robot is its own "
           "session's business (the router's access control lets only the robot declare it)"),
    Target("coordinator_alive", "token", ("agents",), (), lambda ctx: [ctx.keys.coordinator_alive],
           lambda ctx, k: None, ("replay",),
           "payload categories: a token has no payload; unknown ids: the key names no one"),
]}

# Wildcards the processes declare, fuzzed through the per-robot key they match.
ALIASES = {"world_cmd_all": "world_cmd", "world_body_all": "world_body", "alive_all": "alive",
           "agent_register_all": "agent_register", "agent_report_all": "agent_report", "plan_rows_all": "plan_rows"}
# Keys no process of the fleet listens to, and why.
EXEMPT = {
    "root": "the namespace prefix, never a message key",
    "world_contacts": "published by the world for operators; no fleet process subscribes",
    "events": "published by the coordinator; only viewers subscribe (the CLI's `events`, the dashboard bridge, "
              "whose callbacks drop what does not decode: deploy/dashboard/bridge.py)",
}


def uncovered() -> list[str]:
    """Keys of shared/keys.py with neither a fuzz target, an alias nor an exemption."""
    return [m for m in key_members() if m not in TARGETS and m not in ALIASES and m not in EXEMPT]


# --- generation -------------------------------------------------------------------------------------------

def _leaves(v: Any, path: str = "") -> list[tuple[str, Any]]:
    if isinstance(v, dict):
        return [x for k, sub in v.items() for x in _leaves(sub, f"{path}.{k}" if path else str(k))] or [(path, v)]
    if isinstance(v, list) and v:
        return [x for i, sub in enumerate(v) for x in _leaves(sub, f"{path}.{i}")]
    return [(path, v)]


def _set(raw: Any, path: str, value: Any) -> Any:
    parts = path.split(".")
    cur = raw
    for p in parts[:-1]:
        cur = cur[int(p)] if isinstance(cur, list) else cur[p]
    last = parts[-1]
    if isinstance(cur, list):
        cur[int(last)] = value
    else:
        cur[last] = value
    return raw


def _wrong(v: Any) -> list[Any]:
    """Values of another type than `v` (for the decoder: int passes for float, so neither replaces a float)."""
    cands: list[Any] = ["x", [1, "a"], {"a": 1}, b"\x00", True, 7, 0.5]
    if isinstance(v, bool):
        return [c for c in cands if not isinstance(c, bool)]
    if isinstance(v, (int, float)):
        return [c for c in cands if isinstance(c, bool) or not isinstance(c, (int, float))]
    return [c for c in cands if type(c) is not type(v)]


def _envelope(body: dict, kind: str) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, "body": body}, use_bin_type=True)


def strategies(target: Target, ctx: Ctx, key: str) -> dict[str, Any]:
    """Category -> hypothesis strategy of ("category", payload) for one concrete key."""
    tmpl = target.template(ctx, key)
    if tmpl is None:
        return {}
    kind = type(tmpl).KIND
    good = encode(tmpl)
    body = plain(tmpl)
    leaves = [(p, v) for p, v in _leaves(body) if p]
    floats = [p for p, v in leaves if isinstance(v, float) and p.split(".")[-1] not in ("data",)]
    out: dict[str, Any] = {}
    junk = st.recursive(st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20),
                        lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=4),
                        max_leaves=10)
    out["garbage"] = st.one_of(
        st.binary(min_size=1, max_size=200),
        junk.map(lambda j: msgpack.packb(j, use_bin_type=True)),
        st.text(min_size=1, max_size=12).map(lambda k: _envelope(body, "fuzz." + k)),  # an unknown kind
        st.integers(2, 2**31).map(lambda v: msgpack.packb({"v": v, "kind": kind, "body": body},
                                                          use_bin_type=True)),  # a schema nobody speaks
        st.just(_envelope(body, "error")),  # a registered kind this key does not carry
    )
    out["truncated"] = st.integers(1, max(1, len(good) - 1)).map(lambda i: good[:i])
    if leaves:
        out["mistyped"] = st.sampled_from(leaves).flatmap(lambda pv: st.sampled_from(_wrong(pv[1])).map(
            lambda w, p=pv[0]: _envelope(_set(msgpack.unpackb(msgpack.packb(body, use_bin_type=True),
                                                              raw=False, strict_map_key=False), p, w), kind)))
    else:  # no fields: the body itself of another type
        out["mistyped"] = st.sampled_from([[1], "x", 3]).map(
            lambda b: msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, "body": b}, use_bin_type=True))
    # headers that claim more than the bounds (cheap), and real long strings / payloads (materialised at send)
    claims = [b"\xdb" + (MAX_STR_LEN + 1).to_bytes(4, "big"), b"\xdd" + (MAX_ITEMS + 1).to_bytes(4, "big"),
              b"\xdf" + (MAX_ITEMS + 1).to_bytes(4, "big"), b"\xc6" + (MAX_MESSAGE_BYTES + 1).to_bytes(4, "big")]
    out["oversized"] = st.one_of(
        st.sampled_from(claims).map(lambda c: b"\x83\xa1v\x01\xa4kind" + _str(kind) + b"\xa4body\x81\xa1x" + c),
        st.sampled_from(["BIGSTR", "BIGPAYLOAD"]))
    if "nonfinite" in target.categories:
        if "nonfinite" in target.specials:
            out["nonfinite"] = target.specials["nonfinite"](ctx, key).map(encode)
        elif floats:
            out["nonfinite"] = st.sampled_from(floats).flatmap(lambda p: st.sampled_from(
                [math.nan] if p in target.inf_ok else [math.nan, math.inf, -math.inf]).map(
                lambda v, p=p: _envelope(_set(_copy(body), p, v), kind)))
    if "negative" in target.categories and target.nonneg:
        out["negative"] = st.tuples(st.sampled_from(target.nonneg), st.floats(-1e9, -1e-3)).map(
            lambda pv: _envelope(_set(_copy(body), pv[0], pv[1]), kind))
    for cat in ("unknown_id", "stale_epoch"):
        if cat in target.categories and cat in target.specials:
            out[cat] = target.specials[cat](ctx, key).map(encode)
    if "replay" in target.categories:
        seen = ctx.captured.get(key) or [good]
        out["replay"] = st.sampled_from(seen)
    return {c: s.map(lambda p, c=c: (c, p)) for c, s in out.items() if c in target.categories}


def _str(s: str) -> bytes:
    return msgpack.packb(s, use_bin_type=True)


def _copy(body: Any) -> Any:
    return msgpack.unpackb(msgpack.packb(body, use_bin_type=True), raw=False, strict_map_key=False)


def draw(strategy: Any, n: int, seed_value: int) -> list[Any]:
    """`n` examples of `strategy`, drawn by hypothesis with a fixed seed (generation only, no shrinking).
    A small space gives fewer distinct examples: they are repeated to make `n`."""
    out: list[Any] = []

    @seed(seed_value)
    @settings(max_examples=n, database=None, phases=[Phase.generate], deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def collect(x: Any) -> None:
        out.append(x)

    collect()
    if not out:
        return out
    while len(out) < n:
        out.extend(out[: n - len(out)])
    return out[:n]


def expected_bad(target: Target, category: str, payload: bytes) -> bool:
    """True when the receiver must refuse it: bad by construction, unless the mutation still decodes
    (a mistyped/truncated variant the decoder accepts is counted `still_valid`)."""
    if category not in BAD_BY_CONSTRUCTION:
        return False
    if category in ("garbage", "truncated", "mistyped", "oversized"):
        if target.kind == "query" and target.empty_ok and not payload:
            return False
        try:
            decode(payload, *target.types)
        except Exception:
            return True
        return False
    return True


# --- sending ---------------------------------------------------------------------------------------------

@dataclass
class KeyStats:
    member: str
    kind: str
    receivers: tuple[str, ...]
    sent: dict[str, int] = field(default_factory=dict)  # by category
    expected_bad: int = 0
    still_valid: int = 0
    keys: set[str] = field(default_factory=set)
    # queries
    answered_error: int = 0
    answered_refusal: int = 0
    answered_ok: int = 0  # a plain answer (a status, an identical retry's first answer)
    unanswered: int = 0
    bad_not_refused: list[str] = field(default_factory=list)
    # puts: bad messages the receivers counted on these keys (min over agents)
    counted: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.sent.values())


def materialise(payload: Any, target: Target, ctx: Ctx, key: str, big: dict[Any, int], big_cap: int,
                huge_cap: int) -> bytes:
    """The bytes of a drawn payload; the expensive oversized ones at most `big_cap` strings over MAX_STR_LEN
    per key member and `huge_cap` payloads over MAX_MESSAGE_BYTES in all (`big` counts them)."""
    if isinstance(payload, bytes):
        return payload
    tmpl = target.template(ctx, key)
    body = plain(tmpl)
    which = (target.member, payload) if payload == "BIGSTR" else payload
    n = big.get(which, 0)
    big[which] = n + 1
    if n >= (big_cap if payload == "BIGSTR" else huge_cap):
        return b"\xdb" + (MAX_STR_LEN + 1).to_bytes(4, "big")  # a header's claim instead
    if payload == "BIGSTR":
        strs = [p for p, v in _leaves(body) if isinstance(v, str) and p] or []
        if strs:
            return _envelope(_set(_copy(body), strs[0], "x" * (MAX_STR_LEN + 1)), type(tmpl).KIND)
        return _envelope({**body, "pad": "x" * (MAX_STR_LEN + 1)}, type(tmpl).KIND)
    return _envelope({**body, "pad": b"\x00" * (MAX_MESSAGE_BYTES + 1)}, type(tmpl).KIND)


def classify_reply(target: Target, replies: list[Any]) -> str:
    """error | refusal | ok | none, for the replies to one query."""
    if not replies:
        return "none"
    for r in replies:
        if r.err is not None:
            data = r.err.payload.to_bytes()
            try:
                decode(data, ErrorReply)
                return "error"
            except Exception:
                return "none"  # zenoh's own "Timeout": nobody answered
    data = replies[0].ok.payload.to_bytes()
    rep = decode(data)
    if isinstance(rep, SubmitReply):
        return "ok" if rep.accepted else "refusal"
    if isinstance(rep, (ControlResult, ControlReply)):
        return "ok" if rep.ok else "refusal"
    if isinstance(rep, (StatusReply, WorldStatus, AgentStatus)):
        return "ok"
    return "ok"


class Barrage:
    """Sends the drawn messages over the harness's session and counts what comes back."""

    def __init__(self, session: zenoh.Session, ctx: Ctx, rate: float = 0.0, query_timeout: float = 10.0,
                 window: int = 64) -> None:
        self.s = session
        self.ctx = ctx
        self.rate = rate  # messages per second in all (0: as fast as the bus takes them)
        self.query_timeout = query_timeout
        self.window = threading.BoundedSemaphore(window)
        self.stats: dict[str, KeyStats] = {}
        self._lock = threading.Lock()
        self._inflight = 0
        self._done = threading.Condition(self._lock)
        self.sent_total = 0
        self.big_sent = 0  # real payloads over MAX_STR_LEN (the oversized ones that are not a header's claim)
        self.wall = 0.0

    def _query(self, target: Target, ks: KeyStats, key: str, payload: bytes, bad: bool, cat: str) -> None:
        replies: list[Any] = []

        def on_reply(r: zenoh.Reply) -> None:
            replies.append(r)

        def on_done() -> None:
            try:
                how = classify_reply(target, replies)
            except Exception as e:  # an undecodable reply is as bad as none
                how = f"none ({e})"
            with self._lock:
                if how == "error":
                    ks.answered_error += 1
                elif how == "refusal":
                    ks.answered_refusal += 1
                elif how == "ok":
                    ks.answered_ok += 1
                    if bad and len(ks.bad_not_refused) < 5:
                        ks.bad_not_refused.append(f"{cat}: {payload[:120]!r}")
                    elif bad:
                        ks.bad_not_refused.append("...")
                else:
                    ks.unanswered += 1
                self._inflight -= 1
                self._done.notify_all()
            self.window.release()

        self.window.acquire()
        with self._lock:
            self._inflight += 1
        self.s.get(key, handler=zenoh.handlers.Callback(on_reply, on_done), payload=payload,
                   timeout=self.query_timeout, consolidation=zenoh.ConsolidationMode.NONE)

    def run(self, plan: list[tuple[Target, str, str, Any]], big_cap: int, huge_cap: int) -> None:
        """Send every (target, key, category, payload) in order; waits for every query's end."""
        t0 = time.monotonic()
        big: dict[Any, int] = {}
        for target, key, cat, payload in plan:
            data = materialise(payload, target, self.ctx, key, big, big_cap, huge_cap)
            if len(data) > MAX_STR_LEN:
                self.big_sent += 1
            ks = self.stats.setdefault(target.member, KeyStats(target.member, target.kind, target.receivers))
            ks.keys.add(key)
            ks.sent[cat] = ks.sent.get(cat, 0) + 1
            bad = expected_bad(target, cat, data)
            if bad:
                ks.expected_bad += 1
            elif cat in BAD_BY_CONSTRUCTION:
                ks.still_valid += 1
            if target.kind == "query":
                self._query(target, ks, key, data, bad, cat)
            else:
                self.s.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
            self.sent_total += 1
            if self.rate > 0:
                ahead = t0 + self.sent_total / self.rate - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)  # rate limit of the sender (not a synchronisation)
        with self._lock:
            end = time.monotonic() + self.query_timeout + 5.0
            while self._inflight and time.monotonic() < end:
                self._done.wait(0.2)
            left = self._inflight
        self.unfinished = left
        self.wall = time.monotonic() - t0

    def tokens(self, target: Target, n: int) -> None:
        """Liveliness: `n` tokens declared and undeclared (ghost robots, or a second coordinator token)."""
        ks = self.stats.setdefault(target.member, KeyStats(target.member, target.kind, target.receivers))
        cat = target.categories[0]
        for i in range(n):
            key = self.ctx.keys.alive(f"ghost{i % 50}") if target.member == "alive" else self.ctx.keys.coordinator_alive
            ks.keys.add(key)
            tok = self.s.liveliness().declare_token(key)
            tok.undeclare()
            ks.sent[cat] = ks.sent.get(cat, 0) + 1
            self.sent_total += 1


def build_plan(ctx: Ctx, per_key: int, seed_value: int, only: list[str] | None = None, distinct: int = 0
               ) -> tuple[list[tuple[Target, str, str, Any]], dict[str, int]]:
    """Every put/query target's `per_key` messages (spread over its concrete keys and its categories),
    interleaved across keys; and the token counts per liveliness target. `distinct` > 0 caps the hypothesis
    draws per concrete key (drawing costs ~1-8 ms a message on a loaded machine): they are sent round and
    round to make `per_key`."""
    per_target: list[list[tuple[Target, str, str, Any]]] = []
    tokens: dict[str, int] = {}
    for i, (name, target) in enumerate(sorted(TARGETS.items())):
        if only and name not in only:
            continue
        if target.kind == "token":
            tokens[name] = per_key
            continue
        keys = target.concrete(ctx)
        rows: list[tuple[Target, str, str, Any]] = []
        for j, key in enumerate(keys):
            n = per_key // len(keys) + (1 if j < per_key % len(keys) else 0)
            strats = strategies(target, ctx, key)
            if n == 0 or not strats:
                continue
            cats = sorted(strats)
            drawn = draw(st.one_of(*[strats[c] for c in cats]), min(n, distinct) if distinct else n,
                         seed_value + 1000 * i + j)
            while drawn and len(drawn) < n:
                drawn.extend(drawn[: n - len(drawn)])
            rows += [(target, key, c, p) for c, p in drawn]
        per_target.append(rows)
    plan: list[tuple[Target, str, str, Any]] = []
    for k in range(max((len(r) for r in per_target), default=0)):  # round robin: keys take turns
        for rows in per_target:
            if k < len(rows):
                plan.append(rows[k])
    return plan, tokens


# --- what the receivers counted --------------------------------------------------------------------------

class BadEvents:
    """The coordinator's bad_message events, summed per key (their `count`) as they arrive."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.by_key: dict[str, int] = {}
        self.events = 0
        self.without_key = 0
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(keys.events, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        try:
            ev = decode(s.payload.to_bytes(), FleetEvent)
        except Exception:
            return
        if ev.kind != "bad_message":
            return
        with self._lock:
            self.events += 1
            key = (ev.data or {}).get("key")
            if not key:
                self.without_key += 1
                return
            self.by_key[key] = self.by_key.get(key, 0) + int((ev.data or {}).get("count", 1))

    def count(self, keys: set[str]) -> int:
        with self._lock:
            return sum(self.by_key.get(k, 0) for k in keys)


def ask(session: zenoh.Session, key: str, msg: Any, typ: type, timeout: float = 5.0) -> Any:
    for r in session.get(key, payload=encode(msg), timeout=timeout):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), typ)
    return None


def counted(session: zenoh.Session, ctx: Ctx, events: BadEvents, ks: KeyStats) -> dict[str, int]:
    """Bad messages counted on `ks.keys` by each receiver: coordinator (events), world (its status), and
    the agents (the least any of them counted; each agent gets every put on a shared key)."""
    out: dict[str, int] = {}
    for rcv in ks.receivers:
        if rcv == "coordinator":
            out[rcv] = events.count(ks.keys)
        elif rcv == "world":
            ws = ask(session, ctx.keys.world_status, StatusRequest(), WorldStatus)
            out[rcv] = -1 if ws is None else sum(ws.bad_messages.get(k, 0) for k in ks.keys)
        elif rcv == "agents":
            per = []
            for r in ctx.robots:
                a = ask(session, ctx.keys.agent_status(r), StatusQuery(), AgentStatus)
                per.append(-1 if a is None else sum(a.bad_messages.get(k, 0) for k in ks.keys))
            out[rcv] = min(per) if per else -1
    return out


def capture(session: zenoh.Session, ctx: Ctx) -> list[Any]:
    """Subscribers that keep the fleet's own messages per concrete key (the replay category's source)."""
    k = ctx.keys
    lock = threading.Lock()

    def keep(s: zenoh.Sample) -> None:
        key = str(s.key_expr)
        data = s.payload.to_bytes()
        with lock:
            got = ctx.captured.setdefault(key, [])
            if len(got) < 64 and len(data) < 1 << 20:
                got.append(data)
        if key == k.plan_request or key == k.assignment:
            try:
                m = decode(data)
                if isinstance(m, (PlanRequest, Assignment)):
                    ctx.plan_id = max(ctx.plan_id, m.plan_id)
                    ctx.coordinator = m.coordinator or ctx.coordinator
                elif isinstance(m, Hello):
                    ctx.coordinator = m.coordinator
            except Exception:
                pass
        elif key == k.world_clock:
            try:
                ctx.t = decode(data, WorldClock).t
            except Exception:
                pass
        elif key == k.world_map:
            try:
                ctx.map_version = max(ctx.map_version, decode(data, MapChange).version)
            except Exception:
                pass

    return [session.declare_subscriber(x, keep) for x in (
        k.agent_register_all, k.agent_report_all, k.plan_rows_all, k.world_clock, k.world_map, k.world_poses,
        k.plan_request, k.assignment, k.world_cmd_all, k.world_hold)]


def capture_queries(ctx: Ctx, submitted: list[SubmitTask]) -> None:
    """Replays of queries: the fleet's own submissions (an identical retry gets the first answer) and
    status requests."""
    ctx.captured[ctx.keys.tasks] = [encode(t) for t in submitted]
    ctx.captured[ctx.keys.status] = [encode(StatusQuery(True)), encode(StatusQuery(False)), b""]
    ctx.captured[ctx.keys.world_status] = [encode(StatusRequest()), b""]
    # (never an operator's real control again: a cancel of a fleet task is a cancel, not a replay)
    ctx.captured[ctx.keys.control] = [encode(ControlRequest("cancel", "no-such-task", []))]
    ctx.captured[ctx.keys.world_control] = [encode(FailRobot("no-such-robot"))]
    for r in ctx.robots:
        ctx.captured[ctx.keys.agent_status(r)] = [encode(StatusQuery(True)), b""]
        ctx.captured[ctx.keys.world_body(r)] = [encode(SpawnRobot(r, 2.0, 2.0))]
