"""coop.ForecastBatch: the ego's forecasts at one grid tick, on `coop/<site>/ego/<ego>/forecasts`.

Each forecast, ego ground frame: the global track `gid`, the agents it was fused from (`sources`), whether the
ego's own camera sees it, the tick of its last observation `obs_tick`, its `age_s` since then, the fused
`state` {x, y, u, v} at obs_tick (m, m/s), and for ticks obs_tick + 1 ... obs_tick + PRED_STEPS the `means`
(m) and covariances `covs` [sxx, sxy, syy] (m^2, positive semi-definite). `inputs` names the (agent, seq) of
every TrackBatch the tick used, so a replay can use exactly those. Floats are rounded to 1e-6 on the wire.

Version 2 adds calibrated regions: the batch's `regions` says for which coverages (fractions, e.g. 0.90 and
0.95) each forecast carries `radii` (12 x C Mahalanobis radii, dimensionless: the region of coverage c at step
k is {x : (x - mean)^T cov^-1 (x - mean) <= radii[k][c]^2}), and which calibration state made them (`online`:
whether they are scaled online, `updates`: the checks applied so far, `scales` 12 x C: the factors applied
to the offline radii). A batch without regions is written as version 1, byte for byte as before; both
versions are read.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from itertools import chain
from typing import Annotated, Final, Literal

import msgspec
import numpy as np

from shared.errors import MessageError
from shared.timegrid import PRED_STEPS
from shared.wire.codec import (
    Count,
    Covariance,
    Name,
    Position,
    TickNumber,
    TrackId,
    decode_json,
    encode_json,
    json_decoder,
    json_schema,
    plain,
    round6,
)
from shared.wire.header import Header, WireHeader, check_sender
from shared.wire.spec import MessageSpec

NAME: Final = "coop.ForecastBatch"
MAX_FORECASTS = 4096  # a site of 200 cameras x 20 pedestrians in one batch
MAX_INPUTS = 1024
MAX_BYTES = 8 * 1024 * 1024  # 4096 forecasts with 4 regions each take about 5.5 MB
MAX_REGIONS = 4  # coverages per batch
DESCRIPTION = ("The ego's forecasts at one tick: 12 future means (m) and covariances [sxx, sxy, syy] (m^2), "
               "ego ground frame")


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
    radii: np.ndarray | None = None  # (12, C) Mahalanobis radii for the batch's `regions.coverages`


@dataclass
class RegionState:
    """Which regions a batch's forecasts carry: `coverages` (C,) fractions; the calibration state that made
    them: `online` (scaled online or the offline fit as is), `updates` (checks applied so far), `scales`
    (12, C) factors applied to the offline radii."""

    coverages: tuple[float, ...]
    online: bool
    updates: int
    scales: np.ndarray


@dataclass
class ForecastBatch:
    header: Header
    forecasts: list[Forecast]
    model: str
    inputs: list[tuple[str, int]] = field(default_factory=list)
    regions: RegionState | None = None  # version 2: every forecast then has `radii`


class InputWire(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    agent: Name
    seq: Count


Radius = Annotated[float, msgspec.Meta(ge=0.0, le=1.0e4)]


class ForecastWire(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True, gc=False):
    gid: TrackId
    sources: Annotated[list[Name], msgspec.Meta(max_length=64)]
    ego_sees: bool
    obs_tick: TickNumber
    age_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e6)]
    state: Annotated[list[Position], msgspec.Meta(min_length=4, max_length=4)]
    means: Annotated[list[Annotated[list[Position], msgspec.Meta(min_length=2, max_length=2)]],
                     msgspec.Meta(min_length=PRED_STEPS, max_length=PRED_STEPS)]
    covs: Annotated[list[Annotated[list[Covariance], msgspec.Meta(min_length=3, max_length=3)]],
                    msgspec.Meta(min_length=PRED_STEPS, max_length=PRED_STEPS)]
    # version 2: 12 x C Mahalanobis radii, C = len(regions.coverages)
    radii: Annotated[list[Annotated[list[Radius], msgspec.Meta(min_length=1, max_length=MAX_REGIONS)]],
                     msgspec.Meta(min_length=PRED_STEPS, max_length=PRED_STEPS)] | None = None


class RegionsWire(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    coverages: Annotated[list[Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)]],
                         msgspec.Meta(min_length=1, max_length=MAX_REGIONS)]
    online: bool
    updates: Count
    scales: Annotated[list[Annotated[list[Radius], msgspec.Meta(min_length=1, max_length=MAX_REGIONS)]],
                      msgspec.Meta(min_length=PRED_STEPS, max_length=PRED_STEPS)]


class ForecastBatchWire(WireHeader, forbid_unknown_fields=True, omit_defaults=True, gc=False):
    schema: Literal["coop.ForecastBatch"]
    version: Literal[1, 2]
    frame: Literal["ego_ground"]
    model: Annotated[str, msgspec.Meta(max_length=64)]
    inputs: Annotated[list[InputWire], msgspec.Meta(max_length=MAX_INPUTS)]
    forecasts: Annotated[list[ForecastWire], msgspec.Meta(max_length=MAX_FORECASTS)]
    regions: RegionsWire | None = None  # version 2 only, and then required


SCHEMA = json_schema(ForecastBatchWire, NAME, DESCRIPTION)
_DECODER = json_decoder(ForecastBatchWire)


def not_psd(c: np.ndarray) -> np.ndarray:
    """Indices of the (N, 3) covariances [sxx, sxy, syy] whose smallest eigenvalue is below -1e-6, exactly as
    `np.linalg.eigvalsh` tells; those whose leading minors are positive beyond rounding are positive definite
    without it (nearly all: the eigenvalues of thousands of small matrices are the cost otherwise)."""
    sxx, sxy, syy = c[:, 0], c[:, 1], c[:, 2]
    sure = (sxx > 0) & (sxx * syy - sxy * sxy > 1e-12 * (np.abs(sxx * syy) + sxy * sxy))
    doubt = np.flatnonzero(~sure)
    if not len(doubt):
        return doubt
    m = np.stack([sxx[doubt], sxy[doubt], sxy[doubt], syy[doubt]], axis=-1).reshape(-1, 2, 2)
    return doubt[np.linalg.eigvalsh(m).min(axis=1) < -1e-6]


def _flat(rows: list[list[list[float]]], count: int) -> np.ndarray:
    """The numbers of lists of lists, in order, as one flat array (numpy reads nested lists slowly)."""
    return np.fromiter(chain.from_iterable(chain.from_iterable(rows)), float, count)


def decode_forecast_batch(payload: bytes, known_senders: AbstractSet[str] | None = None) -> ForecastBatch:
    """Bytes from the bus -> ForecastBatch; raises MessageError (reasons as in `shared.wire.codec`; a
    covariance that is not positive semi-definite is `out_of_range`)."""
    w = decode_json(payload, _DECODER, NAME, MAX_BYTES)
    check_sender(w.sender, known_senders)
    fw = w.forecasts
    n = len(fw)
    state = np.array([f.state for f in fw], dtype=float).reshape(n, 4)
    means = _flat([f.means for f in fw], n * PRED_STEPS * 2).reshape(n, PRED_STEPS, 2)
    c = _flat([f.covs for f in fw], n * PRED_STEPS * 3).reshape(n, PRED_STEPS, 3)
    covs = np.stack([c[..., 0], c[..., 1], c[..., 1], c[..., 2]], axis=-1).reshape(n, PRED_STEPS, 2, 2)
    bad = not_psd(c.reshape(-1, 3))
    if len(bad):
        i, k = divmod(int(bad[0]), PRED_STEPS)
        raise MessageError("out_of_range",
                           f"$.forecasts[{i}].covs[{k}]: covariance is not symmetric positive semi-definite")
    regions = _regions(w)
    out = [Forecast(f.gid, f.sources, f.ego_sees, f.obs_tick, f.age_s, state[i], means[i], covs[i],
                    None if f.radii is None else np.array(f.radii, dtype=float)) for i, f in enumerate(fw)]
    return ForecastBatch(w.header(), out, w.model, [(x.agent, x.seq) for x in w.inputs], regions)


def _regions(w: ForecastBatchWire) -> RegionState | None:
    """The batch's RegionState (version 2), after checking that the version and the radii agree with it."""
    r = w.regions
    if w.version == 1:
        if r is not None or any(f.radii is not None for f in w.forecasts):
            raise MessageError("invalid", "$: version 1 carries no 'regions' or 'radii' (they came in version 2)")
        return None
    if r is None:
        raise MessageError("invalid", "$: missing field 'regions' (required in version 2)")
    c = len(r.coverages)
    if any(len(row) != c for row in r.scales):
        raise MessageError("invalid", f"$.regions.scales: expected {c} values per step (one per coverage)")
    for i, f in enumerate(w.forecasts):
        if f.radii is None:
            raise MessageError("invalid", f"$.forecasts[{i}]: missing field 'radii' (required in version 2)")
        if any(len(row) != c for row in f.radii):
            raise MessageError("invalid", f"$.forecasts[{i}].radii: expected {c} values per step (one per coverage)")
    return RegionState(tuple(r.coverages), r.online, r.updates, np.array(r.scales, dtype=float))


def encode_forecast_batch(batch: ForecastBatch) -> bytes:
    """Compact JSON bytes of `batch` (floats rounded to 1e-6); ValueError if it is not a valid ForecastBatch."""
    fs = batch.forecasts
    n = len(fs)
    forecasts = []
    if n:
        state = round6(np.array([np.reshape(f.state, 4) for f in fs], dtype=float)).tolist()
        means = round6(np.array([f.means for f in fs], dtype=float)).tolist()
        c = np.array([f.covs for f in fs], dtype=float)
        covs = round6(np.stack([c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]], axis=-1)).tolist()
        ages = round6(np.array([f.age_s for f in fs], dtype=float)).tolist()
        radii: list[object] = [None] * n
        if batch.regions is not None:
            if any(f.radii is None for f in fs):
                raise ValueError(f"refusing to encode an invalid {NAME}: a batch with regions needs every "
                                 "forecast's radii")
            radii = round6(np.array([f.radii for f in fs], dtype=float)).tolist()
        forecasts = [ForecastWire(int(f.gid), list(f.sources), bool(f.ego_sees), int(f.obs_tick), ages[i], state[i],
                                  means[i], covs[i], radii[i]) for i, f in enumerate(fs)]  # type: ignore[arg-type]
    h = batch.header
    g = batch.regions
    regions = None if g is None else RegionsWire([float(p) for p in g.coverages], bool(g.online), int(g.updates),
                                                 round6(np.asarray(g.scales, dtype=float)).tolist())
    w = ForecastBatchWire(NAME, 1 if g is None else 2, h.sender, plain(h.seq), plain(h.tick), plain(h.sent_at),
                          "ego_ground", batch.model, [InputWire(a, int(s)) for a, s in batch.inputs], forecasts,
                          regions)
    return encode_json(w, (batch.model,), _DECODER, NAME)


SPEC: MessageSpec[ForecastBatch] = MessageSpec(NAME, "forecasts", "ego", ForecastBatch, MAX_BYTES, "json", SCHEMA,
                                               encode_forecast_batch, decode_forecast_batch)
