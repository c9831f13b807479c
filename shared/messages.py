"""Wire messages: dataclasses, their JSON Schemas, and strict encode/decode.

Every message carries `schema` and `version`, the `sender`, a per-sender sequence number `seq`, the grid
`tick` (time = tick * 0.4 s since the epoch) it describes, and `sent_at`, the sender's wall clock at publish
(for latency only; alignment uses the tick). Decoding checks size, JSON syntax, non-finite numbers,
schema name and version, every field's type and range, and (when a set is given) the sender; any failure
raises `MessageError` whose `reason` is a short counter key.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from shared.errors import MessageError
from shared.jsonschema_lite import validate

NAME_PATTERN = r"[A-Za-z0-9_\-]{1,64}"
PRED_STEPS = 12
MAX_TRACKS = 512
MAX_FORECASTS = 1024

_POS = {"type": "number", "minimum": -1.0e4, "maximum": 1.0e4}  # metres: a site is far smaller
_VEL = {"type": "number", "minimum": -100.0, "maximum": 100.0}  # m/s: no pedestrian is faster
_COV = {"type": "number", "minimum": -1.0e6, "maximum": 1.0e6}
_NAME = {"type": "string", "pattern": NAME_PATTERN}
_COUNT = {"type": "integer", "minimum": 0, "maximum": 2**53}


def _vec(item: dict[str, Any], n: int) -> dict[str, Any]:
    return {"type": "array", "items": item, "minItems": n, "maxItems": n}


def _header(name: str, version: int) -> dict[str, Any]:
    return {
        "schema": {"const": name},
        "version": {"const": version},
        "sender": _NAME,
        "seq": _COUNT,
        "tick": {"type": "integer", "minimum": 0, "maximum": 2**40},
        "sent_at": {"type": "number", "minimum": 0.0, "maximum": 1.0e11},
    }


def _object(name: str, version: int, props: dict[str, Any], title: str) -> dict[str, Any]:
    all_props = {**_header(name, version), **props}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": name,
        "description": title,
        "type": "object",
        "properties": all_props,
        "required": list(all_props),
        "additionalProperties": False,
    }


TRACK_BATCH_SCHEMA = _object(
    "coop.TrackBatch",
    1,
    {
        "frame": {"enum": ["camera", "ground"]},
        "tracks": {
            "type": "array",
            "maxItems": MAX_TRACKS,
            "items": {
                "type": "object",
                "properties": {
                    "id": {"type": "integer", "minimum": 0, "maximum": 2**31},
                    "p": _vec(_POS, 3),
                    "v": _vec(_VEL, 3),
                    "cov": {"type": ["array", "null"], "items": _COV, "minItems": 9, "maxItems": 9},
                    "visible": {"type": "boolean"},
                },
                "required": ["id", "p", "v", "cov", "visible"],
                "additionalProperties": False,
            },
        },
    },
    "One agent's tracks at one 0.4 s tick: positions (m) and velocities (m/s) in its camera frame",
)

FORECAST_BATCH_SCHEMA = _object(
    "coop.ForecastBatch",
    1,
    {
        "frame": {"const": "ego_ground"},
        "model": {"type": "string", "maxLength": 64},
        "inputs": {
            "type": "array",
            "maxItems": 1024,
            "items": {
                "type": "object",
                "properties": {"agent": _NAME, "seq": _COUNT},
                "required": ["agent", "seq"],
                "additionalProperties": False,
            },
        },
        "forecasts": {
            "type": "array",
            "maxItems": MAX_FORECASTS,
            "items": {
                "type": "object",
                "properties": {
                    "gid": {"type": "integer", "minimum": 0, "maximum": 2**31},
                    "sources": {"type": "array", "items": _NAME, "maxItems": 64},
                    "ego_sees": {"type": "boolean"},
                    "obs_tick": {"type": "integer", "minimum": 0, "maximum": 2**40},
                    "age_s": {"type": "number", "minimum": 0.0, "maximum": 1.0e6},
                    "state": {"type": "array", "items": _POS, "minItems": 4, "maxItems": 4},
                    "means": _vec(_vec(_POS, 2), PRED_STEPS),
                    "covs": _vec(_vec(_COV, 3), PRED_STEPS),
                },
                "required": ["gid", "sources", "ego_sees", "obs_tick", "age_s", "state", "means", "covs"],
                "additionalProperties": False,
            },
        },
    },
    "The ego's forecasts at one tick: 12 future means (m) and covariances [sxx, sxy, syy] (m^2), ego ground frame",
)

POSE_ESTIMATE_SCHEMA = _object(
    "coop.PoseEstimate",
    1,
    {
        "camera": _NAME,
        "reference": _NAME,
        "R": _vec({"type": "number", "minimum": -1.0001, "maximum": 1.0001}, 9),
        "t": _vec(_POS, 3),
        "source": {"enum": ["configured", "estimated", "chained", "stored"]},
        "scale_known": {"type": "boolean"},
        "rot_std_deg": {"type": "number", "minimum": 0.0, "maximum": 360.0},
        "trans_std_m": {"type": "number", "minimum": 0.0, "maximum": 1.0e4},
        "inliers": _COUNT,
        "residual": {"type": "number", "minimum": 0.0, "maximum": 1.0e6},
        "estimated_at": {"type": "number", "minimum": 0.0, "maximum": 1.0e11},
    },
    "Pose of `camera` relative to `reference`: X_camera = R X_reference + t (R row-major, t metres)",
)

HEALTH_SCHEMA = _object(
    "coop.Health",
    1,
    {
        "counters": {"type": "object", "maxProperties": 256, "additionalProperties": _COUNT},
        "staleness_s": {
            "type": "object",
            "maxProperties": 256,
            "additionalProperties": {"type": "number", "minimum": 0.0, "maximum": 1.0e11},
        },
        "timings_ms": {
            "type": "object",
            "maxProperties": 256,
            "additionalProperties": {"type": "number", "minimum": 0.0, "maximum": 1.0e9},
        },
        "status": {"type": "string", "maxLength": 256},
    },
    "A daemon's counters, per-agent staleness (s) and stage timings (ms)",
)

MAX_BYTES = {
    "coop.TrackBatch": 256 * 1024,
    "coop.ForecastBatch": 2 * 1024 * 1024,
    "coop.PoseEstimate": 16 * 1024,
    "coop.Health": 64 * 1024,
}


@dataclass
class Header:
    sender: str
    seq: int
    tick: int
    sent_at: float


@dataclass
class Track:
    """One track at one tick. p, v: (3,) camera frame, m and m/s; cov: (3, 3) m^2 of p, or None."""

    id: int
    p: np.ndarray
    v: np.ndarray
    cov: np.ndarray | None
    visible: bool


@dataclass
class TrackBatch:
    header: Header
    tracks: list[Track]
    frame: str = "camera"
    SCHEMA = TRACK_BATCH_SCHEMA


@dataclass
class Forecast:
    """One global track's forecast, ego ground frame: `state` (4,) the fused {x, y, u, v} at `obs_tick`
    (m, m/s); means (12, 2) m and covs (12, 2, 2) m^2 for ticks obs_tick + 1 ... obs_tick + 12."""

    gid: int
    sources: list[str]
    ego_sees: bool
    obs_tick: int
    age_s: float
    state: np.ndarray
    means: np.ndarray
    covs: np.ndarray


@dataclass
class ForecastBatch:
    header: Header
    forecasts: list[Forecast]
    model: str
    inputs: list[tuple[str, int]] = field(default_factory=list)
    SCHEMA = FORECAST_BATCH_SCHEMA


@dataclass
class PoseEstimate:
    header: Header
    camera: str
    reference: str
    R: np.ndarray
    t: np.ndarray
    source: str
    scale_known: bool = True
    rot_std_deg: float = 0.0
    trans_std_m: float = 0.0
    inliers: int = 0
    residual: float = 0.0
    estimated_at: float = 0.0
    SCHEMA = POSE_ESTIMATE_SCHEMA


@dataclass
class Health:
    header: Header
    counters: dict[str, int]
    staleness_s: dict[str, float]
    timings_ms: dict[str, float]
    status: str = "ok"
    SCHEMA = HEALTH_SCHEMA


Message = TrackBatch | ForecastBatch | PoseEstimate | Health
M = TypeVar("M", TrackBatch, ForecastBatch, PoseEstimate, Health)
SCHEMAS: dict[str, dict[str, Any]] = {
    s["title"]: s for s in (TRACK_BATCH_SCHEMA, FORECAST_BATCH_SCHEMA, POSE_ESTIMATE_SCHEMA, HEALTH_SCHEMA)
}


def _r(x: float) -> float:
    return round(float(x), 6)


def _header_dict(name: str, h: Header) -> dict[str, Any]:
    return {"schema": name, "version": 1, "sender": h.sender, "seq": h.seq, "tick": h.tick, "sent_at": h.sent_at}


def to_dict(msg: Message) -> dict[str, Any]:
    """The JSON object of a message (floats rounded to 1e-6, so a decoded copy re-encodes identically)."""
    name = msg.SCHEMA["title"]
    d = _header_dict(name, msg.header)
    if isinstance(msg, TrackBatch):
        d["frame"] = msg.frame
        d["tracks"] = [
            {
                "id": int(t.id),
                "p": [_r(x) for x in t.p],
                "v": [_r(x) for x in t.v],
                "cov": None if t.cov is None else [_r(x) for x in np.asarray(t.cov).reshape(9)],
                "visible": bool(t.visible),
            }
            for t in msg.tracks
        ]
    elif isinstance(msg, ForecastBatch):
        d["frame"] = "ego_ground"
        d["model"] = msg.model
        d["inputs"] = [{"agent": a, "seq": int(s)} for a, s in msg.inputs]
        d["forecasts"] = [
            {
                "gid": int(f.gid),
                "sources": list(f.sources),
                "ego_sees": bool(f.ego_sees),
                "obs_tick": int(f.obs_tick),
                "age_s": _r(f.age_s),
                "state": [_r(x) for x in np.asarray(f.state).reshape(4)],
                "means": [[_r(x), _r(y)] for x, y in np.asarray(f.means)],
                "covs": [[_r(c[0, 0]), _r(c[0, 1]), _r(c[1, 1])] for c in np.asarray(f.covs)],
            }
            for f in msg.forecasts
        ]
    elif isinstance(msg, PoseEstimate):
        d.update(
            camera=msg.camera,
            reference=msg.reference,
            # full precision: a replay must transform with exactly the pose the live ego used
            R=[float(x) for x in np.asarray(msg.R).reshape(9)],
            t=[float(x) for x in np.asarray(msg.t).reshape(3)],
            source=msg.source,
            scale_known=bool(msg.scale_known),
            rot_std_deg=float(msg.rot_std_deg),  # full precision, like R and t: they enter the forecasts
            trans_std_m=float(msg.trans_std_m),
            inliers=int(msg.inliers),
            residual=_r(msg.residual),
            estimated_at=_r(msg.estimated_at),
        )
    else:
        d.update(
            counters={k: int(v) for k, v in msg.counters.items()},
            staleness_s={k: _r(v) for k, v in msg.staleness_s.items()},
            timings_ms={k: _r(v) for k, v in msg.timings_ms.items()},
            status=msg.status[:256],
        )
    return d


def encode(msg: Message) -> bytes:
    """Compact JSON bytes of a message; raises ValueError if the message itself is not valid."""
    d = to_dict(msg)
    try:
        validate(d, msg.SCHEMA)
    except MessageError as exc:  # our own bug, not a user's: surface it loudly
        raise ValueError(f"refusing to encode an invalid {msg.SCHEMA['title']}: {exc}") from exc
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()


def _reject_constant(name: str) -> Any:
    raise MessageError("non_finite", f"JSON constant {name}")


def parse_json(payload: bytes, max_bytes: int) -> dict[str, Any]:
    """Bytes -> JSON object, refusing oversized, non-UTF-8, non-finite and non-object payloads."""
    if len(payload) > max_bytes:
        raise MessageError("too_large", f"{len(payload)} bytes > limit {max_bytes}")
    try:
        obj = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    except MessageError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise MessageError("malformed", f"not JSON: {str(exc)[:80]}") from None
    if not isinstance(obj, dict):
        raise MessageError("malformed", "payload is not a JSON object")
    return obj


def _check_psd(c: np.ndarray, where: str) -> None:
    if not np.allclose(c, c.T, atol=1e-6) or np.linalg.eigvalsh((c + c.T) / 2).min() < -1e-6:
        raise MessageError("out_of_range", f"{where}: covariance is not symmetric positive semi-definite")


def _parse_header(d: dict[str, Any]) -> Header:
    return Header(d["sender"], d["seq"], d["tick"], float(d["sent_at"]))


def from_dict(d: dict[str, Any], expected: type[M], known_senders: set[str] | None = None) -> M:
    """A validated JSON object -> message dataclass `expected`; raises MessageError on any violation."""
    schema = expected.SCHEMA
    name = schema["title"]
    if d.get("schema") != name:
        raise MessageError("wrong_schema", f"expected {name}, got {str(d.get('schema'))[:64]!r}")
    if d.get("version") != schema["properties"]["version"]["const"]:
        raise MessageError("version", f"{name} version {str(d.get('version'))[:16]} is not supported (want 1)")
    validate(d, schema)
    if known_senders is not None and d["sender"] not in known_senders:
        raise MessageError("unknown_sender", f"sender {d['sender']!r} is not configured")
    h = _parse_header(d)
    if expected is TrackBatch:
        tracks = []
        ids = set()
        for i, t in enumerate(d["tracks"]):
            if t["id"] in ids:
                raise MessageError("invalid", f"$.tracks[{i}]: duplicate track id {t['id']}")
            ids.add(t["id"])
            cov = None if t["cov"] is None else np.array(t["cov"], dtype=float).reshape(3, 3)
            if cov is not None:
                _check_psd(cov, f"$.tracks[{i}].cov")
            tracks.append(Track(t["id"], np.array(t["p"], float), np.array(t["v"], float), cov, t["visible"]))
        return TrackBatch(h, tracks, d["frame"])  # type: ignore[return-value]
    if expected is ForecastBatch:
        out = []
        for i, f in enumerate(d["forecasts"]):
            c = np.array(f["covs"], dtype=float)
            covs = np.stack([np.array([[r[0], r[1]], [r[1], r[2]]]) for r in c])
            for k in range(len(covs)):
                _check_psd(covs[k], f"$.forecasts[{i}].covs[{k}]")
            out.append(
                Forecast(
                    f["gid"], f["sources"], f["ego_sees"], f["obs_tick"], f["age_s"], np.array(f["state"], float),
                    np.array(f["means"], float), covs,
                )
            )
        inputs = [(x["agent"], x["seq"]) for x in d["inputs"]]
        return ForecastBatch(h, out, d["model"], inputs)  # type: ignore[return-value]
    if expected is PoseEstimate:
        R = np.array(d["R"], dtype=float).reshape(3, 3)
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise MessageError("out_of_range", "$.R is not a rotation matrix")
        keys = ("scale_known", "rot_std_deg", "trans_std_m", "inliers", "residual", "estimated_at")
        return PoseEstimate(  # type: ignore[return-value]
            h, d["camera"], d["reference"], R, np.array(d["t"], float), d["source"], *(d[k] for k in keys)
        )
    return Health(h, d["counters"], d["staleness_s"], d["timings_ms"], d["status"])  # type: ignore[return-value]


def decode(payload: bytes, expected: type[M], known_senders: set[str] | None = None) -> M:
    """Bytes from the bus -> message; raises MessageError (reason: too_large, malformed, non_finite,
    wrong_schema, version, invalid, out_of_range, unknown_sender)."""
    d = parse_json(payload, MAX_BYTES[expected.SCHEMA["title"]])
    return from_dict(d, expected, known_senders)


def schema_json(name: str) -> bytes:
    """The JSON Schema of message type `name` as bytes, for MCAP's `jsonschema` schema encoding."""
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()


def is_finite_array(a: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(a)))


