"""A failing disk under the real ego: a full recording disk (a 1 MB tmpfs), a read-only recording and state
directory (read-only bind mounts), and, where mounting is not permitted, a file size limit (RLIMIT_FSIZE) and a
state directory that cannot be created. The ego keeps forecasting, closes the file cleanly, says
`recording_failed` / `state_not_saved` in its health and log, and retries until the disk takes the data again.
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from shared import keys
from shared.bus import free_loopback_port, open_session
from shared.config import BusConfig
from shared.recording import read_records
from shared.wire import ForecastBatch, Health, decode
from tests.daemons import Site, health_when, spawn_notified, wait_until

pytestmark = pytest.mark.slow
SPEED = 2.0
EGO_YAML = "recording: {retry_s: 1.0, flush_s: 0.2}\n"


def mount(*args: str) -> None:
    """`mount ARGS`, or skip the test where mounting is not permitted (CI may run unprivileged)."""
    r = subprocess.run(["mount", *args], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"mount {' '.join(args)} not permitted here ({r.stderr.strip()}): needs root with CAP_SYS_ADMIN")


@pytest.fixture
def mounts() -> Iterator[list[Path]]:
    """Mount points to unmount after the test (lazily: the ego may still hold a file)."""
    points: list[Path] = []
    yield points
    for p in reversed(points):
        subprocess.run(["umount", "-l", str(p)], capture_output=True)


class Forecasts:
    """Counts the forecasts the ego publishes, with the time each batch was heard."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.heard: list[tuple[float, int]] = []
        session.declare_subscriber(keys.forecasts("demo", "ego1"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        fb = decode(sample.payload.to_bytes(), ForecastBatch)
        with self.lock:
            self.heard.append((time.monotonic(), len(fb.forecasts)))

    def since(self, t0: float) -> tuple[int, int]:
        """(batches, forecasts) heard since monotonic time `t0`."""
        with self.lock:
            got = [n for t, n in self.heard if t >= t0]
        return len(got), sum(got)


def failing(part: str) -> object:
    return lambda h: part in h.status


def cleared(part: str) -> object:
    return lambda h: part not in h.status and h.counters.get(part, 0) >= 1


def start(site: Site, tmp_path: Path, *extra: str) -> tuple[zenoh.Session, Forecasts]:
    cfg = tmp_path / "ego.yaml"
    cfg.write_text(EGO_YAML)
    site.start_ego("--config", str(cfg), "--forecaster", "constant_velocity", *extra)
    session = open_session(BusConfig(connect=[site.endpoint]))
    fc = Forecasts(session)
    first_tick(fc)
    return session, fc


def first_tick(fc: Forecasts) -> None:
    """Waits for the ego's first forecast batch: only then has it built a Health to serve."""
    wait_until(lambda: fc.since(0.0)[0] > 0, 30.0, "the ego's first tick")


def keeps_forecasting(fc: Forecasts, t0: float, what: str) -> float:
    """Waits for 10 forecast batches, with pedestrians in them, after `t0`; returns the batches per second of
    wall time since `t0` (the clock's rate is SPEED / 0.4 s)."""
    wait_until(lambda: fc.since(t0)[0] >= 10 and fc.since(t0)[1] > 0, 30.0, what)
    return fc.since(t0)[0] / (time.monotonic() - t0)


def health(session: zenoh.Session, pred: object, timeout: float, site: Site) -> Health:
    h = health_when(session, pred, timeout)  # type: ignore[arg-type]
    assert h is not None and pred(h), f"{h}\n{site.log('ego')[-3000:]}"  # type: ignore[operator]
    return h


def strictly_readable(files: list[Path]) -> list[int]:
    """Messages of each file, read without recovery: each one was closed cleanly."""
    return [len(list(read_records(p))) for p in files]


def test_full_recording_disk_keeps_the_ego_forecasting_and_recording_resumes(tmp_path: Path, mounts: list[Path]) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    mount("-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk))
    mounts.append(disk)
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    filler = disk / "filler"
    filler.write_bytes(b"\0" * (free - 48 * 1024))  # 48 KB left: a few seconds of recording
    site = Site(free_loopback_port(), tmp_path, speed=SPEED)
    try:
        session, fc = start(site, tmp_path, "--record-dir", str(disk / "rec"))
        site.start_agent("cam2")
        h = health(session, failing("recording_failed"), 120.0, site)
        t_fault = time.monotonic()
        assert "No space left on device" in h.status, h.status
        n_during = keeps_forecasting(fc, t_fault, "forecasts while the disk is full")
        filler.unlink()
        h = health(session, cleared("recording_failed"), 30.0, site)
        resumed_after = time.monotonic() - t_fault
        wait_until(lambda: len(files := sorted((disk / "rec").glob("demo-ego1-*.mcap"))) >= 2
                   and files[-1].stat().st_size > 8000, 20.0, "a few flushes into a new file")
        unrecorded = h.counters.get("unrecorded", 0)
        session.close()
    finally:
        codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")[-3000:]
    files = sorted((disk / "rec").glob("demo-ego1-*.mcap"))
    counts = strictly_readable(files)
    assert counts[0] > 0 and counts[-1] > 0, counts
    log = site.log("ego")
    assert "recording_failed:" in log and "recording resumed to" in log and "Traceback" not in log, log[-3000:]
    print(f"\nfull disk: {n_during:.1f} forecast batches per second after the fault (the clock's "
          f"{SPEED / 0.4:.1f}); recording resumed "
          f"{resumed_after:.1f} s after it (retry_s 1); {unrecorded} messages unrecorded; files (messages, read "
          f"strictly): {counts}")


def test_read_only_recording_and_state_directories(tmp_path: Path, mounts: list[Path]) -> None:
    rec, state = tmp_path / "rec", tmp_path / "state"
    for d in (rec, state):
        d.mkdir()
        mount("--bind", str(d), str(d))
        mounts.append(d)
        mount("-o", "remount,ro,bind", str(d))
    site = Site(free_loopback_port(), tmp_path, speed=SPEED)
    try:
        session, fc = start(site, tmp_path, "--record-dir", str(rec), "--state-dir", str(state))
        for cam in ("cam1", "cam2"):
            site.start_agent(cam, wait=False)
        h = health(session, lambda h: "recording_failed" in h.status and "state_not_saved" in h.status, 120.0, site)
        t_fault = time.monotonic()
        assert "Read-only file system" in h.status, h.status
        assert h.counters.get("pose_accepted_cam1", 0) >= 1, h.counters  # accepted, kept in memory
        n_during = keeps_forecasting(fc, t_fault, "forecasts while both directories are read-only")
        for d in (rec, state):
            subprocess.run(["umount", str(d)], check=True)
            mounts.remove(d)
        health(session, lambda h: "recording_failed" not in h.status and "state_not_saved" not in h.status, 30.0,
               site)
        assert (state / "pose_registry-ego1.json").exists()
        wait_until(lambda: sum(f.stat().st_size for f in rec.glob("demo-ego1-*.mcap")) > 8000, 20.0,
                   "a few flushes into a recording")
        session.close()
    finally:
        codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")[-3000:]
    counts = strictly_readable(sorted(rec.glob("demo-ego1-*.mcap")))
    assert counts and counts[0] > 0
    log = site.log("ego")
    assert "state_not_saved:" in log and "state saved again" in log and "recording_failed:" in log, log[-3000:]
    print(f"\nread-only directories: {n_during:.1f} forecast batches per second after the fault; then recorded "
          f"{counts} messages and saved the state")


RLIMIT_EGO = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, ({n}, {n})); "
              "from ego.daemon import main; sys.exit(main(sys.argv[1:]))")


def test_file_size_limit_and_an_impossible_state_dir_anywhere(tmp_path: Path) -> None:
    """Where nothing can be mounted: the kernel's file size limit refuses the recording's writes (EFBIG) and a
    state directory below a regular file cannot be created (ENOTDIR); the same code paths as a full or
    read-only disk."""
    (tmp_path / "a-file").write_text("not a directory\n")
    cfg = tmp_path / "ego.yaml"
    cfg.write_text(EGO_YAML)
    site = Site(free_loopback_port(), tmp_path, speed=SPEED)
    log = tmp_path / "ego.log"
    args = ["-c", RLIMIT_EGO.format(n=96 * 1024), "--config", str(cfg), "--forecaster", "constant_velocity",
            "--listen", site.endpoint, "--record-dir", str(tmp_path / "rec"), "--state-dir",
            str(tmp_path / "a-file" / "state"), "--clock-speed", str(SPEED), "--clock-epoch", repr(site.epoch)]
    p, sock = spawn_notified(args, log)
    site.procs["ego"], site.logs["ego"], site.notify["ego"] = p, log, sock
    try:
        site.wait_ready("ego")
        session = open_session(BusConfig(connect=[site.endpoint]))
        fc = Forecasts(session)
        first_tick(fc)
        for cam in ("cam1", "cam2"):
            site.start_agent(cam, wait=False)
        h = health(session, lambda h: "recording_failed" in h.status and "state_not_saved" in h.status, 120.0, site)
        t_fault = time.monotonic()
        assert "File too large" in h.status and "Not a directory" in h.status, h.status
        n_during = keeps_forecasting(fc, t_fault, "forecasts while the disk refuses")
        session.close()
    finally:
        codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")[-3000:]
    text = site.log("ego")
    assert "Traceback" not in text and "recording_failed:" in text and "state_not_saved:" in text, text[-3000:]
    files = sorted((tmp_path / "rec").glob("demo-ego1-*.mcap"))
    if "could not end the file" not in text:  # the fault left room for the 46 bytes of a proper ending
        assert strictly_readable(files)[0] > 0
    assert len(list(read_records(files[0], recover=True))) > 0
    print(f"\nfile size limit 96 KB: {n_during:.1f} forecast batches per second after the fault; {len(files)} files")
