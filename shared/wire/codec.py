"""The JSON machinery every message codec shares, built on msgspec.

Decoding: `decode_json` parses and validates a payload in one pass at C speed against a msgspec Struct whose
fields carry their types and ranges (`Annotated[..., msgspec.Meta(...)]`). Only when that fails does it look
closer, to name the failure with the project's reason keys, in the order the protocol has always used:
`too_large` (payload over the limit), `malformed` (not JSON, not UTF-8, not an object), `non_finite` (NaN,
Infinity or a number beyond the float range where a number belongs), `wrong_schema`, `version`, then the
first field in the document that breaks its definition: `out_of_range` (a number outside its bounds),
`too_large` (more items or entries than allowed) or `invalid` (anything else: type, missing or unknown field,
pattern, length). A message codec adds its own checks after this (covariances, rotations, duplicate ids).

Encoding: `encode_json` writes a Struct with msgspec, then validates the bytes with the message's own decoder,
so nothing goes out that the receiver would refuse (`ValueError` otherwise). The bytes are exactly those of
`json.dumps(..., separators=(",", ":"))` on the same values, as the wire has always carried: msgspec writes
floats with the same shortest digits as Python's `repr` but lays some out differently (`1e-5` as `0.00001`,
exponents without padding or `+`), which `python_floats` puts back; strings msgspec would write differently
(non-ASCII, control characters) go through `json.dumps` itself.

Integers: a field typed `int` takes integer literals only (`3`, not `3.0`), as the protocol always required;
the JSON Schema (which calls `3.0` an integer too) cannot say so, so the codec is that much stricter than its
schema.
"""

from __future__ import annotations

import functools
import json
import re
from typing import Annotated, Any, TypeVar

import msgspec
import msgspec.inspect as mi
import numpy as np

from shared.errors import MessageError

# Python's `$` also matches before a final newline: `(?!\n)` keeps "cam1\n" out, in any regex dialect.
NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}$(?!\n)"
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

Name = Annotated[str, msgspec.Meta(pattern=NAME_PATTERN)]
NAME_RE = re.compile(NAME_PATTERN)  # matched as msgspec matches a pattern: re.search
COUNT_MAX = 2**53
TICK_MAX = 2**40
TRACK_ID_MAX = 2**31
STAMP_MAX = 1.0e11
POSITION_MAX = 1.0e4
COVARIANCE_MAX = 1.0e6
Count = Annotated[int, msgspec.Meta(ge=0, le=COUNT_MAX)]
TickNumber = Annotated[int, msgspec.Meta(ge=0, le=TICK_MAX)]
TrackId = Annotated[int, msgspec.Meta(ge=0, le=TRACK_ID_MAX)]
Stamp = Annotated[float, msgspec.Meta(ge=0.0, le=STAMP_MAX)]  # seconds since the epoch
Position = Annotated[float, msgspec.Meta(ge=-POSITION_MAX, le=POSITION_MAX)]  # metres: a site is far smaller
Velocity = Annotated[float, msgspec.Meta(ge=-100.0, le=100.0)]  # m/s: no pedestrian is faster
Covariance = Annotated[float, msgspec.Meta(ge=-COVARIANCE_MAX, le=COVARIANCE_MAX)]  # m^2
Vec3Position = Annotated[list[Position], msgspec.Meta(min_length=3, max_length=3)]

S = TypeVar("S", bound=msgspec.Struct)


def json_decoder(struct: type[S]) -> msgspec.json.Decoder[S]:
    """The strict decoder of one message struct."""
    return msgspec.json.Decoder(struct)


# --- decoding ---
def decode_json(payload: bytes, decoder: msgspec.json.Decoder[S], name: str, max_bytes: int) -> S:
    """Bytes -> the validated struct of message `name`; raises MessageError with the reason (module docstring)."""
    if len(payload) > max_bytes:
        raise MessageError("too_large", f"{len(payload)} bytes > limit {max_bytes}")
    try:
        return decoder.decode(payload)
    except msgspec.MsgspecError as exc:
        raise _rejection(payload, exc, decoder.type, name) from None


def _reject_constant(constant: str) -> Any:
    raise MessageError("non_finite", f"JSON constant {constant}")


def _rejection(payload: bytes, exc: msgspec.MsgspecError, struct: Any, name: str) -> MessageError:
    """The MessageError for a payload the decoder refused: the document is read again with the standard
    library (as slow as any JSON parser, but only for refused payloads) to name the first failure."""
    try:
        doc = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    except MessageError as err:
        return err
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        return MessageError("malformed", f"not JSON: {str(err)[:80]}")
    if not isinstance(doc, dict):
        return MessageError("malformed", "payload is not a JSON object")
    if doc.get("schema") != name:
        return MessageError("wrong_schema", f"expected {name}, got {str(doc.get('schema'))[:64]!r}")
    versions = _versions(struct)
    v = doc.get("version")
    if v not in versions:  # Python's equality, as always: true and 1.0 pass here and fail as `invalid`
        want = " or ".join(str(x) for x in versions)
        return MessageError("version", f"{name} version {str(v)[:16]} is not supported (want {want})")
    text = str(exc)
    if not isinstance(exc, msgspec.ValidationError):  # JSON the standard library reads but msgspec does not
        return MessageError("malformed", text[:120])  # (a lone surrogate in a string): no text a sender means
    return _reason(text, doc, struct)


_RANGE = re.compile(r"Expected `(int|float)` [<>]=? ")
_PATH = re.compile(r"\.([^.\[`]+)|\[(\d+|\.\.\.)\]")


def _reason(text: str, doc: dict[str, Any], struct: Any) -> MessageError:
    """The MessageError for msgspec's validation error `text` about document `doc`.

    msgspec names the first fault in document order. The protocol has always checked each object's fields
    (missing, unknown) and each array's or map's size before the values inside, so along the path to that
    fault those checks come first; then the fault itself is named by its kind."""
    at = text.rpartition(" - at `")[2].rstrip("`") if " - at `" in text else ""
    if at.startswith("key` in `"):  # a map key: the fault is about the map
        at = at[len("key` in `"):]
    kind: Any = _type_info(struct)
    value: Any = doc
    where = "$"
    for name, index in [*_PATH.findall(at.removeprefix("$")), ("", "")]:
        while isinstance(kind, mi.UnionType) and value is not None:  # an optional array: its non-null member
            kind = next(t for t in kind.types if not isinstance(t, mi.NoneType))
        fault = _container_fault(value, kind, where)
        if fault is not None:
            return fault
        if not (name or index):
            break
        if name and isinstance(kind, mi.StructType) and isinstance(value, dict):
            kind = next((f.type for f in kind.fields if f.encode_name == name), None)
            value = value.get(name)
            where += f".{name}"
        elif index == "..." and isinstance(kind, mi.DictType) and isinstance(value, dict):
            # a map's value, its key not named: the first number beyond the float range stands for it
            kind = kind.value_type
            value = next((v for v in value.values() if _oversized(v)), None)
            where += "[...]"
        elif index.isdigit() and isinstance(kind, mi.ListType) and isinstance(value, list):
            kind = kind.item_type
            value = value[int(index)] if int(index) < len(value) else None
            where += f"[{index}]"
        else:
            break
    if text.startswith(("Expected `array` of length <=", "Expected `object` of length <=")):
        return MessageError("too_large", text[:200])
    if _RANGE.match(text):
        return MessageError("out_of_range", text[:200])
    if text.startswith("Number out of range"):
        # a literal beyond what a double or an int64 holds: JSON's 1e400 is infinity (non-finite where a
        # number belongs, a wrong type where an integer does), a 400-digit integer is out of any range
        if isinstance(value, float):
            return MessageError("non_finite" if isinstance(kind, mi.FloatType) else "invalid", text[:200])
        return MessageError("out_of_range" if isinstance(kind, mi.FloatType | mi.IntType) else "invalid", text[:200])
    return MessageError("invalid", text[:200])


@functools.cache
def _type_info(struct: Any) -> Any:
    return mi.type_info(struct)


@functools.cache
def _versions(struct: Any) -> tuple[int, ...]:
    """The versions a message struct's `version` field admits (its Literal), (1,) if it says none."""
    info = _type_info(struct)
    kind = next((f.type for f in getattr(info, "fields", ()) if f.encode_name == "version"), None)
    return tuple(sorted(v for v in kind.values if isinstance(v, int))) if isinstance(kind, mi.LiteralType) else (1,)


def _container_fault(value: Any, kind: Any, where: str) -> MessageError | None:
    """A missing or unknown field of an object, or the wrong size of an array or map (too few items:
    invalid; too many: too_large), if `value` is of the container type `kind` and has one."""
    if isinstance(kind, mi.StructType) and isinstance(value, dict):
        names = [f.encode_name for f in kind.fields]
        missing = [f.encode_name for f in kind.fields if f.required and f.encode_name not in value]
        if missing:
            return MessageError("invalid", f"{where}: missing field '{missing[0]}'")
        extra = [k for k in value if k not in names]
        if extra:
            return MessageError("invalid", f"{where}: unexpected field {extra[0][:40]!r}")
    elif isinstance(kind, mi.ListType) and isinstance(value, list):
        if kind.min_length is not None and len(value) < kind.min_length:
            return MessageError("invalid", f"{where}: fewer than {kind.min_length} items")
        if kind.max_length is not None and len(value) > kind.max_length:
            return MessageError("too_large", f"{where}: more than {kind.max_length} items")
    elif isinstance(kind, mi.DictType) and isinstance(value, dict):
        if kind.max_length is not None and len(value) > kind.max_length:
            return MessageError("too_large", f"{where}: more than {kind.max_length} entries")
    return None


def _oversized(v: Any) -> bool:
    return (isinstance(v, float) and not np.isfinite(v)) or (isinstance(v, int) and abs(v) >= 2**63)


# --- encoding ---
_ENCODER = msgspec.json.Encoder()
# Floats msgspec writes unlike `repr`: in exponent form (its exponent unpadded, without +), and in fixed form
# with exponent -5 (0.0000ddd). Two passes, each starting at a literal so the scan is fast; a match counts
# only where a number token starts (after , [ or :), which no string this is used on can hold.
_EXPONENT = re.compile(rb"e(-?)(\d+)(?=[,\]}])")
_FIXED_E5 = re.compile(rb"0\.0000([1-9])(\d*)(?=[,\]}])")
_TOKEN_START = frozenset(b",[:")
_NUMBER_CHARS = frozenset(b"0123456789.-")
_SAFE_TEXT = re.compile(r"[ !#-+\--9;-Z\]-~]*")  # printable ASCII but " \ , : [ (json.dumps writes it as is)


def _exponent(m: re.Match[bytes]) -> bytes:
    data, i = m.string, m.start() - 1
    j = i
    while j >= 0 and data[j] in _NUMBER_CHARS:
        j -= 1
    if j == i or j < 0 or data[j] not in _TOKEN_START:
        return m.group(0)
    return b"e" + (m.group(1) or b"+") + m.group(2).rjust(2, b"0")


def _fixed_e5(m: re.Match[bytes]) -> bytes:
    data, i = m.string, m.start() - 1
    if i >= 0 and data[i] == 45:  # a minus sign: it stays
        i -= 1
    if i < 0 or data[i] not in _TOKEN_START:
        return m.group(0)
    return m.group(1) + (b"." + m.group(2) if m.group(2) else b"") + b"e-05"


def python_floats(data: bytes) -> bytes:
    """msgspec's JSON with every float written as Python's `repr` writes it; `data` must hold no string
    containing , : or [ (see `encode_json`)."""
    data = _EXPONENT.sub(_exponent, data)
    return _FIXED_E5.sub(_fixed_e5, data) if b"0.0000" in data else data


def safe_texts(texts: tuple[str, ...]) -> bool:
    """Whether msgspec writes each of these free texts as json.dumps does, and none could look like a number."""
    return all(isinstance(t, str) and _SAFE_TEXT.fullmatch(t) for t in texts)


# the floats below 1e-4 that rounding to 1e-6 leaves (k / 1e6, 0 < |k| < 100), as `repr` writes them
_SMALL_RAW = {k / 1e6: msgspec.Raw(repr(k / 1e6).encode()) for k in range(-99, 100) if k}


def _unlike_repr(values: np.ndarray) -> np.ndarray:
    """Where msgspec lays a float out unlike `repr`: finite, non-zero, below 1e-4 or from 1e16 in magnitude."""
    with np.errstate(invalid="ignore"):
        a = np.abs(values)
        return (a > 0) & ((a < 1e-4) | ((a >= 1e16) & np.isfinite(a)))


def laid_out_as_repr(rows: list[Any], values: np.ndarray) -> list[Any]:
    """`rows`, the nested lists of `values.tolist()` (float64), with each float msgspec would lay out unlike
    `repr` replaced by its repr as `msgspec.Raw`, which msgspec writes as it is: then every float of them is
    written as json.dumps writes it without a pass over the bytes (`python_floats`), and where a message has
    thousands of small numbers (covariance terms near zero), without a Python call for each."""
    for *outer, j in np.argwhere(_unlike_repr(values)).tolist():
        row = rows
        for k in outer:
            row = row[k]
        x = row[j]
        raw = _SMALL_RAW.get(x)
        row[j] = msgspec.Raw(repr(x).encode()) if raw is None else raw
    return rows


def float_as_repr(x: float) -> float | msgspec.Raw:
    """One float as `laid_out_as_repr` writes it."""
    return msgspec.Raw(repr(x).encode()) if _unlike_repr(np.array(x)) else x


def encode_json(struct: msgspec.Struct, texts: tuple[str, ...], decoder: msgspec.json.Decoder[Any] | None,
                name: str, floats_as_repr: bool = False) -> bytes:
    """Compact JSON bytes of `struct`, byte for byte what json.dumps writes, validated by `decoder` (the
    message's own); raises ValueError if the receiver would refuse them. `texts`: the struct's free-text
    strings (those that no pattern or enum restricts); names, enums and field names are safe by construction.
    `decoder` None: the caller has checked every field already (a message too large to decode twice).
    `floats_as_repr`: every float of `struct` is laid out already (`laid_out_as_repr`, `float_as_repr`) and
    `texts` are safe (`safe_texts`), so the bytes need no `python_floats`."""
    if floats_as_repr:
        data = _ENCODER.encode(struct)
    elif safe_texts(texts):
        data = python_floats(_ENCODER.encode(struct))
    else:  # rare: a free text msgspec would write unlike json.dumps, or one that could look like a number
        try:
            data = json.dumps(msgspec.to_builtins(struct), separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"refusing to encode an invalid {name}: {exc}") from None
    if decoder is None:
        return data
    try:
        decoder.decode(data)
    except msgspec.MsgspecError as exc:  # our own bug, not a user's: surface it loudly
        raise ValueError(f"refusing to encode an invalid {name}: {exc}") from None
    return data


def plain(x: Any) -> Any:
    """A numpy scalar as the Python number json.dumps writes for it (msgspec writes no numpy type); anything
    else unchanged, so a wrong type still reaches validation."""
    if isinstance(x, np.floating):
        return float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def round6(values: Any) -> np.ndarray:
    """`round(float(x), 6)` of every element (float64, same shape), vectorised: the wire rounds most floats to
    1e-6 so a decoded copy re-encodes identically. Exact: where x * 1e6 lands too near a half for numpy's
    product to tell the side (or is not an exact integer range), Python's correctly rounded `round` decides."""
    a = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        y = a * 1e6
        r = np.rint(y)
        out = r / 1e6
        ay = np.abs(y)
        # |y| 2^-51 (+ a normal floor for |y| near 0) bounds twice the spacing of y from above, so this doubts
        # all that twice the spacing would, and avoids the subnormal spacings of small y, which are slow
        doubt = ~(np.abs(np.abs(y - r) - 0.5) > ay * 2.0**-51 + 1e-300) | ~(ay < 2.0**52)
    if doubt.any():
        flat, src = out.reshape(-1), a.reshape(-1)
        for i in np.flatnonzero(doubt):
            flat[i] = round(float(src[i]), 6)
    return out


# --- JSON Schema ---
def json_schema(struct: type[msgspec.Struct], name: str, description: str) -> dict[str, Any]:
    """The JSON Schema (2020-12) of a message struct, as MCAP channels carry it: msgspec's, with the message's
    name as its title, and a `type` beside every enum of one JSON type (so `1.0` is no version 1)."""
    generated = msgspec.json.schema(struct)
    defs = dict(generated["$defs"])
    root = defs.pop(generated["$ref"].rsplit("/", 1)[-1])
    root.pop("title", None)
    root.pop("description", None)
    schema: dict[str, Any] = {"$schema": JSON_SCHEMA_DIALECT, "title": name, "description": description, **root}
    if defs:
        schema["$defs"] = defs
    return _typed_enums(schema)


def _typed_enums(node: Any) -> Any:
    if isinstance(node, dict):
        out = {k: _typed_enums(v) for k, v in node.items()}
        enum = out.get("enum")
        if enum and "type" not in out:
            kinds = {("boolean" if isinstance(v, bool) else "integer" if isinstance(v, int) else
                      "string" if isinstance(v, str) else "other") for v in enum}
            if len(kinds) == 1 and "other" not in kinds:
                out["type"] = kinds.pop()
        return out
    if isinstance(node, list):
        return [_typed_enums(v) for v in node]
    return node


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """A schema as compact JSON bytes, for MCAP's `jsonschema` schema encoding."""
    return json.dumps(schema, separators=(",", ":")).encode()
