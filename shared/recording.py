"""MCAP recording and reading of bus traffic.

Each key expression is one channel; the wire registry (`shared.wire`) gives by the key's leaf the message
and its encoding: JSON messages use the `jsonschema` schema encoding with the message's JSON Schema, so
standard MCAP tools can read them; the binary features message names its format as the message encoding.
Files are chunked with CRCs and rotated by size or age; the writer closes the open chunk every `flush_s`, so
a daemon killed with SIGKILL leaves a file whose chunks up to the last flush are readable with
`read_records(..., recover=True)` or `mcap recover`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from shared import keys, wire


@dataclass(frozen=True)
class ChannelSchema:
    """The schema of a channel that is no wire message (a viewer's scene, say): its name and its JSON Schema
    as bytes, stored with the `jsonschema` encoding; its messages are JSON."""

    name: str
    schema: bytes


@dataclass
class Record:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    schema: str


class Recorder:
    """Writes bus samples to rotating MCAP files `<dir>/<prefix>-<UTC time>-<n>.mcap`."""

    def __init__(
        self,
        directory: str | Path,
        prefix: str = "coop",
        rotate_bytes: float = 256e6,
        rotate_s: float = 3600.0,
        chunk_bytes: int = 256 * 1024,
        flush_s: float = 1.0,
        fsync: bool = True,
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.rotate_bytes = rotate_bytes
        self.rotate_s = rotate_s
        self.chunk_bytes = chunk_bytes
        self.flush_s = flush_s
        self.fsync = fsync
        self.files: list[Path] = []
        self.messages = 0
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._opened_at = 0.0
        self._last_flush = 0.0
        self._n = 0

    @property
    def path(self) -> Path | None:
        return self.files[-1] if self.files else None

    def _open(self) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        path = self.directory / f"{self.prefix}-{stamp}-{self._n:04d}.mcap"
        self._n += 1
        self._file = open(path, "wb")  # noqa: SIM115 - lives until rotation or close
        self._writer = Writer(self._file, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="coop")
        self._channels.clear()
        self._schemas.clear()
        self._opened_at = self._last_flush = time.monotonic()
        self.files.append(path)

    def _channel(self, topic: str, extra: ChannelSchema | None = None) -> int:
        assert self._writer is not None
        if topic not in self._channels:
            schema: bytes | None
            if extra is not None:
                name, encoding, schema = extra.name, "json", extra.schema
            else:
                spec = wire.BY_LEAF.get(keys.leaf_of(topic))  # what is not a message: JSON, schema-less
                name, encoding, schema = ("", "json", None) if spec is None else (spec.name, spec.encoding, spec.schema_json())
            schema_id = 0
            if schema is not None:
                if name not in self._schemas:
                    self._schemas[name] = self._writer.register_schema(name, "jsonschema", schema)
                schema_id = self._schemas[name]
            self._channels[topic] = self._writer.register_channel(topic, encoding, schema_id)
        return self._channels[topic]

    def write(self, topic: str, data: bytes, log_time_ns: int | None = None, publish_time_ns: int | None = None,
              schema: ChannelSchema | None = None) -> None:
        """Append one message; rotates and flushes as configured. A topic's channel takes its schema from the
        wire registry by the key's leaf, or from `schema` for a channel that is no wire message."""
        if self._writer is None:
            self._open()
        elif self._file is not None and (
            self._file.tell() >= self.rotate_bytes or time.monotonic() - self._opened_at >= self.rotate_s
        ):
            self.close()
            self._open()
        assert self._writer is not None
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self._writer.add_message(
            self._channel(topic, schema), log_time=now, data=data, publish_time=publish_time_ns or now, sequence=self.messages
        )
        self.messages += 1
        self.maybe_flush()

    def maybe_flush(self) -> None:
        if self._writer is not None and time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to disk (and fsync): what a crash can no longer lose."""
        if self._writer is None or self._file is None:
            return
        self._writer.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Finish the file properly (summary and index), so readers need no recovery."""
        if self._writer is not None and self._file is not None:
            self._writer.finish()
            self._file.close()
        self._writer = None
        self._file = None


def read_records(path: str | Path, recover: bool = False) -> Iterator[Record]:
    """Messages of an MCAP file in file order. With `recover`, a truncated or damaged tail ends the
    iteration instead of raising, so everything up to the last intact chunk is returned."""
    schemas: dict[int, str] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels[rec.channel_id]
                    yield Record(ch.topic, rec.log_time, rec.publish_time, rec.data, schemas.get(ch.schema_id, ""))
        except Exception:  # a torn tail (EndOfFile, CRC mismatch, half a record) after a crash
            if not recover:
                raise


def channel_schemas(path: str | Path) -> dict[str, tuple[str, str, dict[str, Any] | None]]:
    """topic -> (schema name, schema encoding, message encoding) as the file declares them."""
    out: dict[str, Any] = {}
    schemas: dict[int, Schema] = {}
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                s = schemas.get(rec.schema_id)
                out[rec.topic] = (s.name if s else "", s.encoding if s else "", rec.message_encoding)
    return out
