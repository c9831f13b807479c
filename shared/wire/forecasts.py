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
from typing import Annotated, Any, Final, Literal

import msgspec
import numpy as np

from shared.errors import MessageError
from shared.timegrid import PRED_STEPS
from shared.wire.codec import (
    COUNT_MAX,
    COVARIANCE_MAX,
    NAME_RE,
    POSITION_MAX,
    STAMP_MAX,
    TICK_MAX,
    TRACK_ID_MAX,
    Count,
    Covariance,
    Name,
    Position,
    TickNumber,
    TrackId,
    decode_json,
    encode_json,
    float_as_repr,
    json_decoder,
    json_schema,
    laid_out_as_repr,
    plain,
    round6,
    safe_texts,
)
from shared.wire.header import Header, WireHeader, check_sender
from shared.wire.spec import MessageSpec

NAME: Final = "coop.ForecastBatch"
MAX_FORECASTS = 4096  # a site of 200 cameras x 20 pedestrians in one batch
MAX_INPUTS = 1024
MAX_BYTES = 8 * 1024 * 1024  # 4096 forecasts with 4 regions each take about 5.5 MB
MAX_REGIONS = 4  # coverages per batch
MAX_SOURCES = 64  # agents one forecast is fused from
MAX_MODEL_CHARS = 64
MAX_AGE_S = 1.0e6
MAX_RADIUS = 1.0e4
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


Radius = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_RADIUS)]


class ForecastWire(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True, gc=False):
    gid: TrackId
    sources: Annotated[list[Name], msgspec.Meta(max_length=MAX_SOURCES)]
    ego_sees: bool
    obs_tick: TickNumber
    age_s: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_AGE_S)]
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
    model: Annotated[str, msgspec.Meta(max_length=MAX_MODEL_CHARS)]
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
    """Compact JSON bytes of `batch` (floats rounded to 1e-6); ValueError if it is not a valid ForecastBatch.

    A batch of thousands of forecasts is not decoded again to be validated, as the other messages are
    (`shared.wire.codec.encode_json`): its fields are checked on the arrays they are written from, against
    the same bounds, before anything is built (`tests/test_wire_forecast_checks.py` holds the two equal)."""
    texts = (batch.model,)
    laid_out = safe_texts(texts)
    return encode_json(_wire(batch, check=True, floats_as_repr=laid_out), texts, None, NAME, floats_as_repr=laid_out)


def _wire(batch: ForecastBatch, check: bool, floats_as_repr: bool = False) -> ForecastBatchWire:
    """The wire struct of `batch`; with `check`, ValueError naming the first field the receiver's decoder
    would refuse; with `floats_as_repr`, its floats laid out as `repr` (`shared.wire.codec.laid_out_as_repr`)."""
    lay = laid_out_as_repr if floats_as_repr else _as_is
    fs = batch.forecasts
    n = len(fs)
    forecasts = []
    problems: list[str] = []
    if n:
        state = round6(_rows([f.state for f in fs], 4))
        means = round6(np.array([f.means for f in fs], dtype=float))
        c = np.array([f.covs for f in fs], dtype=float)
        covs = round6(np.stack([c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]], axis=-1))
        ages = round6(np.array([f.age_s for f in fs], dtype=float))
        radii_rows: list[object] = [None] * n
        if batch.regions is not None:
            if any(f.radii is None for f in fs):
                raise ValueError(f"refusing to encode an invalid {NAME}: a batch with regions needs every "
                                 "forecast's radii")
            radii = round6(np.array([f.radii for f in fs], dtype=float))
            if check:
                problems += _out_of(radii, 0.0, MAX_RADIUS, "radii", shape=(n, PRED_STEPS, None))
            radii_rows = lay(radii.tolist(), radii)
        if check:
            problems += _out_of(state, -POSITION_MAX, POSITION_MAX, "state", shape=(n, 4))
            problems += _out_of(means, -POSITION_MAX, POSITION_MAX, "means", shape=(n, PRED_STEPS, 2))
            problems += _out_of(covs, -COVARIANCE_MAX, COVARIANCE_MAX, "covs", shape=(n, PRED_STEPS, 3))
            problems += _out_of(ages, 0.0, MAX_AGE_S, "age_s", shape=(n,))
            problems += _forecast_fields(fs)
        state_rows, mean_rows = lay(state.tolist(), state), lay(means.tolist(), means)
        cov_rows, age_rows = lay(covs.tolist(), covs), lay(ages.tolist(), ages)
        forecasts = [ForecastWire(int(f.gid), list(f.sources), bool(f.ego_sees), int(f.obs_tick), age_rows[i],
                                  state_rows[i], mean_rows[i], cov_rows[i], radii_rows[i])  # type: ignore[arg-type]
                     for i, f in enumerate(fs)]
    h = batch.header
    g = batch.regions
    regions = None
    if g is not None:
        scales = round6(np.asarray(g.scales, dtype=float))
        coverages = [float(p) for p in g.coverages]
        if check:
            problems += _out_of(scales, 0.0, MAX_RADIUS, "regions.scales", shape=(PRED_STEPS, None))
            problems += _out_of(np.array(coverages), 0.0, 1.0, "regions.coverages", shape=(None,), open_ends=True)
            if not 0 <= int(g.updates) <= COUNT_MAX:
                problems.append(f"regions.updates: {g.updates!r}")
        regions = RegionsWire(lay(coverages, np.array(coverages)), bool(g.online), int(g.updates),
                              lay(scales.tolist(), scales))
    if check:
        problems += _batch_fields(batch)
        if problems:
            raise ValueError(f"refusing to encode an invalid {NAME}: {problems[0]}")
    sent_at = plain(h.sent_at)
    if floats_as_repr and type(sent_at) is float:
        sent_at = float_as_repr(sent_at)
    return ForecastBatchWire(NAME, 1 if g is None else 2, h.sender, plain(h.seq), plain(h.tick), sent_at,
                             "ego_ground", batch.model, [InputWire(a, int(s)) for a, s in batch.inputs], forecasts,
                             regions)


def _as_is(rows: list[Any], values: np.ndarray) -> list[Any]:
    return rows


def _rows(values: list[Any], size: int) -> np.ndarray:
    """(n, size) float array of n values of `size` numbers each, as np.reshape(value, size) reads them: in one
    call when they are all 1-D arrays of that size (numpy's per-call overhead is the cost otherwise)."""
    if all(type(v) is np.ndarray and v.shape == (size,) for v in values):
        return np.array(values, dtype=float).reshape(len(values), size)
    return np.array([np.reshape(v, size) for v in values], dtype=float).reshape(len(values), size)


def _out_of(values: np.ndarray, lo: float, hi: float, name: str, shape: tuple[int | None, ...],
            open_ends: bool = False) -> list[str]:
    """[what is wrong] if `values` do not have `shape` (None: any length from 1 to MAX_REGIONS) or any is
    non-finite or outside [lo, hi] ((lo, hi) with `open_ends`); [] otherwise."""
    if values.ndim != len(shape) or any(
            (want is None and not 1 <= got <= MAX_REGIONS) or (want is not None and got != want)
            for got, want in zip(values.shape, shape, strict=True)):
        return [f"{name}: shape {values.shape}"]
    with np.errstate(invalid="ignore"):
        inside = (values > lo) & (values < hi) if open_ends else (values >= lo) & (values <= hi)
    if inside.all():
        return []
    at = np.unravel_index(int(np.flatnonzero(~inside.reshape(-1))[0]), values.shape)
    return [f"{name}{list(map(int, at))}: {values[at]!r} is not within [{lo}, {hi}]"]


def _is_int(x: object, lo: int, hi: int) -> bool:
    """Whether `x` is written as a JSON integer within [lo, hi] (numpy integers are; bools and floats are not)."""
    x = plain(x)
    return type(x) is int and lo <= x <= hi


def _is_number(x: object, lo: float, hi: float) -> bool:
    """Whether `x` is written as a JSON number (integer or float, not a bool) within [lo, hi]."""
    x = plain(x)
    return isinstance(x, int | float) and not isinstance(x, bool) and lo <= x <= hi  # NaN is within nothing


def _forecast_fields(fs: list[Forecast]) -> list[str]:
    """What is wrong with the forecasts' non-array fields, first problem only ([] if nothing); gid and
    obs_tick as the wire writes them, int() of the given values."""
    if len(fs) > MAX_FORECASTS:
        return [f"forecasts: {len(fs)} > {MAX_FORECASTS}"]
    named: set[str] = set()  # sources already found to be names: a site has a few, each in many forecasts
    for i, f in enumerate(fs):
        if not 0 <= int(f.gid) <= TRACK_ID_MAX:
            return [f"forecasts[{i}].gid: {f.gid!r}"]
        if not 0 <= int(f.obs_tick) <= TICK_MAX:
            return [f"forecasts[{i}].obs_tick: {f.obs_tick!r}"]
        if len(f.sources) > MAX_SOURCES or not all(_is_name(a, named) for a in f.sources):
            return [f"forecasts[{i}].sources: {list(f.sources)[:4]!r}"]
    return []


def _is_name(a: object, named: set[str]) -> bool:
    """Whether `a` is a name (`NAME_RE`), remembering those that are in `named`."""
    if type(a) is str and a in named:
        return True
    if isinstance(a, str) and NAME_RE.search(a):
        if type(a) is str:
            named.add(a)
        return True
    return False


def _batch_fields(batch: ForecastBatch) -> list[str]:
    """What is wrong with the header, the model and the inputs, first problem only ([] if nothing)."""
    h = batch.header
    if not (isinstance(h.sender, str) and NAME_RE.search(h.sender)):
        return [f"sender: {h.sender!r}"]
    if not _is_int(h.seq, 0, COUNT_MAX):
        return [f"seq: {h.seq!r}"]
    if not _is_int(h.tick, 0, TICK_MAX):
        return [f"tick: {h.tick!r}"]
    if not _is_number(h.sent_at, 0.0, STAMP_MAX):
        return [f"sent_at: {h.sent_at!r}"]
    if not isinstance(batch.model, str) or len(batch.model) > MAX_MODEL_CHARS:
        return [f"model: {str(batch.model)[:80]!r}"]
    if len(batch.inputs) > MAX_INPUTS:
        return [f"inputs: {len(batch.inputs)} > {MAX_INPUTS}"]
    for j, (agent, seq) in enumerate(batch.inputs):
        if not (isinstance(agent, str) and NAME_RE.search(agent)) or not 0 <= int(seq) <= COUNT_MAX:
            return [f"inputs[{j}]: {(agent, seq)!r}"]
    return []


SPEC: MessageSpec[ForecastBatch] = MessageSpec(NAME, "forecasts", "ego", ForecastBatch, MAX_BYTES, "json", SCHEMA,
                                               encode_forecast_batch, decode_forecast_batch)
