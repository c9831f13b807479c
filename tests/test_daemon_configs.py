"""The daemons as installed programs (`coop-ego`, `coop-agent`): a bad config stops them with exit status 2
and a message naming the file and the field (deploy/README.md, README "Configuration"), and the ego's
recording rotates by age (`recording.rotate_s`) without losing a message."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from shared import keys
from shared.bus import free_loopback_port
from shared.programs import program_argv
from shared.recording import channel_schemas, read_records
from shared.wire import ForecastBatch, decode
from tests.daemons import ROOT

pytestmark = pytest.mark.slow
CONFIG_EXIT = 2  # deploy/README.md: "exits with status 2"

# (program, case, YAML or None for a file that does not exist, what the message must say after "<file>: ")
CASES = [
    ("coop-ego", "wrong type", "fusion: {gate_m: wide}\n", "fusion.gate_m: expected a number, got 'wide'"),
    ("coop-ego", "unknown key", "fusion: {gate_mm: 1.0}\n", "fusion: unknown field 'gate_mm' (allowed: gate_m,"),
    ("coop-ego", "missing file", None, "cannot read config file (No such file or directory)"),
    ("coop-ego", "out of range", "fusion: {gate_m: -1}\n", "fusion.gate_m: expected a value >= 0.05, got -1"),
    ("coop-agent", "wrong type", "tracker: {min_hits: many}\n", "tracker.min_hits: expected an integer, got 'many'"),
    ("coop-agent", "unknown key", "sorce: {kind: simulated}\n", "unknown field 'sorce' (allowed: site, camera,"),
    ("coop-agent", "missing file", None, "cannot read config file (No such file or directory)"),
    ("coop-agent", "out of range", "tracker: {accel_std: 0}\n", "tracker.accel_std: expected a value >= 0.01, got 0"),
]


@pytest.fixture(scope="module")
def bad_config_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], tuple[Path, int, str]]:
    """Every case started at once (each program takes a few seconds to import): (program, case) -> (config
    path, exit status, stderr)."""
    d = tmp_path_factory.mktemp("configs")
    procs = {}
    for i, (program, case, text, _) in enumerate(CASES):
        path = d / f"{i}-{program}.yaml" if text is not None else d / "absent" / f"{program}.yaml"
        if text is not None:
            path.write_text(text)
        procs[(program, case)] = (path, subprocess.Popen([*program_argv(program), "--config", str(path)], cwd=ROOT,
                                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    out = {}
    for key, (path, p) in procs.items():
        _, err = p.communicate(timeout=120)
        out[key] = (path, p.returncode, err)
    return out


@pytest.mark.parametrize("program, case, text, message", CASES, ids=[f"{p}-{c}" for p, c, _, _ in CASES])
def test_a_bad_config_stops_the_daemon_with_the_config_status_naming_file_and_field(
        bad_config_runs: dict[tuple[str, str], tuple[Path, int, str]], program: str, case: str, text: str | None,
        message: str) -> None:
    path, code, err = bad_config_runs[(program, case)]
    assert code == CONFIG_EXIT, err
    assert f"{path}: {message}" in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and " ERROR " in lines[0] and "Traceback" not in err, err  # one line, no traceback


def test_recording_rotates_by_age_and_loses_nothing(tmp_path: Path) -> None:
    """A real coop-ego with `recording.rotate_s: 1` for 6 s of wall time (no agents: it records its own
    empty forecast every tick and its health): a new file after each second, every one closed and readable on
    its own with its schemas, and across them every message the ego says it recorded, once, in order."""
    rec_dir = tmp_path / "rec"
    cfg = tmp_path / "ego.yaml"
    cfg.write_text(f"forecaster: {{kind: constant_velocity}}\npose_recovery: {{enabled: false}}\n"
                   f"bus: {{listen: ['tcp/127.0.0.1:{free_loopback_port()}'], connect: []}}\n"
                   f"recording: {{dir: {str(rec_dir)!r}, rotate_s: 1.0}}\nstate_dir: {str(tmp_path / 'state')!r}\n")
    rotate_s = 1.0
    r = subprocess.run([*program_argv("coop-ego"), "--config", str(cfg), "--duration", "6"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    recorded = re.search(r"recorded (\d+) messages to ", r.stderr)
    assert recorded, r.stderr[-2000:]
    files = sorted(rec_dir.glob("demo-ego1-*.mcap"))
    assert [int(f.stem.rsplit("-", 1)[1]) for f in files] == list(range(len(files)))  # -0000, -0001, ...
    # a forecast every 0.4 s: a file every 1.2 s, 4 of them once the writes span 3.6 s of the 6 (a slow start
    # included)
    assert len(files) >= 4, files
    topic = keys.forecasts("demo", "ego1")
    records = []
    starts = []
    for f in files:
        recs = list(read_records(f))  # strict: each file was finished (summary, index), none needs recovery
        assert recs and channel_schemas(f)[topic][:2] == ("coop.ForecastBatch", "jsonschema")
        times = [x.log_time_ns * 1e-9 for x in recs]
        starts.append(times[0])
        if f != files[-1]:
            assert times[-1] - times[0] < rotate_s + 0.05, f  # all its messages within rotate_s of its first
        records += recs
    # a file is closed at the first message rotate_s after it opened, and that message starts the next one
    assert all(b - a >= rotate_s - 0.05 for a, b in zip(starts, starts[1:])), starts
    assert len(records) == int(recorded.group(1))  # nothing lost across the rotations
    seqs = [decode(x.data, ForecastBatch).header.seq for x in records if x.topic == topic]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and len(seqs) >= 10  # none lost, none twice
    assert [x.log_time_ns for x in records] == sorted(x.log_time_ns for x in records)
