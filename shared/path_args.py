"""Paths a user gives on a command line, checked before any work starts: a missing file or a folder where a
file is expected ends in one line naming the option and the path (a CoopError), not a traceback later."""

from __future__ import annotations

from pathlib import Path

from shared.errors import CoopError


def input_file(path: str | Path, what: str) -> Path:
    """`path` if it names an existing regular file; CoopError naming `what` (e.g. "--replay") otherwise."""
    p = Path(path)
    if p.is_dir():
        raise CoopError(f"{what} {p}: is a folder, expected a file")
    if not p.is_file():
        raise CoopError(f"{what} {p}: no such file")
    return p


def output_file(path: str | Path, what: str) -> Path:
    """`path` if a file can be created there (not a folder, its folder exists); CoopError otherwise."""
    p = Path(path)
    if p.is_dir():
        raise CoopError(f"{what} {p}: is a folder, expected a file name")
    if not p.parent.is_dir():
        raise CoopError(f"{what} {p}: folder {p.parent} does not exist")
    return p


def folder(path: str | Path, what: str) -> Path:
    """`path` if it is a folder or does not exist yet (it will be made); CoopError if it is a file."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CoopError(f"{what} {p}: is a file, expected a folder")
    return p
