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


def not_psd(covs: np.ndarray) -> np.ndarray:
    """(N,) bool: which of the (N, 3, 3) covariances are not symmetric (to 1e-6 + 1e-5 relative) positive
    semi-definite (to -1e-6)."""
    if not len(covs):
        return np.zeros(0, bool)
    ct = covs.transpose(0, 2, 1)
    symmetric = np.all(np.abs(covs - ct) <= 1e-6 + 1e-5 * np.abs(ct), axis=(1, 2))
    return ~symmetric | (np.linalg.eigvalsh((covs + ct) / 2).min(axis=1) < -1e-6)


def first_repeat(ids: list[int]) -> int:
    """Index of the first id that appeared before it (len(ids) if none does)."""
    seen: set[int] = set()
    for j, i in enumerate(ids):
        if i in seen:
            return j
        seen.add(i)
    return len(ids)


def decode_track_batch(payload: bytes, known_senders: AbstractSet[str] | None = None) -> TrackBatch:
    """Bytes from the bus -> TrackBatch; raises MessageError (reasons as in `shared.wire.codec`; a repeated
    track id is `invalid`, a covariance that is not positive semi-definite `out_of_range`)."""
    w = decode_json(payload, _DECODER, NAME, MAX_BYTES)
    check_sender(w.sender, known_senders)
    tw = w.tracks
    n = len(tw)
    pos = np.array([t.p for t in tw], dtype=float).reshape(n, 3)
    vel = np.array([t.v for t in tw], dtype=float).reshape(n, 3)
    with_cov = [j for j, t in enumerate(tw) if t.cov is not None]
    covs = np.array([tw[j].cov for j in with_cov], dtype=float).reshape(-1, 3, 3)
    # the first faulty track decides, a repeated id before a bad covariance of the same track
    dup = n if len({t.id for t in tw}) == n else first_repeat([t.id for t in tw])
    bad = np.flatnonzero(not_psd(covs))
    psd = with_cov[bad[0]] if len(bad) else n
    if dup < n and dup <= psd:
        raise MessageError("invalid", f"$.tracks[{dup}]: duplicate track id {tw[dup].id}")
    if psd < n:
        raise MessageError("out_of_range", f"$.tracks[{psd}].cov: covariance is not symmetric positive semi-definite")
    cov_of = dict(zip(with_cov, covs))
    tracks = [Track(t.id, pos[j], vel[j], cov_of.get(j), t.visible) for j, t in enumerate(tw)]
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
