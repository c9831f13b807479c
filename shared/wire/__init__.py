"""The wire protocol: one definition per message, one registry, one strict and fast codec per message.

Messages (one module each, holding the domain type the code uses, the msgspec struct that is its wire form,
its JSON Schema as MCAP channels store it, its size limit, its key leaf and its codec):

    tracks.py     coop.TrackBatch     coop/<site>/<agent>/tracks        agent -> ego
    features.py   coop.features       coop/<site>/<agent>/features      agent -> ego (binary, on request)
    sim_truth.py  coop.SimTruth       coop/<site>/<camera>/truth        simulator recordings only
    forecasts.py  coop.ForecastBatch  coop/<site>/ego/<ego>/forecasts   ego -> anyone
    poses.py      coop.PoseEstimate   coop/<site>/ego/<ego>/poses       ego -> anyone
    health.py     coop.Health         coop/<site>/ego/<ego>/health      ego -> anyone

`registry.py` ties names, types, leaves, limits and codecs together (`REGISTRY`, `spec_of`, `BY_LEAF`, ...);
`codec.py` is the JSON machinery they share (strict msgspec decoding with the reason keys, byte-exact
encoding, the schemas). Every JSON message carries `schema` and `version`; all but SimTruth start with the
header (`sender`, per-sender `seq`, grid `tick`, `sent_at`). Decoding checks size, syntax, finiteness, schema
name and version, every field's type and range and, when a set is given, the sender; failures raise
`MessageError` whose `reason` is a short counter key.
"""

from shared.wire.features import Features, Intrinsics, decode_features, encode_features
from shared.wire.forecasts import MAX_FORECASTS, Forecast, ForecastBatch
from shared.wire.header import Header
from shared.wire.health import Health
from shared.wire.poses import PoseEstimate
from shared.wire.registry import (
    BY_LEAF,
    BY_NAME,
    FEATURES,
    FORECAST_BATCH,
    HEALTH,
    POSE_ESTIMATE,
    REGISTRY,
    SIM_TRUTH,
    TRACK_BATCH,
    decode,
    encode,
    published_by,
    spec_of,
)
from shared.wire.sim_truth import SimTruth, TruthPedestrian
from shared.wire.spec import MessageSpec
from shared.wire.tracks import MAX_TRACKS, Track, TrackBatch

__all__ = [
    "BY_LEAF", "BY_NAME", "FEATURES", "FORECAST_BATCH", "HEALTH", "MAX_FORECASTS", "MAX_TRACKS", "POSE_ESTIMATE",
    "REGISTRY", "SIM_TRUTH", "TRACK_BATCH", "Features", "Forecast", "ForecastBatch", "Header", "Health",
    "Intrinsics", "MessageSpec", "PoseEstimate", "SimTruth", "Track", "TrackBatch", "TruthPedestrian",
    "decode", "decode_features", "encode", "encode_features", "published_by", "spec_of",
]
