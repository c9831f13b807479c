"""The Quick start's `coop demo`, as a user runs it in a terminal: the installed `coop` command on a
pseudo-terminal, at --speed 3 for --duration 12 s (README: two simulated cameras and the ego as three
processes on loopback, a live view of each camera's tracks, the pedestrians the ego cannot see and the
forecasts; it stops after --duration and prints where the MCAP recording is)."""

from __future__ import annotations

import os
import re
import subprocess
import threading
from pathlib import Path

import pytest

from shared.programs import program_argv
from shared.recording import read_records
from shared.wire import ForecastBatch, PoseEstimate, TrackBatch, decode
from tests.daemons import ROOT

pytestmark = pytest.mark.slow
DURATION_S = 12.0
CLEAR = "\x1b[H\x1b[2J"  # the view redraws the screen


def test_coop_demo_on_a_terminal(tmp_path: Path) -> None:
    master, slave = os.openpty()
    with (tmp_path / "stderr.log").open("wb") as err:
        proc = subprocess.Popen([*program_argv("coop"), "demo", "--duration", str(DURATION_S), "--speed", "3",
                                 "--record-dir", str(tmp_path / "rec")], cwd=ROOT, stdin=subprocess.DEVNULL,
                                stdout=slave, stderr=err)
    os.close(slave)
    chunks: list[bytes] = []

    def read() -> None:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: every writer of the terminal has gone
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        code = proc.wait(timeout=DURATION_S + 90)
    finally:
        if proc.poll() is None:
            proc.kill()
        reader.join(10)
        os.close(master)
    text = b"".join(chunks).decode(errors="replace").replace("\r\n", "\n")
    log = (tmp_path / "stderr.log").read_text(errors="replace")
    assert code == 0, (text[-2000:], log[-3000:])
    assert "a daemon exited early" not in log

    frames = [f for f in text.split(CLEAR) if f.startswith("coop demo   site demo")]
    elapsed = [float(re.match(r"coop demo   site demo +([\d.]+) s", f).group(1)) for f in frames]  # type: ignore[union-attr]
    assert len(frames) > 40 and elapsed == sorted(elapsed)  # redrawn every tick of simulated time
    # and it stopped after --duration (the view prints one decimal: 11.96 s shows as 12.0)
    assert DURATION_S - 1.0 < elapsed[-1] <= DURATION_S
    # what the view showed is what went over the bus: the recording holds the same batches
    rec = Path(re.search(r"^recording: (.+\.mcap)$", text, re.M).group(1))  # type: ignore[union-attr]
    assert rec.parent == tmp_path / "rec"
    assert f"  inspect it:  coop inspect {rec}" in text and f"  replay it:   coop-ego --replay {rec} --out" in text
    assert re.search(r"^CPU use over \d+ s: ego [\d.]+ %, cam1 [\d.]+ %, cam2 [\d.]+ %$", text, re.M), text[-500:]
    tracks: dict[tuple[str, int], TrackBatch] = {}
    forecasts: dict[int, ForecastBatch] = {}
    poses = []
    for r in read_records(rec):  # strict: the ego closed its file on the demo's SIGTERM
        if r.topic.endswith("/tracks"):
            b = decode(r.data, TrackBatch)
            tracks[(b.header.sender, b.header.tick)] = b
        elif r.topic.endswith("/forecasts"):
            f = decode(r.data, ForecastBatch)
            forecasts[f.header.tick] = f
        elif r.topic.endswith("/poses"):
            poses.append(decode(r.data, PoseEstimate))
    camera_lines = re.findall(r"^  (cam\d)(?: \(ego\))? +tick (\d+): (\d+) tracks, (\d+) visible$", text, re.M)
    assert {c for c, *_ in camera_lines} == {"cam1", "cam2"} and "  cam2 (ego) tick" in text
    for cam, tick, n, visible in camera_lines:
        b = tracks[(cam, int(tick))]
        assert (len(b.tracks), sum(t.visible for t in b.tracks)) == (int(n), int(visible)), (cam, tick)
    shown = re.findall(r"^  forecasts at tick (\d+) \((\S+)\): (\d+) pedestrians, (\d+) not seen by the ego camera$",
                       text, re.M)
    assert shown
    for tick, model, n, hidden in shown:
        f = forecasts[int(tick)]
        assert (f.model, len(f.forecasts), sum(not x.ego_sees for x in f.forecasts)) == (model, int(n), int(hidden))
    # the point of the demo: pedestrians the ego camera cannot see, forecast from the other camera
    assert max(int(h) for *_, h in shown) >= 1 and re.search(r"^ +\d+  cam1 +HIDDEN ", text, re.M)
    assert any(p.camera == "cam1" and p.source == "estimated" for p in poses)  # cam1's pose was recovered
