"""Shared fixtures: data sets that skip (or, with COOP_REQUIRE_DATA=1, fail) when absent."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
from filelock import FileLock

from shared.bus import free_loopback_port
from shared.paths import default_data_dir
from shared.programs import program_argv


def _data(name: str) -> Path:
    path = default_data_dir(name)
    if path is None:
        msg = f"data set '{name}' not found at ../shared/data/{name}"
        if os.environ.get("COOP_REQUIRE_DATA") == "1":
            pytest.fail(msg + " (COOP_REQUIRE_DATA=1: CI must have it)")
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def eth_ucy_dir() -> Path:
    return _data("eth_ucy")


@pytest.fixture(scope="session")
def multiview_dir() -> Path:
    return _data("multiview")


@pytest.fixture(scope="session")
def video_dir() -> Path:
    return _data("video")


@pytest.fixture(scope="session")
def pets_dir() -> Path:
    """PETS 2009 S2.L1 View_001, frames 0-399 (the development half): frames/, gt/gt.txt, calibration/."""
    return _data("video/pets2009_s2l1_view001_dev")


@pytest.fixture
def free_port() -> Callable[[], int]:
    """Returns a function giving a fresh free TCP port on 127.0.0.1."""
    return free_loopback_port


@pytest.fixture(scope="session")
def demo_recording(tmp_path_factory: pytest.TempPathFactory, worker_id: str) -> Path:
    """The ego's recording of one `coop demo --duration 30 --speed 3 --no-view` (the Quick start's command,
    configs/ego.yaml with its scene channels), made once per test run for the tests that read one: the first
    parallel worker to need it makes it under a file lock, the others read the same file (nobody writes to it)."""
    base = tmp_path_factory.getbasetemp()
    root = base if worker_id == "master" else base.parent  # a worker's base is one folder of the run's own
    d = root / "demo-recording"
    with FileLock(str(root / "demo-recording.lock")):
        if not (d / "done").exists():
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir()
            # 30 s: coop-ego takes 8-17 s to come up on a loaded 2-core machine, forecasts need 8 ticks after
            r = subprocess.run([*program_argv("coop"), "demo", "--duration", "30", "--speed", "3", "--no-view",
                                "--record-dir", str(d)], capture_output=True, text=True, timeout=240)
            assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
            (d / "done").touch()
    files = sorted(d.glob("demo-ego1-*.mcap"))
    assert len(files) == 1, files
    return files[0]
