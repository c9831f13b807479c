"""The programs say what is happening (issue 15 item 23): coop-ego's start-up line names where it listens and
where it records; an agent says when it is linked to a node, when a subscriber matches its tracks and when
nobody has for 10 s; `coop replay` shows its progress; `coop demo` without a terminal explains what it waits
for and keeps its pose state in a folder of its own run. Real processes on loopback."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from shared import keys
from shared.bus import free_loopback_port, open_session
from shared.config import BusConfig
from shared.programs import program_argv
from tests.daemons import ROOT, wait_until

pytestmark = pytest.mark.slow
RECORDING = ROOT / "tests" / "fixtures" / "pre-wire.mcap"


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_ego_start_up_line_names_its_endpoints_and_recording(tmp_path: Path) -> None:
    port = free_loopback_port()
    log = tmp_path / "ego.log"
    proc = _spawn(["-m", "ego.daemon", "--forecaster", "constant_velocity", "--listen", f"tcp/127.0.0.1:{port}",
                   "--record-dir", str(tmp_path / "rec"), "--state-dir", str(tmp_path / "state"),
                   "--duration", "60"], log)
    try:
        line = wait_until(lambda: next((x for x in log.read_text().splitlines() if " up on camera " in x), None),
                          60, "the ego's start-up line")
    finally:
        _stop(proc)
    assert line is not None
    assert f"listens on tcp/127.0.0.1:{port}, connects to nothing" in line, line
    assert f"recording {tmp_path / 'rec'}/demo-ego1-<UTC time>-<n>.mcap" in line, line


def test_agent_says_when_nobody_subscribes_and_when_a_node_does(tmp_path: Path) -> None:
    port = free_loopback_port()
    log = tmp_path / "agent.log"
    proc = _spawn(["-m", "agent.daemon", "--camera", "cam1", "--connect", f"tcp/127.0.0.1:{port}",
                   "--duration", "120"], log)
    tracks = keys.tracks("demo", "cam1")
    try:
        wait_until(lambda: f"nobody has subscribed to {tracks} for 10 s" in log.read_text(), 60,
                   "the agent's 'nobody has subscribed' line")
        text = log.read_text()
        assert "connected to" not in text and "a subscriber listens" not in text, text
        with open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as session:
            sub = session.declare_subscriber(tracks, lambda _: None)
            wait_until(lambda: f"a subscriber listens to {tracks}" in log.read_text(), 60,
                       "the agent's 'a subscriber listens' line")
            assert re.search(r"connected to peer [0-9a-f]+", log.read_text()), log.read_text()
            sub.undeclare()
            wait_until(lambda: f"no subscriber left for {tracks}" in log.read_text(), 30,
                       "the agent's 'no subscriber left' line")
        wait_until(lambda: re.search(r"disconnected from peer [0-9a-f]+", log.read_text()), 30,
                   "the agent's 'disconnected' line")
    finally:
        _stop(proc)


def test_replay_shows_its_progress(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    heard: list[str] = []
    with open_session(BusConfig(listen=[endpoint])) as s:  # a subscriber: with nobody, replay sends nothing
        sub = s.declare_subscriber(keys.all_tracks("demo"), lambda sample: heard.append(str(sample.key_expr)))
        done = subprocess.run([*program_argv("coop"), "replay", str(RECORDING), "--raw", "--speed", "10",
                               "--connect", endpoint], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        wait_until(lambda: len(heard) >= 147, 10, "every replayed batch heard")
        sub.undeclare()
    assert done.returncode == 0, done.stderr
    sent = [int(m.group(1)) for m in re.finditer(r"^replay: (\d+) of 147 track batches sent$", done.stderr, re.M)]
    assert len(sent) >= 10 and sent == sorted(sent) and sent[-1] == 147, done.stderr


def test_demo_without_a_terminal_explains_and_keeps_its_state_apart(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    old_state = rec / "state"  # where an earlier demo kept its poses
    old_state.mkdir(parents=True)
    (old_state / "poses.json").write_text("{}")
    done = subprocess.run([*program_argv("coop"), "demo", "--duration", "10", "--speed", "3",
                           "--forecaster", "constant_velocity", "--record-dir", str(rec)],
                          cwd=tmp_path, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    out = done.stdout
    m = re.search(rf"^coop demo: starting the ego \(recording into {re.escape(str(rec))}, pose state of this run in "
                  rf"({re.escape(str(rec / 'runs'))}/\d{{8}}T\d{{6}}Z)/state\)$", out, re.M)
    assert m, out
    assert Path(m.group(1)).is_dir() and sorted(p.name for p in rec.iterdir())[-2:] == ["runs", "state"]
    assert sorted(p.name for p in old_state.iterdir()) == ["poses.json"]  # the earlier run's state is not used
    assert "coop demo: the ego is up; starting the agents cam1 and cam2" in out
    assert re.search(r"^ +[\d.]+ s: waiting for forecasts \(8 observed steps = 3\.2 s of history\); tracks from ",
                     out, re.M), out
