"""Typed messages on the wire: msgpack maps with a schema version and a kind, validated on decode.

A message type is a dataclass decorated with `@message("kind")`. Its fields may be str, int, float,
bool, None, lists/tuples, dicts and nested msgpack-able values. `encode(msg)` gives bytes;
`decode(data, *types)` gives a message of one of the expected types or raises WireError with a reason
that can be logged and sent back as an error reply. Decoding never trusts the payload: missing fields,
unknown kinds, wrong versions and wrong primitive types are all reported.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, TypeVar

import msgpack

SCHEMA_VERSION = 1

_REGISTRY: dict[str, type] = {}
M = TypeVar("M")


class WireError(ValueError):
    """A payload that is not a valid message of the expected kind."""


def message(kind: str):
    """Register a dataclass as a wire message of `kind`."""

    def wrap(cls):
        if kind in _REGISTRY and _REGISTRY[kind] is not cls:
            raise RuntimeError(f"message kind {kind!r} registered twice")
        cls.KIND = kind
        _REGISTRY[kind] = cls
        return cls

    return wrap


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (set, frozenset)):
        return sorted(_plain(x) for x in v)
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if hasattr(v, "value") and hasattr(type(v), "__members__"):  # Enum
        return v.value
    return v


def encode(msg) -> bytes:
    kind = getattr(type(msg), "KIND", None)
    if kind is None:
        raise TypeError(f"{type(msg).__name__} is not a registered wire message")
    body = {f.name: _plain(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, "body": body}, use_bin_type=True)


_PRIMS = {int: (int,), float: (int, float), str: (str,), bool: (bool,), bytes: (bytes,)}


def _check(value: Any, tp: Any, where: str) -> Any:
    """Check primitives and containers against an annotation; coerce ints to floats and lists to tuples."""
    origin = typing.get_origin(tp)
    if tp is Any or tp is object:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check(value, a, where)
            except WireError as e:
                errors.append(str(e))
        raise WireError(errors[0] if errors else f"{where}: unexpected {value!r}")
    if tp in _PRIMS:
        if isinstance(value, bool) and tp is not bool:
            raise WireError(f"{where}: expected {tp.__name__}, got bool")
        if not isinstance(value, _PRIMS[tp]):
            raise WireError(f"{where}: expected {tp.__name__}, got {type(value).__name__}")
        return float(value) if tp is float else value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise WireError(f"{where}: expected a list, got {type(value).__name__}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise WireError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_check(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        out = [_check(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise WireError(f"{where}: expected a map, got {type(value).__name__}")
        kt, vt = (typing.get_args(tp) + (Any, Any))[:2]
        return {_check(k, kt, f"{where} key"): _check(v, vt, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise WireError(f"{where}: expected a map, got {type(value).__name__}")
        return _build(tp, value, where)
    if isinstance(tp, type) and hasattr(tp, "__members__"):  # Enum
        try:
            return tp(value)
        except ValueError:
            raise WireError(f"{where}: {value!r} is not one of {[m.value for m in tp]}") from None
    return value


def _build(cls, body: dict, where: str):
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in body:
            kwargs[f.name] = _check(body[f.name], hints.get(f.name, Any), f"{where}.{f.name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise WireError(f"{where}: missing field {f.name!r}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise WireError(f"{where}: {e}") from None


def decode(data: bytes, *expected: type[M]) -> M:
    """Decode bytes into one of the `expected` message types (any registered type if none given)."""
    try:
        raw = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several unrelated types
        raise WireError(f"not a msgpack message: {e}") from None
    if not isinstance(raw, dict) or "kind" not in raw or "body" not in raw:
        raise WireError("not a jitfleet message (needs v, kind and body)")
    if raw.get("v") != SCHEMA_VERSION:
        raise WireError(f"schema version {raw.get('v')!r} not supported (this side speaks {SCHEMA_VERSION})")
    cls = _REGISTRY.get(raw["kind"])
    if cls is None:
        raise WireError(f"unknown message kind {raw['kind']!r}")
    if expected and cls not in expected:
        names = ", ".join(t.KIND for t in expected)
        raise WireError(f"expected {names}, got {raw['kind']!r}")
    if not isinstance(raw["body"], dict):
        raise WireError(f"{raw['kind']}: body must be a map")
    return _build(cls, raw["body"], raw["kind"])


def error_payload(reason: str) -> bytes:
    return encode(ErrorReply(reason))


@message("error")
@dataclasses.dataclass(slots=True)
class ErrorReply:
    reason: str
