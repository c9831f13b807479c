"""Zenoh key expressions of the wire protocol (the README's "On the wire" lists them)."""

from __future__ import annotations

import re

_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_name(kind: str, name: str) -> str:
    """Site, agent and ego names become key chunks: letters, digits, '_' and '-' only, 1-64 long."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{kind} name {name!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return name


def tracks(site: str, agent: str) -> str:
    return f"coop/{site}/{agent}/tracks"


def features(site: str, agent: str) -> str:
    return f"coop/{site}/{agent}/features"


def alive(site: str, agent: str) -> str:
    return f"coop/{site}/{agent}/alive"


def forecasts(site: str, ego: str) -> str:
    return f"coop/{site}/ego/{ego}/forecasts"


def poses(site: str, ego: str) -> str:
    return f"coop/{site}/ego/{ego}/poses"


def health(site: str, ego: str) -> str:
    return f"coop/{site}/ego/{ego}/health"


def all_tracks(site: str) -> str:
    return f"coop/{site}/*/tracks"


def all_alive(site: str) -> str:
    return f"coop/{site}/*/alive"


def everything(site: str) -> str:
    return f"coop/{site}/**"


def agent_of(key: str) -> str | None:
    """The agent chunk of `coop/<site>/<agent>/<leaf>`, or None for any other shape (ego keys included)."""
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == "coop" and parts[2] != "ego":
        return parts[2]
    return None


def leaf_of(key: str) -> str:
    """The last chunk of a key: 'tracks', 'forecasts', 'poses', 'health', 'features', 'alive'."""
    return key.rsplit("/", 1)[-1]
