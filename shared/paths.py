"""Where the shared data sets live by default: `../shared/data/<name>` beside the project checkout."""

from __future__ import annotations

from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def default_data_dir(name: str) -> Path | None:
    """`<checkout>/../shared/data/<name>` if it exists, else None (callers then require an explicit path)."""
    candidate = PROJECT_ROOT.parent / "shared" / "data" / name
    return candidate if candidate.is_dir() else None
