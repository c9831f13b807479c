"""coop.ForecastBatch: the ego's forecasts at one grid tick, on `coop/<site>/ego/<ego>/forecasts`.

Each forecast, ego ground frame: the global track `gid`, the agents it was fused from (`sources`), whether the
ego's own camera sees it, the tick of its last observation `obs_tick`, its `age_s` since then, the fused
`state` {x, y, u, v} at obs_tick (m, m/s), and for ticks obs_tick + 1 ... obs_tick + PRED_STEPS the `means`
(m) and covariances `covs` [sxx, sxy, syy] (m^2, positive semi-definite). `inputs` names the (agent, seq) of
every TrackBatch the tick used, so a replay can use exactly those. Floats are rounded to 1e-6 on the wire.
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
MAX_FORECASTS = 1024
MAX_INPUTS = 1024
MAX_BYTES = 2 * 1024 * 1024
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


@dataclass
class ForecastBatch:
    header: Header
    forecasts: list[Forecast]
    model: str
    inputs: list[tuple[str, int]] = field(default_factory=list)


class InputWire(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    agent: Name
    seq: Count


class ForecastWire(msgspec.Struct, forbid_unknown_fields=True, gc=False):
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


class ForecastBatchWire(WireHeader, forbid_unknown_fields=True, gc=False):
    schema: Literal["coop.ForecastBatch"]
    version: Literal[1]
    frame: Literal["ego_ground"]
    model: Annotated[str, msgspec.Meta(max_length=64)]
    inputs: Annotated[list[InputWire], msgspec.Meta(max_length=MAX_INPUTS)]
    forecasts: Annotated[list[ForecastWire], msgspec.Meta(max_length=MAX_FORECASTS)]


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
    out = [Forecast(f.gid, f.sources, f.ego_sees, f.obs_tick, f.age_s, state[i], means[i], covs[i])
           for i, f in enumerate(fw)]
    return ForecastBatch(w.header(), out, w.model, [(x.agent, x.seq) for x in w.inputs])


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
        forecasts = [ForecastWire(int(f.gid), list(f.sources), bool(f.ego_sees), int(f.obs_tick), ages[i], state[i],
                                  means[i], covs[i]) for i, f in enumerate(fs)]
    h = batch.header
    w = ForecastBatchWire(NAME, 1, h.sender, plain(h.seq), plain(h.tick), plain(h.sent_at), "ego_ground", batch.model,
                          [InputWire(a, int(s)) for a, s in batch.inputs], forecasts)
    return encode_json(w, (batch.model,), _DECODER, NAME)


SPEC: MessageSpec[ForecastBatch] = MessageSpec(NAME, "forecasts", "ego", ForecastBatch, MAX_BYTES, "json", SCHEMA,
                                               encode_forecast_batch, decode_forecast_batch)
