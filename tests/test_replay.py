"""Replay reproduces a recording made before the wire package (tests/fixtures/pre-wire.mcap: a 45 s `coop demo`
run of the code at commit 356e7cd, LSTM forecaster, cam1's pose recovered from features during the run): the
replayed ForecastBatches are the recorded ones byte for byte, but for their `sent_at` (the wall clock)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from shared import keys
from shared.recording import channel_schemas, read_records
from tests.daemons import ROOT

pytestmark = pytest.mark.slow
RECORDING = Path(__file__).resolve().parent / "fixtures" / "pre-wire.mcap"
_SENT_AT = re.compile(rb'"sent_at":[-+.0-9eE]+,')


def unstamped(data: bytes) -> bytes:
    """The message with its header's sent_at set to 0 (the only field a replay cannot reproduce)."""
    out, n = _SENT_AT.subn(b'"sent_at":0,', data, count=1)
    assert n == 1, data[:120]
    return out


def test_replay_reproduces_a_recording_made_before_the_wire_package(tmp_path: Path) -> None:
    out = tmp_path / "replayed.mcap"
    r = subprocess.run([sys.executable, "-m", "ego.daemon", "--replay", str(RECORDING), "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    topic = keys.forecasts("demo", "ego1")
    live = [unstamped(x.data) for x in read_records(RECORDING) if x.topic == topic]
    replayed = [unstamped(x.data) for x in read_records(out) if x.topic == topic]
    assert len(live) > 60 and sum(b'"gid"' in x for x in live) > 30  # ticks with forecasts in them
    assert replayed == live
    assert channel_schemas(out)[topic][:2] == ("coop.ForecastBatch", "jsonschema")
    poses = [x for x in read_records(RECORDING) if x.topic == keys.poses("demo", "ego1")]
    assert any(b'"source":"estimated"' in x.data for x in poses)  # the replay applied a recovered pose
