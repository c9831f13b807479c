"""coop.Health: a daemon's counters, per-agent staleness and stage timings, on `coop/<site>/ego/<ego>/health`.

At most MAX_ENTRIES entries per map, keys at most 64 characters; staleness (s) and timings (ms) are rounded
to 1e-6, the status line cut to 256 characters.

Version 2 adds `coverage`: running shares (0..1, rounded to 1e-6) such as the forecast regions' coverage per
horizon step (`forecast_coverage_<pct>_k<step>`, ego/health.py). A Health without it is written as version 1,
byte for byte as before; both versions are read.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from typing import Annotated, Final, Literal

import msgspec
import numpy as np

from shared.errors import MessageError
from shared.wire.codec import Count, decode_json, encode_json, json_decoder, json_schema, plain, round6
from shared.wire.header import Header, WireHeader, check_sender
from shared.wire.spec import MessageSpec

NAME: Final = "coop.Health"
MAX_BYTES = 64 * 1024
MAX_ENTRIES = 256
MAX_STATUS = 256
DESCRIPTION = "A daemon's counters, per-agent staleness (s) and stage timings (ms)"


@dataclass
class Health:
    header: Header
    counters: dict[str, int]
    staleness_s: dict[str, float]
    timings_ms: dict[str, float]
    status: str = "ok"
    coverage: dict[str, float] = field(default_factory=dict)  # version 2: shares in [0, 1]


Key = Annotated[str, msgspec.Meta(max_length=64)]


class HealthWire(WireHeader, forbid_unknown_fields=True, omit_defaults=True, gc=False):
    schema: Literal["coop.Health"]
    version: Literal[1, 2]
    counters: Annotated[dict[Key, Count], msgspec.Meta(max_length=MAX_ENTRIES)]
    staleness_s: Annotated[dict[Key, Annotated[float, msgspec.Meta(ge=0.0, le=1.0e11)]],
                           msgspec.Meta(max_length=MAX_ENTRIES)]
    timings_ms: Annotated[dict[Key, Annotated[float, msgspec.Meta(ge=0.0, le=1.0e9)]],
                          msgspec.Meta(max_length=MAX_ENTRIES)]
    status: Annotated[str, msgspec.Meta(max_length=MAX_STATUS)]
    coverage: Annotated[dict[Key, Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]],
                        msgspec.Meta(max_length=MAX_ENTRIES)] | None = None  # version 2 only, and then required


SCHEMA = json_schema(HealthWire, NAME, DESCRIPTION)
_DECODER = json_decoder(HealthWire)


def decode_health(payload: bytes, known_senders: AbstractSet[str] | None = None) -> Health:
    """Bytes from the bus -> Health; raises MessageError (reasons as in `shared.wire.codec`)."""
    w = decode_json(payload, _DECODER, NAME, MAX_BYTES)
    check_sender(w.sender, known_senders)
    if (w.version == 1) != (w.coverage is None):
        raise MessageError("invalid", "$: 'coverage' is required in version 2 and absent from version 1")
    return Health(w.header(), w.counters, w.staleness_s, w.timings_ms, w.status, w.coverage or {})


def _rounded(values: dict[str, float]) -> dict[str, float]:
    return dict(zip(values, round6(np.array(list(values.values()), dtype=float)).tolist()))


def encode_health(msg: Health) -> bytes:
    """Compact JSON bytes of `msg`; ValueError if it is not a valid Health."""
    h = msg.header
    w = HealthWire(NAME, 2 if msg.coverage else 1, h.sender, plain(h.seq), plain(h.tick), plain(h.sent_at),
                   {k: int(v) for k, v in msg.counters.items()}, _rounded(msg.staleness_s), _rounded(msg.timings_ms),
                   msg.status[:MAX_STATUS], _rounded(msg.coverage) if msg.coverage else None)
    texts = (*msg.counters, *msg.staleness_s, *msg.timings_ms, *msg.coverage, w.status)
    return encode_json(w, texts, _DECODER, NAME)


SPEC: MessageSpec[Health] = MessageSpec(NAME, "health", "ego", Health, MAX_BYTES, "json", SCHEMA, encode_health,
                                        decode_health)
