import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from shared.recording import BackgroundRecorder, Recorder, RetryingRecorder, channel_schemas, read_records
from shared.wire import Header, Track, TrackBatch, decode, encode


def batch(i: int) -> bytes:
    return encode(TrackBatch(Header("cam1", i, 100 + i, 1.0), [Track(1, np.array([i, 0.0, 5.0]), np.zeros(3), None, True)]))


def test_write_read_with_schemas(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, "t")
    for i in range(50):
        rec.write("coop/s/cam1/tracks", batch(i))
    rec.write("coop/s/ego/e/other", b"{}")
    rec.close()
    records = list(read_records(rec.path))  # type: ignore[arg-type]
    assert len(records) == 51
    assert [decode(r.data, TrackBatch).header.seq for r in records[:50]] == list(range(50))
    schemas = channel_schemas(rec.path)  # type: ignore[arg-type]
    assert schemas["coop/s/cam1/tracks"] == ("coop.TrackBatch", "jsonschema", "json")
    # the standard reader sees a well-formed file with a summary
    with open(rec.path, "rb") as f:  # type: ignore[arg-type]
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == 51


def test_rotation_by_size(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, "t", rotate_bytes=4000, chunk_bytes=1024, flush_s=0.0)
    for i in range(200):
        rec.write("coop/s/cam1/tracks", batch(i))
    rec.close()
    assert len(rec.files) > 2
    seqs = [decode(r.data, TrackBatch).header.seq for p in rec.files for r in read_records(p)]
    assert seqs == list(range(200))  # nothing lost or duplicated across files


WRITER = """
import sys, time
sys.path.insert(0, {root!r})
from tests.test_recording import batch
from shared.recording import Recorder
rec = Recorder({d!r}, "k", chunk_bytes=1 << 20, flush_s=0.2)
i = 0
while True:
    rec.write("coop/s/cam1/tracks", batch(i))
    i += 1
    if i % 50 == 0:
        print(i, flush=True)
    time.sleep(0.002)
"""


def test_sigkill_leaves_a_recoverable_file(tmp_path: Path) -> None:
    root = str(Path(__file__).resolve().parents[1])
    p = subprocess.Popen([sys.executable, "-c", WRITER.format(root=root, d=str(tmp_path))], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    written = 0
    deadline = time.time() + 30
    while written < 500 and time.time() < deadline:
        written = int(p.stdout.readline())
    time.sleep(0.5)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    (path,) = tmp_path.glob("*.mcap")
    recovered = [decode(r.data, TrackBatch).header.seq for r in read_records(path, recover=True)]
    # flushed every 0.2 s at about 400 messages/s: at most the last 0.2 s (plus a margin) may be lost
    assert len(recovered) >= written
    assert recovered == list(range(len(recovered)))  # an intact prefix, in order


def test_inspect_piped_into_a_reader_that_leaves_ends_quietly() -> None:
    """`coop inspect FILE | head`: no BrokenPipe traceback when the reader closes the pipe early."""
    import subprocess
    import sys

    from shared.paths import PROJECT_ROOT

    fixture = PROJECT_ROOT / "tests" / "fixtures" / "pre-wire.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "shared.cli", "inspect", str(fixture)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=PROJECT_ROOT)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader leaves before reading, as `head -0` does: every write meets a closed pipe
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) in (0, 141)
    assert "Traceback" not in err and "BrokenPipe" not in err, err


def test_a_live_recorder_flushes_once_its_oldest_message_was_received_flush_s_ago(tmp_path: Path) -> None:
    # a message received 1.2 s ago and only now written (it waited while the ego processed a tick) is on disk
    # at once in a live recording with flush_s 1 s; a recorder that is not live (replay: log times from the
    # past) keeps it in the open chunk until flush_s after its last flush, as before
    received = time.time_ns() - 1_200_000_000
    for live in (True, False):
        rec = Recorder(tmp_path / str(live), "t", flush_s=1.0, fsync=False, live=live)
        rec.write("coop/s/cam1/tracks", batch(0), log_time_ns=time.time_ns())  # opens the file: a flush is 1 s away
        rec.write("coop/s/cam1/tracks", batch(1), log_time_ns=received)
        on_disk = [decode(r.data, TrackBatch).header.seq for r in read_records(rec.path, recover=True)]  # type: ignore[arg-type]
        assert on_disk == ([0, 1] if live else []), (live, on_disk)
        rec.write("coop/s/cam1/tracks", batch(2), log_time_ns=time.time_ns())  # just written: not due yet
        on_disk = [decode(r.data, TrackBatch).header.seq for r in read_records(rec.path, recover=True)]  # type: ignore[arg-type]
        assert on_disk == ([0, 1] if live else []), (live, on_disk)
        rec.close()


def test_a_background_recorder_writes_everything_in_order_and_waits_rather_than_drops(tmp_path: Path) -> None:
    # the ego's recorder is written by a thread of its own (shared.recording.BackgroundRecorder): the caller
    # only queues; with at most ~3 messages' bytes allowed to wait, the caller waits for the thread instead of
    # dropping anything, and the file holds every message, in order, with the log time it was given
    rec = BackgroundRecorder(RetryingRecorder(Recorder(tmp_path, "t", fsync=False)), max_pending_bytes=3 * len(batch(0)))
    sent = []
    for i in range(400):
        topic = "coop/s/cam1/tracks" if i % 3 else "coop/s/ego/e/other"
        data = batch(i) if i % 3 else b'{"i":%d}' % i
        rec.write(topic, data, 1_000_000 + i)
        sent.append((topic, 1_000_000 + i, data))
    rec.close()
    assert rec.messages == 400 and rec.pending == 0 and not rec.counters
    assert [(r.topic, r.log_time_ns, r.data) for r in read_records(rec.path)] == sent  # type: ignore[arg-type]


def test_a_background_recorder_flushes_by_itself(tmp_path: Path) -> None:
    # nobody calls maybe_flush: the thread flushes a live recording once its oldest message is flush_s old
    rec = BackgroundRecorder(RetryingRecorder(Recorder(tmp_path, "t", flush_s=0.3, fsync=False, live=True)))
    rec.write("coop/s/cam1/tracks", batch(7), time.time_ns())
    deadline = time.monotonic() + 10.0
    on_disk: list[int] = []
    while time.monotonic() < deadline and not on_disk:
        time.sleep(0.1)
        if rec.path is not None:
            on_disk = [decode(r.data, TrackBatch).header.seq for r in read_records(rec.path, recover=True)]
    assert on_disk == [7]
    rec.close()
    assert [decode(r.data, TrackBatch).header.seq for r in read_records(rec.path)] == [7]  # type: ignore[arg-type]
