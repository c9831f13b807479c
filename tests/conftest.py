"""Shared fixtures: data sets that skip (or, with COOP_REQUIRE_DATA=1, fail) when absent."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

from shared.bus import free_loopback_port
from shared.paths import default_data_dir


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
