"""The agents' TrackBatches as the ego receives them: `shared.messages.decode`, an order of magnitude faster
for the batches that are valid.

`decode` validates every number through the generic schema validator and checks each covariance on its own
(about 2.5 ms for a batch of 20 tracks with covariances on this project's 2-core reference machine; 50
agents at 2.5 Hz are then a third of a core). Here the header goes through the same validator (with the
track list set aside), the tracks' structure is checked in plain Python and their numbers and covariances at
once with numpy, against the bounds read from the same JSON Schema. Whatever does not pass is handed to
`decode` itself, so a rejection carries exactly `decode`'s reason and a batch is accepted only if `decode`
accepts it, with the same content (tests/test_fuzz.py checks the two against each other).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.errors import MessageError
from shared.jsonschema_lite import validate
from shared.messages import (
    MAX_BYTES,
    MAX_TRACKS,
    TRACK_BATCH_SCHEMA,
    Header,
    Track,
    TrackBatch,
    decode,
    parse_json,
)

_TRACK = TRACK_BATCH_SCHEMA["properties"]["tracks"]["items"]
_TRACK_KEYS = frozenset(_TRACK["properties"])
_ID_MAX = _TRACK["properties"]["id"]["maximum"]
_P = _TRACK["properties"]["p"]["items"]
_V = _TRACK["properties"]["v"]["items"]
_C = _TRACK["properties"]["cov"]["items"]
_NUMBER = (int, float)


def _fast(payload: bytes, known_senders: set[str] | None) -> TrackBatch | None:
    """The batch if it is certainly valid, else None (then `decode` decides). May raise what parse_json raises."""
    d: dict[str, Any] = parse_json(payload, MAX_BYTES["coop.TrackBatch"])
    tracks = d.get("tracks")
    if d.get("schema") != "coop.TrackBatch" or type(d.get("version")) is not int or type(tracks) is not list:
        return None
    if len(tracks) > MAX_TRACKS:
        return None
    try:
        validate({**d, "tracks": []}, TRACK_BATCH_SCHEMA)
    except MessageError:
        return None
    if known_senders is not None and d["sender"] not in known_senders:
        return None
    n = len(tracks)
    ids: set[int] = set()
    with_cov = []
    for t in tracks:
        if type(t) is not dict or t.keys() != _TRACK_KEYS:
            return None
        i, p, v, c = t["id"], t["p"], t["v"], t["cov"]
        if type(i) is not int or not 0 <= i <= _ID_MAX or i in ids or type(t["visible"]) is not bool:
            return None
        ids.add(i)
        if type(p) is not list or type(v) is not list or len(p) != 3 or len(v) != 3:
            return None
        if c is not None:
            if type(c) is not list or len(c) != 9:
                return None
            with_cov.append(c)
        for x in (*p, *v, *(c or ())):
            if type(x) not in _NUMBER:
                return None
    try:  # an int too large for a float: decode says out_of_range
        pos = np.array([t["p"] for t in tracks], dtype=float).reshape(n, 3)
        vel = np.array([t["v"] for t in tracks], dtype=float).reshape(n, 3)
        covs = np.array(with_cov, dtype=float).reshape(-1, 3, 3)
    except OverflowError:
        return None
    if n:
        if not (np.all(np.isfinite(pos)) and pos.min() >= _P["minimum"] and pos.max() <= _P["maximum"]):
            return None
        if not (np.all(np.isfinite(vel)) and vel.min() >= _V["minimum"] and vel.max() <= _V["maximum"]):
            return None
    if len(covs):
        if not (np.all(np.isfinite(covs)) and covs.min() >= _C["minimum"] and covs.max() <= _C["maximum"]):
            return None
        ct = covs.transpose(0, 2, 1)
        # decode's check, per matrix: np.allclose(c, c.T, atol=1e-6) and eigvalsh((c + c.T) / 2).min() >= -1e-6
        if not np.all(np.abs(covs - ct) <= 1e-6 + 1e-5 * np.abs(ct)):
            return None
        if np.linalg.eigvalsh((covs + ct) / 2).min() < -1e-6:
            return None
    out = []
    k = 0
    for j, t in enumerate(tracks):
        cov = None
        if t["cov"] is not None:
            cov = covs[k].copy()
            k += 1
        out.append(Track(t["id"], pos[j].copy(), vel[j].copy(), cov, t["visible"]))
    h = Header(d["sender"], d["seq"], d["tick"], float(d["sent_at"]))
    return TrackBatch(h, out, d["frame"])


def decode_track_batch(payload: bytes, known_senders: set[str] | None = None) -> TrackBatch:
    """`shared.messages.decode(payload, TrackBatch, known_senders)`, faster; raises the same MessageError."""
    batch = _fast(payload, known_senders)
    return batch if batch is not None else decode(payload, TrackBatch, known_senders)
