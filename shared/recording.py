"""MCAP recording and reading of bus traffic.

Each key expression is one channel; the wire registry (`shared.wire`) gives by the key's leaf the message
and its encoding: JSON messages use the `jsonschema` schema encoding with the message's JSON Schema, so
standard MCAP tools can read them; the binary features message names its format as the message encoding.
Files are chunked with CRCs and rotated by size or age; the writer closes the open chunk every `flush_s` (a
`live` recorder, whose log times are the receipt times on this host's clock, also once the chunk's oldest
message was received `flush_s` ago, however late it was written), so a daemon killed with SIGKILL leaves a
file whose chunks up to the last flush are readable with
`read_records(..., recover=True)` or `mcap recover`; recovery reads every intact chunk (by the file's chunk
index when it has one), not only those before the first damaged one.

Files are created exclusively, and a daemon's Recorder holds a lock (`<dir>/.<prefix>.lock`) on its prefix, so
two processes never write the same file. A disk fault (full, read-only) closes the file cleanly: it is cut
back to its last complete chunk and ended properly, so everything written before the fault stays readable;
`RetryingRecorder` (a daemon's) then counts what it cannot record and tries a new file every `retry_s`.
Before each new file, the oldest files of the prefix are removed to keep `max_total_bytes` and `keep_s`.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from shared import keys, wire
from shared.errors import CoopError

log = logging.getLogger("coop.recording")


class RecordingError(CoopError):
    """A recording that cannot be written (disk full, read-only, another process's) or read (not an MCAP file);
    `reason` in a few words (the OS's, e.g. 'No space left on device'), the message names the file too."""

    def __init__(self, message: str, reason: str = "") -> None:
        super().__init__(message)
        self.reason = reason or message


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


class _Sink:
    """The file as the MCAP writer sees it: each write goes to the OS at once, whole or raising, so after a fault
    the file holds exactly the bytes `tell()` counts and no buffer is left to flush into it later."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            self.pos += n
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass


def proper_ending() -> bytes:
    """The bytes that end an MCAP data section without a summary: DataEnd, a Footer saying there is no
    summary, the closing magic (46 bytes), so a strict reader reads the file to its end."""
    b = RecordBuilder()
    DataEnd(0).write(b)
    Footer(0, 0, 0).write(b)
    return bytes(b.end()) + MCAP0_MAGIC


def files_to_remove(files: list[tuple[Path, int, float]], max_total_bytes: float, reserve_bytes: float,
                    keep_s: float, now: float) -> list[Path]:
    """Which recordings to delete before a new file opens: `files` (path, size in bytes, mtime in s since the
    epoch), those older than `keep_s` and then the oldest until the rest and `reserve_bytes` (the new file's
    size at rotation) fit in `max_total_bytes`."""
    ordered = sorted(files, key=lambda f: (f[2], str(f[0])))
    out = [f[0] for f in ordered if now - f[2] > keep_s]
    rest = [f for f in ordered if f[0] not in out]
    total = sum(f[1] for f in rest) + reserve_bytes
    for path, size, _ in rest:
        if total <= max_total_bytes:
            break
        out.append(path)
        total -= size
    return out


class Recorder:
    """Writes bus samples to rotating MCAP files `<dir>/<prefix>-<UTC time>-<n>.mcap`. OSError from the disk
    becomes RecordingError after the file is closed cleanly (see the module's docstring)."""

    def __init__(
        self,
        directory: str | Path,
        prefix: str = "coop",
        rotate_bytes: float = 256e6,
        rotate_s: float = 3600.0,
        chunk_bytes: int = 256 * 1024,
        flush_s: float = 1.0,
        fsync: bool = True,
        max_total_bytes: float = float("inf"),
        keep_s: float = float("inf"),
        lock: bool = False,
        live: bool = False,
    ) -> None:
        """`lock`: take the prefix's lock in the directory before the first file (a daemon's recording, which
        no other process may share); `max_total_bytes`, `keep_s`: what `_prune` keeps; `live`: the log times
        written are when this host received the messages (time.time_ns), so a flush is also due once the
        oldest unflushed one is `flush_s` old: a message that waited before it was written (while the ego
        processed a tick) is not kept in memory a full `flush_s` more."""
        self.directory = Path(directory)
        self.locking = lock
        self.prefix = prefix
        self.rotate_bytes = rotate_bytes
        self.rotate_s = rotate_s
        self.chunk_bytes = chunk_bytes
        self.flush_s = flush_s
        self.fsync = fsync
        self.live = live
        self._oldest_ns: int | None = None  # live: the earliest log time written since the last flush
        self.max_total_bytes = max_total_bytes
        self.keep_s = keep_s
        self.files: list[Path] = []
        self.removed: list[Path] = []  # old recordings deleted to keep max_total_bytes / keep_s
        self.messages = 0
        self.lost = 0  # messages written but not yet on disk when a fault closed their file
        self._sink: _Sink | None = None
        self._writer: Writer | None = None
        self._lock: int | None = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._opened_at = 0.0
        self._last_flush = 0.0
        self._n = 0
        self._durable: list[tuple[int, int]] = [(0, 0)]  # (file offset, messages) at each record boundary on disk

    @property
    def path(self) -> Path | None:
        return self.files[-1] if self.files else None

    def lock(self) -> None:
        """Take the prefix's lock in the directory (creating the directory); RecordingError if another process
        holds it, OSError if the disk refuses."""
        if self._lock is not None:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        lock_path = self.directory / f".{self.prefix}.lock"
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise RecordingError(f"{self.directory}: recordings {self.prefix}-* are being written by another "
                                 f"process (pid {holder}, lock {lock_path.name}): give each one its own name or "
                                 "recording directory") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock = fd

    def _prune(self) -> None:
        """Delete the oldest recordings of this prefix as `max_total_bytes` and `keep_s` ask."""
        if self.max_total_bytes == float("inf") and self.keep_s == float("inf"):
            return
        files = []
        for f in self.directory.glob(f"{self.prefix}-*.mcap"):
            try:
                st = f.stat()
            except OSError:
                continue
            files.append((f, st.st_size, st.st_mtime))
        for f in files_to_remove(files, self.max_total_bytes, min(self.rotate_bytes, self.max_total_bytes),
                                 self.keep_s, time.time()):
            f.unlink(missing_ok=True)
            self.removed.append(f)
            log.info("removed old recording %s (recording.max_total_mb / keep_days)", f)

    def _open(self) -> None:
        if self.locking:
            self.lock()
        else:
            self.directory.mkdir(parents=True, exist_ok=True)
        self._prune()
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        while True:  # exclusively: an existing file (another run's, this second) is never truncated
            path = self.directory / f"{self.prefix}-{stamp}-{self._n:04d}.mcap"
            self._n += 1
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                break
            except FileExistsError:
                continue
        self.files.append(path)
        self._sink = _Sink(fd)
        self._writer = Writer(self._sink, chunk_size=self.chunk_bytes,  # type: ignore[arg-type]
                              compression=CompressionType.ZSTD)
        self._channels.clear()
        self._schemas.clear()
        self._opened_at = self._last_flush = time.monotonic()
        self._oldest_ns = None
        self._durable = [(0, self.messages)]
        self._guarded(lambda: self._writer.start(profile="", library="coop"))  # type: ignore[union-attr]

    def _guarded(self, step: Any) -> Any:
        """Run one writer step; on OSError close the file cleanly and raise RecordingError. A step that wrote
        to the file left it at a record boundary: everything up to there is on disk."""
        assert self._sink is not None
        before = self._sink.pos
        try:
            out = step()
        except OSError as exc:
            self._abandon()
            raise RecordingError(f"{self.path}: {exc.strerror or exc}", exc.strerror or str(exc)) from None
        if self._sink.pos != before:
            self._durable.append((self._sink.pos, self.messages))
        return out

    def _abandon(self) -> None:
        """After a disk fault: cut the file back to its last record boundary where the disk still takes the
        46 bytes of a proper ending, end it there and close it; the messages not on disk are `lost`. A full
        disk can take a short write of the ending (the block it needs is not free), so an earlier boundary,
        which frees that block, is tried next. When no cut can be ended (a read-only file), the file is left
        at its last boundary, readable with recovery."""
        assert self._sink is not None
        fd = self._sink.fd
        offset, messages = self._end_file(fd)
        self.lost += self.messages - messages
        os.close(fd)
        if offset == 0 and self.path is not None:  # nothing reached the disk: leave no empty file behind
            self.path.unlink(missing_ok=True)
            self.files.pop()
        self._sink = None
        self._writer = None

    def _end_file(self, fd: int) -> tuple[int, int]:
        """(offset, messages) of the boundary the file was cut back to; see `_abandon`."""
        ending = proper_ending()
        kept = self._durable[-1]
        for offset, messages in reversed(self._durable):
            try:
                os.ftruncate(fd, offset)
            except OSError as exc:
                log.warning("%s: could not cut the file (%s): readable with recovery", self.path, exc.strerror)
                return kept
            kept = (offset, messages)
            try:
                if offset == 0 or os.pwrite(fd, ending, offset) == len(ending):
                    return kept
            except OSError as exc:
                if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
                    log.warning("%s: could not end the file (%s): readable with recovery", self.path,
                                exc.strerror)
                    os.ftruncate(fd, offset)
                    return kept
            os.ftruncate(fd, offset)  # no half ending left behind; an earlier cut frees the block it needs
        return kept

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
        wire registry by the key's leaf, or from `schema` for a channel that is no wire message.
        RecordingError if the disk refuses (the file is then closed; the next write opens a new one)."""
        try:
            if self._writer is None:
                self._open()
            elif self._sink is not None and (
                self._sink.tell() >= self.rotate_bytes or time.monotonic() - self._opened_at >= self.rotate_s
            ):
                self.close(unlock=False)
                self._open()
        except OSError as exc:  # the directory, its lock or a new file refused
            raise RecordingError(f"{self.directory}: cannot open a recording ({exc.strerror or exc})",
                                 exc.strerror or str(exc)) from None
        writer = self._writer
        assert writer is not None
        now = time.time_ns() if log_time_ns is None else log_time_ns

        def add() -> None:
            writer.add_message(self._channel(topic, schema), log_time=now, data=data,
                               publish_time=publish_time_ns or now, sequence=self.messages)
            self.messages += 1
            if self.live and (self._oldest_ns is None or now < self._oldest_ns):
                self._oldest_ns = now

        self._guarded(add)
        self.maybe_flush()

    def maybe_flush(self) -> None:
        """Flush if `flush_s` has passed since the last flush or, live, since the oldest unflushed message was
        received."""
        if self._writer is None:
            return
        if time.monotonic() - self._last_flush >= self.flush_s or (
            self._oldest_ns is not None and time.time_ns() - self._oldest_ns >= self.flush_s * 1e9
        ):
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to disk (and fsync): what a crash can no longer lose."""
        if self._writer is None or self._sink is None:
            return
        writer, sink = self._writer, self._sink
        self._guarded(writer.flush)
        if self.fsync:
            self._guarded(lambda: os.fsync(sink.fd))
        self._last_flush = time.monotonic()
        self._oldest_ns = None

    def close(self, unlock: bool = True) -> None:
        """Finish the file properly (summary and index), so readers need no recovery; with `unlock`, let go
        of the directory's lock too. RecordingError if the disk refuses (the file is then ended without its
        summary, as after any fault)."""
        try:
            if self._writer is not None and self._sink is not None:
                writer = self._writer
                self._guarded(writer.finish)
                if self.fsync:
                    self._guarded(lambda: os.fsync(self._sink.fd))  # type: ignore[union-attr]
                os.close(self._sink.fd)
        finally:
            self._writer = None
            self._sink = None
            if unlock and self._lock is not None:
                os.close(self._lock)
                self._lock = None


class RetryingRecorder:
    """A daemon's recording, which a failing disk cannot stop: when the disk refuses a write (full, read-only,
    gone), the file is closed cleanly, the reason is kept in `failed` (a few words; the log names the file), the messages that could not
    be recorded are counted `unrecorded`, and a new file is tried every `retry_s` (after the oldest files are
    removed, if the recorder keeps a total). `counters`: recording_failed (faults), unrecorded (messages)."""

    def __init__(self, recorder: Recorder, retry_s: float = 5.0) -> None:
        self.recorder = recorder
        self.retry_s = retry_s
        self.failed: str | None = None
        self.counters: Counter[str] = Counter()
        self._retry_at = 0.0

    @property
    def messages(self) -> int:
        return self.recorder.messages

    @property
    def path(self) -> Path | None:
        return self.recorder.path

    def _fault(self, exc: RecordingError) -> None:
        lost = self.recorder.lost
        self.recorder.lost = 0
        self.counters["recording_failed"] += 1
        self.counters["unrecorded"] += lost
        if self.failed is None:
            log.error("recording_failed: %s; %d messages lost with the open chunk, the file is closed; trying "
                      "a new file every %.0f s", exc, lost, self.retry_s)
        self.failed = exc.reason
        self._retry_at = time.monotonic() + self.retry_s

    def write(self, topic: str, data: bytes, log_time_ns: int | None = None,
              schema: ChannelSchema | None = None) -> None:
        if self.failed is not None and time.monotonic() < self._retry_at:
            self.counters["unrecorded"] += 1
            return
        try:
            self.recorder.write(topic, data, log_time_ns, schema=schema)
        except RecordingError as exc:
            self.counters["unrecorded"] += 1
            self._fault(exc)
            return
        if self.failed is not None:
            log.warning("recording resumed to %s (%d messages unrecorded in all)", self.recorder.path,
                        self.counters["unrecorded"])
            self.failed = None

    def maybe_flush(self) -> None:
        if self.failed is None:
            try:
                self.recorder.maybe_flush()
            except RecordingError as exc:
                self._fault(exc)

    def close(self) -> None:
        try:
            self.recorder.close()
        except RecordingError as exc:
            self._fault(exc)



class BackgroundRecorder:
    """A RetryingRecorder written by a thread of its own (a daemon's): `write` only queues the message, in
    order; the thread writes the queue, closes and compresses the chunks (zstd, which lets the caller's thread
    run meanwhile) and flushes them when due (checked every `poll_s`; no caller flushes). When
    `max_pending_bytes` wait, `write` waits for the thread: nothing is dropped. `close` writes everything
    queued, then closes. `messages`, `failed` and `counters` are the recorder's (what the thread has done);
    a fault the thread hits outside the disk (a bug) counts the message `unrecorded` and is logged."""

    def __init__(self, inner: RetryingRecorder, max_pending_bytes: float = 64e6, poll_s: float = 0.05) -> None:
        self.inner = inner
        self.recorder = inner.recorder
        self.max_pending_bytes = max_pending_bytes
        self.poll_s = poll_s
        self._cond = threading.Condition()
        self._queue: deque[tuple[str, bytes, int, ChannelSchema | None]] = deque()
        self._pending_bytes = 0
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    @property
    def messages(self) -> int:
        return self.inner.messages

    @property
    def path(self) -> Path | None:
        return self.inner.path

    @property
    def failed(self) -> str | None:
        return self.inner.failed

    @property
    def counters(self) -> Counter[str]:
        return Counter(dict(self.inner.counters))  # a copy: the thread adds to it

    @property
    def pending(self) -> int:
        """Messages queued and not yet written."""
        return len(self._queue)

    def write(self, topic: str, data: bytes, log_time_ns: int | None = None,
              schema: ChannelSchema | None = None) -> None:
        stamp = time.time_ns() if log_time_ns is None else log_time_ns  # when it was given, not written
        with self._cond:
            while self._pending_bytes > self.max_pending_bytes and self._thread.is_alive():
                self._cond.wait(self.poll_s)
            self._queue.append((topic, data, stamp, schema))
            self._pending_bytes += len(data)
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                if not self._queue and not self._closing:
                    self._cond.wait(self.poll_s)
                items = list(self._queue)
                self._queue.clear()
                closing = self._closing
            for topic, data, stamp, schema in items:
                try:
                    self.inner.write(topic, data, stamp, schema=schema)
                except Exception:  # not the disk (that is the inner recorder's): keep recording the rest
                    self.inner.counters["unrecorded"] += 1
                    log.exception("recording %s failed", topic)
            try:
                self.inner.maybe_flush()
            except Exception:
                log.exception("recording flush failed")
            with self._cond:
                self._pending_bytes -= sum(len(item[1]) for item in items)
                self._cond.notify_all()
                if closing and not self._queue:
                    return

    def close(self) -> None:
        """Write what is queued, stop the thread, close the recording."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join()
        self.inner.close()


@dataclass
class Damage:
    """What reading a file with recovery had to leave out: `chunks`, the file offsets of chunks that fail their
    CRC or do not decode; `torn_at`, the offset where the file stops being readable (a crash's torn tail),
    None if it ends properly; `indexed`, whether the file's chunk index (its summary) was used."""

    chunks: list[int] = field(default_factory=list)
    torn_at: int | None = None
    indexed: bool = False

    @property
    def any(self) -> bool:
        return bool(self.chunks) or self.torn_at is not None

    def describe(self) -> str:
        """One line, e.g. 'damaged chunk at offset 81234', 'truncated at offset 5000'; '' when intact."""
        parts = [f"damaged chunk at offset {o}" for o in self.chunks[:5]]
        if len(self.chunks) > 5:
            parts.append(f"{len(self.chunks) - 5} more damaged chunks")
        if self.torn_at is not None:
            parts.append(f"truncated at offset {self.torn_at}")
        return "; ".join(parts)


def check_mcap(path: str | Path) -> None:
    """RecordingError unless `path` is a readable file that starts with the MCAP magic."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP0_MAGIC))
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory, expected an MCAP file") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror})") from None
    if head != MCAP0_MAGIC:
        what = "it is empty" if not head else "it does not start with the MCAP magic"
        raise RecordingError(f"{path}: not an MCAP file ({what})")


def _record_at(f: IO[bytes], offset: int, size: int) -> tuple[int, bytes] | None:
    """(opcode, body) of the record at `offset`, or None if its header or body runs past `size` bytes."""
    f.seek(offset)
    head = f.read(9)
    if len(head) < 9:
        return None
    opcode, length = struct.unpack("<BQ", head)
    if offset + 9 + length > size:
        return None
    return opcode, f.read(length)


def _chunk_records(body: bytes) -> list[Any] | None:
    """The records inside a chunk record's body (its CRC checked), or None if it is damaged."""
    try:
        return breakup_chunk(Chunk.read(ReadDataStream(BytesIO(body))), validate_crc=True)
    except Exception:  # a bit flip anywhere: bad CRC, a broken zstd frame, a length past the end
        return None


def _chunk_index(f: IO[bytes], size: int) -> tuple[list[ChunkIndex], list[Any]] | None:
    """The chunk indexes and the schema/channel records of the file's summary, or None if it has no intact
    footer and summary."""
    footer_at = size - 8 - 29  # Footer record (9 + 20 bytes), then the closing magic
    if footer_at < 8:
        return None
    f.seek(size - 8)
    if f.read(8) != MCAP0_MAGIC:
        return None
    got = _record_at(f, footer_at, size - 8)
    if got is None or got[0] != Opcode.FOOTER:
        return None
    summary_start = struct.unpack_from("<Q", got[1])[0]
    if not 8 <= summary_start < footer_at:
        return None
    indexes: list[ChunkIndex] = []
    defs: list[Any] = []
    try:
        f.seek(summary_start)
        for rec in StreamReader(BytesIO(f.read(size - summary_start)), skip_magic=True).records:
            if isinstance(rec, ChunkIndex):
                indexes.append(rec)
            elif isinstance(rec, (Schema, Channel)):
                defs.append(rec)
    except Exception:  # a damaged summary: fall back to walking the records
        return None
    return sorted(indexes, key=lambda c: c.chunk_start_offset), defs


def _recovered(path: str | Path, damage: Damage) -> Iterator[Any]:
    """Every record of the file that can be read: by the chunk index, each indexed chunk on its own; without
    one (a crash before the summary), record by record, skipping a damaged chunk by its length, up to a torn
    tail. What was left out goes into `damage`."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        index = _chunk_index(f, size)
        if index is not None:
            damage.indexed = True
            indexes, defs = index
            yield from defs
            for ci in indexes:
                got = _record_at(f, ci.chunk_start_offset, size)
                records = _chunk_records(got[1]) if got is not None and got[0] == Opcode.CHUNK else None
                if records is None:
                    damage.chunks.append(ci.chunk_start_offset)
                else:
                    yield from records
            return
        offset = 8
        while True:
            got = _record_at(f, offset, size)
            if got is None:  # the file ends before its DataEnd and Footer
                damage.torn_at = offset
                return
            opcode, body = got
            if opcode == Opcode.CHUNK:
                records = _chunk_records(body)
                if records is None:
                    damage.chunks.append(offset)
                else:
                    yield from records
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                try:
                    stream = ReadDataStream(BytesIO(body))
                    yield Schema.read(stream) if opcode == Opcode.SCHEMA else Channel.read(stream)
                except Exception:
                    damage.torn_at = offset
                    return
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                return
            elif opcode > Opcode.DATA_END or opcode == 0:  # no MCAP record: the bytes from here are junk
                damage.torn_at = offset
                return
            offset += 9 + len(body)


def _strict(path: str | Path) -> Iterator[Any]:
    with open(path, "rb") as f:
        yield from StreamReader(f, validate_crcs=True).records


def read_records(path: str | Path, recover: bool = False, damage: Damage | None = None) -> Iterator[Record]:
    """Messages of an MCAP file in file order. With `recover`, every intact chunk is read and damaged ones
    and a torn tail are skipped instead of raising (noted in `damage` if given); without, any damage raises.
    RecordingError if the file is no MCAP file."""
    check_mcap(path)
    schemas: dict[int, str] = {}
    channels: dict[int, Channel] = {}
    records = _recovered(path, damage if damage is not None else Damage()) if recover else _strict(path)
    for rec in records:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is not None:  # a channel defined only in a damaged chunk: its messages cannot be placed
                yield Record(ch.topic, rec.log_time, rec.publish_time, rec.data, schemas.get(ch.schema_id, ""))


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
