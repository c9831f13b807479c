"""The header every message but the simulator's truth starts with: who sent it, its sequence number, the
grid tick it describes and when it was sent."""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass

import msgspec

from shared.errors import MessageError
from shared.wire.codec import Count, Name, Stamp, TickNumber


@dataclass
class Header:
    """sender: the publisher's name; seq: its per-sender sequence number; tick: the grid tick described (time =
    tick * STEP_S since the epoch); sent_at: the sender's wall clock at publish, s (for latency only)."""

    sender: str
    seq: int
    tick: int
    sent_at: float


class WireHeader(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    """The header fields on the wire, first in every message that has them; each message narrows `schema`
    and `version` to its own name and version."""

    schema: str
    version: int
    sender: Name
    seq: Count
    tick: TickNumber
    sent_at: Stamp

    def header(self) -> Header:
        return Header(self.sender, self.seq, self.tick, self.sent_at)


def check_sender(sender: str, known_senders: AbstractSet[str] | None) -> None:
    """MessageError `unknown_sender` unless `sender` is one of `known_senders` (None: anyone)."""
    if known_senders is not None and sender not in known_senders:
        raise MessageError("unknown_sender", f"sender {sender!r} is not configured")
