"""Typed messages on the wire: msgpack maps with a schema version and a kind, validated on decode.

A message type is a dataclass decorated with `@message("kind")`. Its fields may be str, int, float,
bool, None, lists/tuples, dicts, nested dataclasses and `Floats`: a numpy float array packed as
little-endian bytes (`{"dtype": "<f8" | "<f4", "shape": [...], "data": bytes}`), decoded with one
`numpy.frombuffer` instead of one Python float per element (cost rows and task tables are the bulk of a
planning round). `encode(msg)` gives bytes;
`decode(data, *types)` gives a message of one of the expected types or raises WireError with a reason
that can be logged and sent back as an error reply. Decoding never trusts the payload: missing fields,
unknown kinds, wrong versions and wrong primitive types are all reported.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import msgpack
import numpy as np
import numpy.typing as npt

from shared.errors import WireError

SCHEMA_VERSION = 1

_REGISTRY: dict[str, type] = {}
M = TypeVar("M")
C = TypeVar("C", bound=type)
Checker = Callable[[Any, str], Any]  # (raw value, where) -> validated value, or WireError


def message(kind: str) -> Callable[[C], C]:
    """Register a dataclass as a wire message of `kind` (its `KIND` attribute)."""

    def wrap(cls: C) -> C:
        if kind in _REGISTRY and _REGISTRY[kind] is not cls:
            raise RuntimeError(f"message kind {kind!r} registered twice")
        setattr(cls, "KIND", kind)  # noqa: B010 (C is any class: mypy cannot see a KIND attribute)
        _REGISTRY[kind] = cls
        return cls

    return wrap


class PackedFloats:
    """The marker of a packed float array field (see `Floats`); its limits.

    On the wire: {"dtype": "<f8" or "<f4", "shape": [n, ...], "data": n*... little-endian items}. Decoding
    checks the dtype, that the shape is a list of non-negative ints (at most MAX_DIMS) and that the byte count
    matches it exactly; float32 is widened to float64. NaN and inf pass: each message checks what it allows.
    """

    MAX_DIMS = 2
    DTYPES: dict[str, np.dtype[np.floating[Any]]] = {"<f8": np.dtype("<f8"), "<f4": np.dtype("<f4")}


PACKED = PackedFloats()
# The annotation of a packed float array field: a float64 array in Python, packed bytes on the wire.
Floats = Annotated[npt.NDArray[np.float64], PACKED]


def _is_floats(tp: Any) -> bool:
    return typing.get_origin(tp) is Annotated and any(m is PACKED for m in tp.__metadata__)


def pack(a: Any) -> dict[str, Any]:
    """The wire form of a float array (float64, or float32 kept as float32)."""
    a = np.asarray(a)
    if a.dtype.kind != "f":
        raise TypeError(f"only float arrays are packed, got dtype {a.dtype}")
    dt = "<f4" if a.dtype.itemsize == 4 else "<f8"
    return {"dtype": dt, "shape": list(a.shape), "data": np.ascontiguousarray(a, dtype=dt).tobytes()}


def _unpack(v: Any, where: str) -> npt.NDArray[np.float64]:
    if not isinstance(v, dict):
        raise WireError(f"{where}: expected a packed float array, got {type(v).__name__}")
    dt, shape, data = v.get("dtype"), v.get("shape"), v.get("data")
    if dt not in PackedFloats.DTYPES:
        raise WireError(f"{where}: dtype {dt!r} is not one of {', '.join(PackedFloats.DTYPES)}")
    if (not isinstance(shape, list) or len(shape) > PackedFloats.MAX_DIMS
            or not all(type(n) is int and n >= 0 for n in shape)):
        raise WireError(f"{where}: shape must be a list of at most {PackedFloats.MAX_DIMS} non-negative ints, "
                        f"got {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"{where}: data must be bytes, got {type(data).__name__}")
    dtype = PackedFloats.DTYPES[dt]
    n = 1
    for d in shape:
        n *= d
    if len(data) != n * dtype.itemsize:
        raise WireError(f"{where}: {len(data)} bytes do not hold shape {shape} of {dt} ({n * dtype.itemsize} needed)")
    out: npt.NDArray[np.float64] = np.frombuffer(data, dtype=dtype).reshape(shape).astype(np.float64)
    return out  # a writable native copy


def plain(v: Any) -> Any:
    """A message (or any value in one) as plain msgpack/JSON-ready data: enums as values, arrays packed."""
    if isinstance(v, np.ndarray):
        return pack(v)
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, (set, frozenset)):
        return sorted(plain(x) for x in v)
    if isinstance(v, dict):
        return {k: plain(x) for k, x in v.items()}
    if hasattr(v, "value") and hasattr(type(v), "__members__"):  # Enum
        return v.value
    return v


def encode(msg: Any) -> bytes:
    """The wire form of a registered message: msgpack bytes of {v, kind, body}."""
    kind = getattr(type(msg), "KIND", None)
    if kind is None:
        raise TypeError(f"{type(msg).__name__} is not a registered wire message")
    body = {f.name: plain(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    out: bytes = msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, "body": body}, use_bin_type=True)
    return out


_PRIMS = {int: (int,), float: (int, float), str: (str,), bool: (bool,), bytes: (bytes,)}


@functools.cache
def _checker(tp: Any) -> Checker:
    """A validating converter for one annotation, built once per type (decoding is on hot paths)."""
    origin = typing.get_origin(tp)
    if _is_floats(tp):
        return _unpack
    if tp is Any or tp is object:
        return lambda v, where: v
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        optional = type(None) in args
        subs = [_checker(a) for a in args if a is not type(None)]

        def union(v: Any, where: str) -> Any:
            if v is None and optional:
                return None
            first = None
            for sub in subs:
                try:
                    return sub(v, where)
                except WireError as e:
                    first = first or e
            raise first or WireError(f"{where}: unexpected {v!r}")
        return union
    if tp in _PRIMS:
        ok, name, is_float = _PRIMS[tp], tp.__name__, tp is float

        def prim(v: Any, where: str) -> Any:
            if isinstance(v, bool) and tp is not bool or not isinstance(v, ok):
                raise WireError(f"{where}: expected {name}, got {type(v).__name__}")
            return float(v) if is_float else v
        return prim
    if origin in (list, tuple):
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            subs = [_checker(a) for a in args]
            n = len(subs)

            def fixed(v: Any, where: str) -> Any:
                if not isinstance(v, (list, tuple)):
                    raise WireError(f"{where}: expected a list, got {type(v).__name__}")
                if len(v) != n:
                    raise WireError(f"{where}: expected {n} items, got {len(v)}")
                return tuple(sub(x, where) for sub, x in zip(subs, v))
            return fixed
        inner = args[0] if args else Any
        make = tuple if origin is tuple else list
        if inner is float:  # the bulk of cost rows: one pass, no call per item
            def floats(v: Any, where: str) -> Any:
                if not isinstance(v, (list, tuple)):
                    raise WireError(f"{where}: expected a list, got {type(v).__name__}")
                if all(type(x) is float for x in v):
                    return make(v)
                for x in v:
                    if isinstance(x, bool) or not isinstance(x, (int, float)):
                        raise WireError(f"{where}: expected numbers, got {type(x).__name__}")
                return make(float(x) for x in v)
            return floats
        sub = _checker(inner)
        exact = inner if inner in (str, int) else None  # ids, indices: one type test per item, no call

        def seq(v: Any, where: str) -> Any:
            if not isinstance(v, (list, tuple)):
                raise WireError(f"{where}: expected a list, got {type(v).__name__}")
            if exact is not None and all(type(x) is exact for x in v):
                return make(v)
            return make(sub(x, where) for x in v)
        return seq
    if origin is dict:
        kt, vt = (typing.get_args(tp) + (Any, Any))[:2]
        kc, vc = _checker(kt), _checker(vt)
        exact = (kt, vt) if kt in (str, int) and vt in (str, int, float) else None  # e.g. an assignment's links

        def mapping(v: Any, where: str) -> Any:
            if not isinstance(v, dict):
                raise WireError(f"{where}: expected a map, got {type(v).__name__}")
            if exact is not None and all(type(k) is exact[0] and type(x) is exact[1] for k, x in v.items()):
                return dict(v)
            return {kc(k, where): vc(x, where) for k, x in v.items()}
        return mapping
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        def nested(v: Any, where: str) -> Any:
            if not isinstance(v, dict):
                raise WireError(f"{where}: expected a map, got {type(v).__name__}")
            return _build(tp, v, where)
        return nested
    if isinstance(tp, type) and hasattr(tp, "__members__"):  # Enum
        def enum(v: Any, where: str) -> Any:
            try:
                return tp(v)
            except ValueError:
                raise WireError(f"{where}: {v!r} is not one of {[m.value for m in tp.__members__.values()]}") \
                    from None
        return enum
    return lambda v, where: v


@functools.cache
def _fields(cls: type) -> tuple[tuple[str, Checker, bool], ...]:
    hints = typing.get_type_hints(cls, include_extras=True)
    return tuple((f.name, _checker(hints.get(f.name, Any)),
                  f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                 for f in dataclasses.fields(cls))


def _build(cls: type, body: dict[Any, Any], where: str) -> Any:
    kwargs: dict[str, Any] = {}
    for name, check, required in _fields(cls):
        if name in body:
            kwargs[name] = check(body[name], where + "." + name)
        elif required:
            raise WireError(f"{where}: missing field {name!r}")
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
        names = ", ".join(getattr(t, "KIND", t.__name__) for t in expected)
        raise WireError(f"expected {names}, got {raw['kind']!r}")
    if not isinstance(raw["body"], dict):
        raise WireError(f"{raw['kind']}: body must be a map")
    out: M = _build(cls, raw["body"], raw["kind"])
    return out


def error_payload(reason: str) -> bytes:
    """An ErrorReply's bytes: the payload of a query's error reply."""
    return encode(ErrorReply(reason))


@message("error")
@dataclasses.dataclass(slots=True)
class ErrorReply:
    """A query refused: the reason, in one line."""

    reason: str
