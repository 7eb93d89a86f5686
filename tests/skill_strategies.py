"""Hypothesis strategies for raw skill queries: what a peer on the Zenoh network can put on the wire.

A ``RawQuery`` is one ``zenoh.Session.get``: selector parameters, payload bytes, encoding and
attachment, each drawn from valid-shaped, mutated and plain junk values. Valid-shaped payloads
come from the skill's ``?describe`` input schema, so every skill, present or future, is covered
without a hand-written model.
"""

from __future__ import annotations

import json
import math
import string
from dataclasses import dataclass
from typing import Any

import msgpack
from hypothesis import strategies as st

JSON = "application/json"
MSGPACK = "application/msgpack"
ENCODINGS = [JSON, MSGPACK, "application/x-msgpack", None, "zenoh/bytes", "text/plain",
             "application/json;charset=utf-8", "text/html", "application/octet-stream", "application/cbor",
             "application/yaml", "image/png", "zenoh/string;junk"]
SAFE = string.ascii_letters + string.digits + "_-."


@dataclass(frozen=True)
class RawQuery:
    """One query as it goes out: ``params`` is the selector's part after ``?`` (may be empty)."""

    kind: str
    params: str
    payload: bytes | None
    encoding: str | None
    attachment: bytes | None
    commander: str | None = None  # a live commander token the sender declares for this query

    def summary(self) -> str:
        size = -1 if self.payload is None else len(self.payload)
        head = b"" if self.payload is None else self.payload[:80]
        return f"{self.kind} ?{self.params[:120]} enc={self.encoding} {size} B {head!r}"


@dataclass(frozen=True)
class Limits:
    """The stack's request limits (docs/security.md, "Bounded work per request")."""

    max_payload_bytes: int
    max_items: int = 100_000
    max_depth: int = 32


# -- values -------------------------------------------------------------------------------------

NASTY_NUMBERS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 2**63, -(2**63) - 1, 2**64 - 1, -1, 0,
                 10**6, -(10**6), 0.5]
NASTY = st.one_of(
    st.sampled_from(NASTY_NUMBERS),
    st.sampled_from([None, True, False, "", "x", [], {}, [[]], {"": None}, "NaN", "../../etc/passwd",
                     "/etc/passwd", "\x00", "\ud7ff\U0010ffff", "a" * 70_000, "€" * 5000])
    .map(lambda v: v),
    st.integers(), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=40),
)
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=30),
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6),
    max_leaves=40)
MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1) | st.floats()
    | st.text(max_size=30) | st.binary(max_size=64),
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6),
    max_leaves=40)


def _resolve(schema: dict[str, Any], root: dict[str, Any]) -> dict[str, Any]:
    ref = schema.get("$ref")
    if isinstance(ref, str) and ref.startswith("#/$defs/"):
        return root.get("$defs", {}).get(ref.rsplit("/", 1)[1], {})
    return schema


def from_schema(schema: dict[str, Any], root: dict[str, Any], depth: int = 0) -> st.SearchStrategy[Any]:
    """Values that mostly fit a pydantic JSON schema (only what pydantic emits: enough to reach handlers)."""
    schema = _resolve(schema, root)
    if depth > 6:
        return st.none()
    if "const" in schema:
        return st.just(schema["const"])
    if "enum" in schema:
        return st.sampled_from(schema["enum"])
    for key in ("anyOf", "oneOf", "allOf"):
        if key in schema and schema[key]:
            return st.one_of([from_schema(s, root, depth + 1) for s in schema[key]])
    kind = schema.get("type")
    if isinstance(kind, list):
        return st.one_of([from_schema({**schema, "type": k}, root, depth + 1) for k in kind])
    if kind == "object" or "properties" in schema:
        props = schema.get("properties", {})
        required = set(schema.get("required", []))
        fixed = {k: from_schema(v, root, depth + 1) for k, v in props.items() if k in required}
        optional = {k: from_schema(v, root, depth + 1) for k, v in props.items() if k not in required}
        return st.fixed_dictionaries(fixed, optional=optional)
    if kind == "array" and "prefixItems" in schema:
        return st.tuples(*(from_schema(s, root, depth + 1) for s in schema["prefixItems"])).map(list)
    if kind == "array":
        items = schema.get("items", {})
        low = schema.get("minItems", 0)
        return st.lists(from_schema(items, root, depth + 1) if items else JSON_VALUES,
                        min_size=low, max_size=max(low, min(schema.get("maxItems", 4), 4)))
    if kind == "string":
        return st.text(alphabet=SAFE, min_size=schema.get("minLength", 0), max_size=min(schema.get("maxLength", 16), 16))
    if kind == "integer":
        return st.integers(min_value=schema.get("minimum", schema.get("exclusiveMinimum", -1000)),
                           max_value=schema.get("maximum", schema.get("exclusiveMaximum", 1000)))
    if kind == "number":
        low = schema.get("minimum", schema.get("exclusiveMinimum", -10.0))
        high = schema.get("maximum", schema.get("exclusiveMaximum", 10.0))
        return st.floats(min_value=low, max_value=max(low, high), allow_nan=False, allow_infinity=False)
    if kind == "boolean":
        return st.booleans()
    if kind == "null":
        return st.none()
    return JSON_VALUES


@st.composite
def mutated(draw: st.DrawFn, valid: st.SearchStrategy[Any]) -> Any:
    """A valid-shaped value with one thing wrong: a field dropped, added, or given a nasty value."""
    value = draw(valid)
    if not isinstance(value, dict) or not value:
        return draw(st.sampled_from([value, [value], draw(NASTY)]))
    value = dict(value)
    key = draw(st.sampled_from(sorted(value)))
    how = draw(st.sampled_from(["drop", "extra", "nasty", "nasty", "wrong_type", "nest"]))
    if how == "drop":
        del value[key]
    elif how == "extra":
        value[draw(st.text(max_size=20))] = draw(NASTY | JSON_VALUES)
    elif how == "nasty":
        value[key] = draw(NASTY)
    elif how == "wrong_type":
        value[key] = draw(st.sampled_from([str(value[key]), [value[key]], {"v": value[key]}, None, b"\x00\x01"]))
    else:
        value[key] = {key: value[key]}
    return value


def deep_payload(kind: str, depth: int, encoding: str) -> bytes:
    """Nesting written by hand: both encoders refuse depths the decoders must still survive."""
    if encoding == MSGPACK:
        return (b"\x91" if kind == "list" else b"\x81\xa1a") * depth + b"\x00"
    opening, closing = ("[", "]") if kind == "list" else ('{"a":', "}")
    return (opening * depth + "0" + closing * depth).encode()


def _encode(value: Any, encoding: str) -> bytes | None:
    """JSON (NaN as the non-standard token, bytes as latin-1 text) or msgpack; None: not encodable."""
    if encoding == MSGPACK:
        try:
            return msgpack.packb(value, use_bin_type=True)
        except (TypeError, ValueError, OverflowError):
            return None
    try:
        return json.dumps(value, default=lambda b: b.decode("latin-1")).encode()
    except (TypeError, ValueError, RecursionError):
        return None


# -- queries ------------------------------------------------------------------------------------

CALL_IDS = st.one_of(st.text(alphabet=SAFE, min_size=1, max_size=12),
                     st.sampled_from(["", "a/b", "*", "**", "$*", "..", "a b", "é", "a" * 5000, "fuzz-fixed",
                                      "0", "-"]),
                     st.text(alphabet=string.printable.replace(";", "").replace("&", "").replace("#", ""),
                             max_size=20))
JUNK_COMMANDERS = st.sampled_from(["", "*", "a/b", "nobody-here", "$*", "a" * 3000, "..", "x y"])


@st.composite
def parameters(draw: st.DrawFn, planning: bool) -> tuple[str, str | None]:
    """Selector parameters, and the live commander id the sender must declare (planning skills)."""
    parts: list[str] = []
    if draw(st.booleans()):
        parts.append(f"call_id={draw(CALL_IDS)}")
    commander: str | None = None
    if planning:  # always: an unwatched motion runs to its own limits (max_steps, max_seconds)
        if draw(st.integers(0, 4)) == 0:
            parts.append(f"commander={draw(JUNK_COMMANDERS)}")
        else:
            commander = f"fuzz{draw(st.integers(0, 10**9))}"
            parts.append(f"commander={commander}")
    elif draw(st.integers(0, 3)) == 0:
        parts.append(f"commander={draw(JUNK_COMMANDERS)}")
    extra = draw(st.integers(0, 9))
    if extra == 0:
        parts.append(f"cancel={draw(CALL_IDS)}")
    elif extra == 1:
        parts.append(f"describe={draw(st.text(alphabet=SAFE, max_size=8))}")
    elif extra == 2:
        parts.append(f"{draw(st.text(alphabet=SAFE, min_size=1, max_size=10))}={draw(st.text(alphabet=SAFE, max_size=10))}")
    order = draw(st.permutations(parts)) if parts else []
    return ";".join(order), commander


@st.composite
def raw_queries(draw: st.DrawFn, input_schema: dict[str, Any], limits: Limits, planning: bool,
                forbid: Any = None) -> RawQuery:
    """One raw query for a skill with this input schema.

    ``forbid(value) -> bool`` swaps a value the caller must not send (the e-stop the timer owns) for ``{}``.
    """
    params, commander = draw(parameters(planning))
    encoding = draw(st.sampled_from([JSON, MSGPACK]))
    kind = draw(st.sampled_from(["valid", "valid", "mutated", "mutated", "mutated", "random", "deep", "wide",
                                 "big_binary", "bytes", "encoding"]))
    payload: bytes | None
    valid = from_schema(input_schema, input_schema)
    if kind in ("valid", "mutated", "random", "encoding"):
        if kind == "valid" or kind == "encoding":
            value = draw(valid)
        elif kind == "mutated":
            value = draw(mutated(valid))
        else:
            value = draw(MSGPACK_VALUES if encoding == MSGPACK else JSON_VALUES)
        if forbid is not None and forbid(value):
            value = {}
        payload = _encode(value, encoding)
        if kind == "encoding":
            encoding = draw(st.sampled_from(ENCODINGS))
    elif kind == "deep":
        depth = draw(st.sampled_from([limits.max_depth - 1, limits.max_depth, limits.max_depth + 1, 200, 5000]))
        payload = deep_payload(draw(st.sampled_from(["list", "map"])), depth, encoding)
    elif kind == "wide":
        count = draw(st.sampled_from([limits.max_items // 2, limits.max_items - 1, limits.max_items + 1,
                                      limits.max_items * 3]))
        payload = _encode({"items": [{} for _ in range(count)]} if draw(st.booleans()) else [0] * count, encoding)
    elif kind == "big_binary":
        size = draw(st.sampled_from([limits.max_payload_bytes - 64, limits.max_payload_bytes - 1,
                                     limits.max_payload_bytes, limits.max_payload_bytes + 1,
                                     limits.max_payload_bytes + 60_000]))
        if encoding == MSGPACK:
            head = msgpack.packb({"data": b""}, use_bin_type=True)
            body = b"\x00" * max(0, size - len(head) - 4)
            payload = msgpack.packb({"data": body}, use_bin_type=True)
        else:
            payload = b'{"data": "' + b"A" * max(0, size - 12) + b'"}'
    else:  # undecodable or truncated
        good = _encode(draw(valid), encoding) or b"{}"
        payload = draw(st.one_of(st.binary(max_size=200), st.just(good[: len(good) // 2]),
                                 st.just(b"\xc1" + good), st.just(b"\xff\xfe{}"), st.just(b"{\"a\": NaN"),
                                 st.just(b"")))
    if draw(st.integers(0, 9)) == 0:
        payload = None  # no payload at all: read as {}
    attachment = draw(st.none() | st.binary(max_size=300) | st.just(b"\x00" * 70_000))
    return RawQuery(kind=kind, params=params, payload=payload, encoding=encoding, attachment=attachment,
                    commander=commander)
