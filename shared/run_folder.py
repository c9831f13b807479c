"""The folder a tool's run keeps its files in (configs, logs, recordings): kept where asked, else temporary."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def run_folder(prefix: str, keep: Path | None = None) -> Iterator[Path]:
    """`keep` (created if missing) when given, left in place afterwards; otherwise a fresh temporary folder
    named `<prefix>…`, removed when the run ends, however it ends."""
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        yield keep
        return
    with tempfile.TemporaryDirectory(prefix=prefix, ignore_cleanup_errors=True) as d:
        yield Path(d)
