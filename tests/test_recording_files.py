"""Recordings that must not be lost or misread: files created exclusively under a lock, old files removed to
keep a total, recovery past a damaged chunk by the file's chunk index, files that are no MCAP refused by
`coop inspect`, `coop-ego --replay` and `coop replay`, and a replay that must not overwrite its input."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from shared.bus import free_loopback_port
from shared.recording import Damage, Recorder, RecordingError, files_to_remove, read_records
from shared.wire import Header, Track, TrackBatch, decode, encode
from tests.daemons import ROOT

FIXTURE = ROOT / "tests" / "fixtures" / "pre-wire.mcap"


def batch(i: int) -> bytes:
    return encode(TrackBatch(Header("cam1", i, 100 + i, 1.0), [Track(1, np.array([i, 0.0, 5.0]), np.zeros(3), None, True)]))


def run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


# --- 18: two writers of one prefix in one directory ---
def test_a_second_recorder_of_the_same_prefix_is_refused_and_no_file_is_truncated(tmp_path: Path) -> None:
    first = Recorder(tmp_path, "demo-ego1", lock=True)
    first.lock()
    second = Recorder(tmp_path, "demo-ego1", lock=True)
    with pytest.raises(RecordingError, match=r"being written by another process \(pid \d+"):
        second.lock()
    other = Recorder(tmp_path, "demo-ego2", lock=True)  # another ego's prefix in the same directory is fine
    other.lock()
    other.close()
    # a file already holding the name the recorder picks (another run, the same second) is not truncated
    for i in range(3):
        first.write("coop/s/cam1/tracks", batch(i))
    first.close()
    again = Recorder(tmp_path, "demo-ego1")
    again._n = 0  # the name `first` chose, if the clock is still in the same second
    again.write("coop/s/cam1/tracks", batch(9))
    again.close()
    assert first.path is not None and again.path is not None and again.path != first.path
    assert [decode(r.data, TrackBatch).header.seq for r in read_records(first.path)] == [0, 1, 2]


def test_two_egos_of_one_name_and_directory_started_together_do_not_share_a_file(tmp_path: Path) -> None:
    port = free_loopback_port()
    args = ["-m", "ego.daemon", "--forecaster", "constant_velocity", "--record-dir", str(tmp_path / "rec"),
            "--state-dir", str(tmp_path / "state"), "--duration", "4", "--connect", f"tcp/127.0.0.1:{port}"]
    procs = [subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], outs
    refused = outs[[p.returncode for p in procs].index(2)]
    assert "being written by another process" in refused and "Traceback" not in refused, refused
    (path,) = sorted((tmp_path / "rec").glob("demo-ego1-*.mcap"))
    records = list(read_records(path))  # strictly: one writer, a finished file
    assert len(records) >= 5, len(records)


# --- 13 (retention): recording.max_total_mb / keep_days ---
def test_files_to_remove_keeps_the_total_and_the_age() -> None:
    files = [(Path(f"f{i}"), 100, 1000.0 + i) for i in range(5)]  # f0 oldest
    assert files_to_remove(files, 1e9, 100, float("inf"), 2000.0) == []
    assert files_to_remove(files, 400, 100, float("inf"), 2000.0) == [Path("f0"), Path("f1")]
    assert files_to_remove(files, 1e9, 100, 998.5, 2000.0) == [Path("f0"), Path("f1")]  # older than 998.5 s


def test_a_recorder_with_a_total_removes_its_oldest_files(tmp_path: Path) -> None:
    (tmp_path / "other-ego.mcap").write_bytes(b"x" * 50_000)  # not this recorder's: never removed
    rec = Recorder(tmp_path, "t", rotate_bytes=4000, chunk_bytes=1024, flush_s=0.0, max_total_bytes=20_000)
    for i in range(600):
        rec.write("coop/s/cam1/tracks", batch(i))
    rec.close()
    kept = sorted(tmp_path.glob("t-*.mcap"))
    assert rec.removed and len(kept) + len(rec.removed) == len(rec.files)
    assert sum(p.stat().st_size for p in kept) <= 20_000
    assert (tmp_path / "other-ego.mcap").exists()
    seqs = [decode(r.data, TrackBatch).header.seq for p in kept for r in read_records(p)]
    assert seqs == list(range(600 - len(seqs), 600))  # the newest messages, none lost in between


def test_max_total_below_one_file_is_a_config_error(tmp_path: Path) -> None:
    from ego.config import load_ego_config
    from shared.errors import ConfigError

    cfg = tmp_path / "ego.yaml"
    cfg.write_text("recording: {rotate_mb: 10, max_total_mb: 5}\n")
    with pytest.raises(ConfigError, match=r"max_total_mb \(5.0\) must be at least recording.rotate_mb"):
        load_ego_config(cfg)
    cfg.write_text("recording: {rotate_mb: 10, max_total_mb: 100, keep_days: 7}\n")
    r = load_ego_config(cfg).recording
    assert (r.max_total_mb, r.keep_days) == (100.0, 7.0)


# --- 17: recovery past a damaged chunk ---
def _chunk_offsets(path: Path) -> list[tuple[int, int]]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


@pytest.mark.parametrize("with_summary", [True, False])
def test_recovery_reads_every_intact_chunk_around_a_flipped_bit(tmp_path: Path, with_summary: bool) -> None:
    rec = Recorder(tmp_path, "d", chunk_bytes=2048, fsync=False)
    for i in range(400):
        rec.write("coop/s/cam1/tracks", batch(i))
    rec.close()
    assert rec.path is not None
    data = bytearray(rec.path.read_bytes())
    chunks = _chunk_offsets(rec.path)
    assert len(chunks) >= 10
    start, length = chunks[len(chunks) // 2]
    data[start + length // 2] ^= 0x10  # one bit in the middle chunk's compressed data
    if not with_summary:  # and a crash before the summary: cut after the last chunk
        last_start, last_length = chunks[-1]
        data = data[:last_start + last_length]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(Exception):  # noqa: B017 - a strict reader refuses it
        list(read_records(bad))
    damage = Damage()
    seqs = [decode(r.data, TrackBatch).header.seq for r in read_records(bad, recover=True, damage=damage)]
    lost = 400 - len(seqs)
    assert damage.chunks == [start] and damage.indexed == with_summary
    assert (damage.torn_at is None) == with_summary
    assert 0 < lost < 400 // len(chunks) * 2, lost  # one chunk's messages, no more
    assert seqs == sorted(seqs) and seqs[-1] == 399
    print(f"\none flipped bit in chunk {len(chunks) // 2 + 1} of {len(chunks)} "
          f"({'with' if with_summary else 'without'} summary): {len(seqs)} of 400 messages recovered")
    r = run("-m", "shared.cli", "inspect", str(bad))
    assert r.returncode == 0, r.stderr
    assert f"damaged chunk at offset {start}" in r.stdout.splitlines()[0] and f"{len(seqs)} messages" in r.stdout
    assert ("truncated" in r.stdout) != with_summary, r.stdout


def test_recovery_of_the_recorded_fixture_with_a_flipped_bit(tmp_path: Path) -> None:
    """The issue's case, on a real demo recording: a bit flipped in the middle of the file."""
    full = list(read_records(FIXTURE))
    data = bytearray(FIXTURE.read_bytes())
    chunks = _chunk_offsets(FIXTURE)
    start, length = chunks[len(chunks) // 2]
    data[start + length // 2] ^= 0x01
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    got = list(read_records(bad, recover=True))
    with open(FIXTURE, "rb") as f:
        from mcap.records import Chunk, Message
        from mcap.stream_reader import StreamReader, breakup_chunk

        per_chunk = [sum(isinstance(m, Message) for m in breakup_chunk(c)) for c in
                     StreamReader(f, emit_chunks=True).records if isinstance(c, Chunk)]
    assert len(got) == len(full) - per_chunk[len(chunks) // 2]
    damage = Damage()
    assert len(list(read_records(bad, recover=True, damage=damage))) == len(got)
    assert damage.chunks == [start] and damage.torn_at is None and damage.indexed
    print(f"\npre-wire.mcap with one flipped bit: {len(got)} of {len(full)} messages recovered "
          f"({len(chunks)} chunks, 1 damaged)")


# --- 19: files that are no MCAP; replay with nobody listening ---
@pytest.mark.parametrize("content", [b"", os.urandom(4096), b"timestamp,x,y\n1,2,3\n"], ids=["empty", "random", "text"])
def test_inspect_and_replay_refuse_a_file_that_is_no_mcap(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "notes.mcap"
    path.write_bytes(content)
    r = run("-m", "shared.cli", "inspect", str(path))
    assert r.returncode == 2 and f"{path}: not an MCAP file" in r.stderr and "Traceback" not in r.stderr, r
    out = tmp_path / "out.mcap"
    r = run("-m", "ego.daemon", "--replay", str(path), "--out", str(out))
    assert r.returncode == 2 and "not an MCAP file" in r.stderr and "replayed" not in r.stdout, r
    r = run("-m", "shared.cli", "replay", str(path))
    assert r.returncode == 2 and "not an MCAP file" in r.stderr, r
    assert not out.exists()


def test_ego_replay_of_a_recording_without_tracks_says_so(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, "empty", fsync=False)
    rec.write("coop/demo/ego/ego1/health", b"{}")
    rec.close()
    assert rec.path is not None
    r = run("-m", "ego.daemon", "--replay", str(rec.path), "--out", str(tmp_path / "out.mcap"))
    assert r.returncode == 2 and "no valid track batches" in r.stderr, r
    assert not (tmp_path / "out.mcap").exists()


def test_coop_replay_with_nobody_listening_says_nothing_was_matched() -> None:
    port = free_loopback_port()
    from shared.bus import open_session
    from shared.config import BusConfig

    endpoint = f"tcp/127.0.0.1:{port}"
    with open_session(BusConfig(listen=[endpoint])):  # a bus to talk to, with no subscriber on it
        r = run("-m", "shared.cli", "replay", str(FIXTURE), "--raw", "--speed", "100", "--connect", endpoint)
    assert r.returncode == 1, r
    assert "nobody subscribes to coop/demo/cam1/tracks" in r.stderr and "nothing replayed" in r.stderr, r
    assert "replayed" not in r.stdout


# --- 16: a replay must not destroy its input or another file ---
def test_replay_refuses_to_overwrite_its_input_or_an_existing_file(tmp_path: Path) -> None:
    src = tmp_path / "same.mcap"
    src.write_bytes(FIXTURE.read_bytes())
    before = src.read_bytes()
    link = tmp_path / "link.mcap"
    os.link(src, link)
    for out, force in ((src, False), (src, True), (link, True)):
        r = run("-m", "ego.daemon", "--replay", str(src), "--out", str(out), *(["--force"] if force else []))
        assert r.returncode == 2 and "is the input recording" in r.stderr, r
    assert src.read_bytes() == before
    other = tmp_path / "other.mcap"
    other.write_bytes(b"keep me")
    r = run("-m", "ego.daemon", "--replay", str(src), "--out", str(other))
    assert r.returncode == 2 and "exists; give --force" in r.stderr, r
    assert other.read_bytes() == b"keep me"
    r = run("-m", "ego.daemon", "--replay", str(src), "--out", str(other), "--force", timeout=300)
    assert r.returncode == 0, r.stderr
    assert len(list(read_records(other))) > 0 and src.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.mcap", "other.mcap", "same.mcap"]


LIMITED_WRITER = """
import resource, sys
from shared.recording import Recorder, RecordingError
limit = int(sys.argv[2])
if limit:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))  # Python ignores SIGXFSZ: writes fail with EFBIG
rec = Recorder(sys.argv[1], prefix="t", chunk_bytes=1 << 20, flush_s=1e9, fsync=False)
try:
    for i in range(40):
        rec.write("coop/demo/cam1/notes", bytes([i % 251]) * (300 + 37 * i), log_time_ns=i)
        rec.flush()  # one chunk per message: a record boundary after each
    rec.close()
    print("closed", rec.messages, rec.lost)
except RecordingError as exc:
    print("failed", rec.messages, rec.lost, exc.reason)
"""


def test_a_disk_that_refuses_part_of_the_ending_leaves_a_strictly_readable_file(tmp_path: Path) -> None:
    """The file size limit falls 20 bytes past a chunk: the next chunk's write fails and so would half of the
    46-byte ending at that chunk, as on a full disk whose last block is taken. The file is then ended one
    chunk earlier, and the messages it loses are counted."""
    def write_limited(out: Path, limit: int) -> list[str]:
        done = subprocess.run([sys.executable, "-c", LIMITED_WRITER, str(out), str(limit)], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        return done.stdout.split()
    free = tmp_path / "free"
    assert write_limited(free, 0)[:2] == ["closed", "40"]
    (whole,) = free.glob("t-*.mcap")
    with whole.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    starts = [i.chunk_start_offset for i in summary.chunk_indexes]  # each after its predecessor's index
    assert len(starts) == 40
    k = 20
    limited = tmp_path / "limited"
    status, messages, lost, *reason = write_limited(limited, starts[k] + 20)
    assert status == "failed" and "too large" in " ".join(reason), (status, reason)
    (cut,) = limited.glob("t-*.mcap")
    got = list(read_records(cut))  # strict: a proper ending, no recovery
    assert [r.log_time_ns for r in got] == list(range(k - 1))
    assert (int(messages), int(lost)) == (k + 1, 2)
