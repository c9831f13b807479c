"""What the registry knows about one wire message: `MessageSpec`."""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from typing import Any, Generic, Literal, TypeVar

from shared.gc_pause import gc_paused
from shared.wire.codec import schema_bytes

M = TypeVar("M")


@dataclass(frozen=True)
class MessageSpec(Generic[M]):
    """One wire message, defined once: its name, the key leaf it travels on and whose keys those are, its
    domain type, size limit, MCAP encoding, JSON Schema, and its codec.

    name: the message's `schema` field and the name of its MCAP schema (e.g. "coop.TrackBatch").
    leaf: the last chunk of its keys: `coop/<site>/<agent>/<leaf>` when `publisher` is "agent",
      `coop/<site>/ego/<ego>/<leaf>` when it is "ego".
    max_bytes: the largest payload accepted; encoding: the MCAP message encoding of its channels ("json" or
      a binary format's name); schema: its JSON Schema 2020-12 (None for a binary message).
    """

    name: str
    leaf: str
    publisher: Literal["agent", "ego"]
    type: type[M]
    max_bytes: int
    encoding: str
    schema: dict[str, Any] | None
    encoder: Callable[[M], bytes] = field(repr=False)
    decoder: Callable[[bytes, AbstractSet[str] | None], M] = field(repr=False)

    def encode(self, msg: M) -> bytes:
        """The wire bytes of `msg`; ValueError if it is not a valid message. The collector waits meanwhile
        (`shared.gc_pause`)."""
        with gc_paused():
            return self.encoder(msg)

    def decode(self, payload: bytes, known_senders: AbstractSet[str] | None = None) -> M:
        """Bytes from the bus -> message; raises MessageError whose `reason` is a counter key. With
        `known_senders`, a message from any other sender is refused (`unknown_sender`). The collector waits
        meanwhile (`shared.gc_pause`): what the decoded message keeps is tracked as usual afterwards."""
        with gc_paused():
            return self.decoder(payload, known_senders)

    def schema_json(self) -> bytes | None:
        """The JSON Schema as bytes for MCAP's `jsonschema` schema encoding (None for a binary message)."""
        return None if self.schema is None else schema_bytes(self.schema)
