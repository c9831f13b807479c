"""The one registry of wire messages: schema name <-> message type <-> key leaf <-> size limit <-> codec.

The daemons, recording, replay, inspect and fuzz all look messages up here; a new message is one module in
`shared/wire/` with its `SPEC`, plus one line in `REGISTRY`.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from typing import Any, Literal, TypeVar, cast

from shared.wire import features, forecasts, health, poses, sim_truth, tracks
from shared.wire.spec import MessageSpec

M = TypeVar("M")

TRACK_BATCH = tracks.SPEC
FORECAST_BATCH = forecasts.SPEC
POSE_ESTIMATE = poses.SPEC
HEALTH = health.SPEC
FEATURES = features.SPEC
SIM_TRUTH = sim_truth.SPEC
REGISTRY: tuple[MessageSpec[Any], ...] = (TRACK_BATCH, FORECAST_BATCH, POSE_ESTIMATE, HEALTH, FEATURES, SIM_TRUTH)

BY_NAME: dict[str, MessageSpec[Any]] = {s.name: s for s in REGISTRY}
BY_LEAF: dict[str, MessageSpec[Any]] = {s.leaf: s for s in REGISTRY}
BY_TYPE: dict[type, MessageSpec[Any]] = {s.type: s for s in REGISTRY}
assert len(BY_NAME) == len(BY_LEAF) == len(BY_TYPE) == len(REGISTRY), "a name, leaf or type used twice"


def spec_of(message_type: type[M]) -> MessageSpec[M]:
    """The spec of a message type (KeyError for a type that is not a wire message)."""
    return cast(MessageSpec[M], BY_TYPE[message_type])


def published_by(publisher: Literal["agent", "ego"]) -> dict[str, MessageSpec[Any]]:
    """leaf -> spec of the messages on an agent's keys (`coop/<site>/<agent>/<leaf>`) or an ego's
    (`coop/<site>/ego/<ego>/<leaf>`)."""
    return {s.leaf: s for s in REGISTRY if s.publisher == publisher}


def encode(msg: Any) -> bytes:
    """The wire bytes of any message; ValueError if it is not a valid one."""
    return BY_TYPE[type(msg)].encode(msg)


def decode(payload: bytes, expected: type[M], known_senders: AbstractSet[str] | None = None) -> M:
    """Bytes from the bus -> message of type `expected`; raises MessageError whose `reason` is a counter key
    (JSON messages: too_large, malformed, non_finite, wrong_schema, version, invalid, out_of_range,
    unknown_sender)."""
    return spec_of(expected).decode(payload, known_senders)
