"""coop.TrackBatch: one agent's tracks at one grid tick, on `coop/<site>/<agent>/tracks`.

Each track: `id` (unique in the batch), position `p` and velocity `v` in the agent's camera frame (m, m/s),
the covariance `cov` of p (3 x 3 row-major, m^2, symmetric positive semi-definite) or null, and `visible`
(seen this tick, or coasting). Floats are rounded to 1e-6 on the wire.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Annotated, Any, Final, Literal

import msgspec
import numpy as np

from shared.errors import MessageError
from shared.wire.codec import (
    Covariance,
    TrackId,
    Vec3Position,
    Velocity,
    decode_json,
    encode_json,
    json_decoder,
    json_schema,
    plain,
    round6,
)
from shared.wire.header import Header, WireHeader, check_sender
from shared.wire.spec import MessageSpec

NAME: Final = "coop.TrackBatch"
MAX_TRACKS = 512
MAX_BYTES = 256 * 1024
DESCRIPTION = "One agent's tracks at one 0.4 s tick: positions (m) and velocities (m/s) in its camera frame"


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


class TrackWire(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    id: TrackId
    p: Vec3Position
    v: Annotated[list[Velocity], msgspec.Meta(min_length=3, max_length=3)]
    cov: Annotated[list[Covariance], msgspec.Meta(min_length=9, max_length=9)] | None
    visible: bool


class TrackBatchWire(WireHeader, forbid_unknown_fields=True, gc=False):
    schema: Literal["coop.TrackBatch"]
    version: Literal[1]
    frame: Literal["camera", "ground"]
    tracks: Annotated[list[TrackWire], msgspec.Meta(max_length=MAX_TRACKS)]


SCHEMA = json_schema(TrackBatchWire, NAME, DESCRIPTION)
_DECODER = json_decoder(TrackBatchWire)


def covariance_ok(c: list[float]) -> bool:
    """Whether a 3 x 3 covariance (row-major) is symmetric (to 1e-6 + 1e-5 relative) and positive
    semi-definite (smallest eigenvalue of its symmetric part >= -1e-6).

    Exactly `np.allclose(C, C.T, atol=1e-6) and np.linalg.eigvalsh((C + C.T) / 2).min() >= -1e-6`, faster: a
    matrix whose leading minors are positive by more than their rounding errors is positive definite, so
    only the others need the eigenvalues (on a batch's 20 small matrices numpy's overhead is the cost)."""
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = c
    for x, y in ((c01, c10), (c02, c20), (c12, c21)):
        if not (abs(x - y) <= 1e-6 + 1e-5 * abs(y) and abs(y - x) <= 1e-6 + 1e-5 * abs(x)):
            return False
    s01, s02, s12 = (c01 + c10) / 2, (c02 + c20) / 2, (c12 + c21) / 2  # the symmetric part, as numpy has it
    m2 = c00 * c11 - s01 * s01
    e2 = abs(c00 * c11) + s01 * s01  # the size of the terms: rounding errors are ~1e-16 of it
    m3 = c00 * (c11 * c22 - s12 * s12) - s01 * (s01 * c22 - s12 * s02) + s02 * (s01 * s12 - c11 * s02)
    e3 = (abs(c00) * (abs(c11 * c22) + s12 * s12) + abs(s01) * (abs(s01 * c22) + abs(s12 * s02))
          + abs(s02) * (abs(s01 * s12) + abs(c11 * s02)))
    if c00 > 0 and m2 > 1e-12 * e2 and m3 > 1e-12 * e3:
        return True
    s = np.array([[c00, s01, s02], [s01, c11, s12], [s02, s12, c22]])
    return bool(np.linalg.eigvalsh(s).min() >= -1e-6)


def first_repeat(ids: list[int]) -> int:
    """Index of the first id that appeared before it (len(ids) if none does)."""
    seen: set[int] = set()
    for j, i in enumerate(ids):
        if i in seen:
            return j
        seen.add(i)
    return len(ids)


_NO_COV = [0.0] * 9


def decode_track_batch(payload: bytes, known_senders: AbstractSet[str] | None = None) -> TrackBatch:
    """Bytes from the bus -> TrackBatch; raises MessageError (reasons as in `shared.wire.codec`; a repeated
    track id is `invalid`, a covariance that is not positive semi-definite `out_of_range`)."""
    w = decode_json(payload, _DECODER, NAME, MAX_BYTES)
    check_sender(w.sender, known_senders)
    tw = w.tracks
    n = len(tw)
    # the first faulty track decides, a repeated id before a bad covariance of the same track
    dup = n if len({t.id for t in tw}) == n else first_repeat([t.id for t in tw])
    bad = next((j for j, t in enumerate(tw) if t.cov is not None and not covariance_ok(t.cov)), n)
    if dup < n and dup <= bad:
        raise MessageError("invalid", f"$.tracks[{dup}]: duplicate track id {tw[dup].id}")
    if bad < n:
        raise MessageError("out_of_range", f"$.tracks[{bad}].cov: covariance is not symmetric positive semi-definite")
    # one array for all numbers of the batch; each track's p, v and cov are views of its row
    rows = np.array([t.p + t.v + (_NO_COV if t.cov is None else t.cov) for t in tw], dtype=float).reshape(n, 15)
    covs = rows[:, 6:].reshape(n, 3, 3)
    tracks = [Track(t.id, rows[j, 0:3], rows[j, 3:6], None if t.cov is None else covs[j], t.visible)
              for j, t in enumerate(tw)]
    return TrackBatch(w.header(), tracks, w.frame)


def encode_track_batch(batch: TrackBatch) -> bytes:
    """Compact JSON bytes of `batch` (floats rounded to 1e-6); ValueError if it is not a valid TrackBatch."""
    ts = batch.tracks
    n = len(ts)
    p = round6(np.array([t.p for t in ts], dtype=float).reshape(n, 3)).tolist()
    v = round6(np.array([t.v for t in ts], dtype=float).reshape(n, 3)).tolist()
    with_cov = [np.reshape(t.cov, 9) for t in ts if t.cov is not None]
    covs = iter(round6(np.array(with_cov, dtype=float).reshape(-1, 9)).tolist())
    tracks = [TrackWire(int(t.id), p[j], v[j], None if t.cov is None else next(covs), bool(t.visible))
              for j, t in enumerate(ts)]
    h = batch.header
    frame: Any = batch.frame  # a str until the decoder has checked the bytes
    w = TrackBatchWire(NAME, 1, h.sender, plain(h.seq), plain(h.tick), plain(h.sent_at), frame, tracks)
    return encode_json(w, (), _DECODER, NAME)


SPEC: MessageSpec[TrackBatch] = MessageSpec(NAME, "tracks", "agent", TrackBatch, MAX_BYTES, "json", SCHEMA,
                                            encode_track_batch, decode_track_batch)
