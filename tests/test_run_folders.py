"""The tools leave nothing behind unless asked: `coop fuzz` removes its scratch folder, `coop bench-load`
removes its run folder (recording, ego log) or keeps it with `--keep DIR` and says where."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from shared.fuzz import fuzz
from tests.daemons import ROOT


def test_fuzz_removes_its_scratch_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # this test's own temp dir: others run beside it
    totals = fuzz(200, seed=3, time_limit=2.0, findings=tmp_path / "findings")
    assert totals.cases == 200
    assert not list(tmp_path.glob("coop-fuzz-*")), list(tmp_path.iterdir())


@pytest.mark.slow
def test_bench_load_removes_its_run_folder_or_keeps_it_where_asked(tmp_path: Path) -> None:
    env = {**os.environ, "TMPDIR": str(tmp_path / "tmp")}
    (tmp_path / "tmp").mkdir()
    args = [sys.executable, "-m", "shared.cli", "bench-load", "--agents", "2", "--tracks", "2", "--duration", "3",
            "--forecaster", "constant_velocity"]
    r = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert "keeps up in real time" in r.stdout, r.stdout + r.stderr[-3000:]
    assert not list((tmp_path / "tmp").iterdir()), list((tmp_path / "tmp").iterdir())
    assert "kept the run's files" not in r.stdout
    keep = tmp_path / "kept"
    r = subprocess.run([*args, "--keep", str(keep)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert f"kept the run's files (ego config and log, recording) in {keep / '2-agents'}" in r.stdout, r.stdout
    assert (keep / "2-agents" / "ego.log").exists() and list((keep / "2-agents").glob("*.mcap"))
    assert not list((tmp_path / "tmp").iterdir()), list((tmp_path / "tmp").iterdir())
