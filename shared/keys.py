"""Zenoh key expressions of the wire protocol.

An agent publishes under `coop/<site>/<agent>/<leaf>`, an ego under `coop/<site>/ego/<ego>/<leaf>`; which
leaf carries which message is the wire registry's (`shared.wire`, each message's `leaf` and `publisher`).
Besides messages, each agent holds a liveliness token on `coop/<site>/<agent>/alive`, and each ego answers
`coop/<site>/ego/<ego>/refresh?camera=<agent>` (a pose estimated again: its own key, so that an ACL can
keep it to operators).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from shared.wire import FEATURES, FORECAST_BATCH, HEALTH, POSE_ESTIMATE, SIM_TRUTH, TRACK_BATCH
from shared.wire.codec import NAME_PATTERN

ALIVE = "alive"  # the leaf of an agent's liveliness token
REFRESH = "refresh"  # the leaf of an ego's queryable that asks for a pose to be estimated again (operators)
EGO = "ego"  # the third chunk of every ego key
UNUSED = "unused"  # the chunk that marks a recorded message the ego did not use (`unused`)
_NAME = re.compile(NAME_PATTERN)


def check_name(kind: str, name: str) -> str:
    """Site, agent and ego names become key chunks: letters, digits, '_' and '-' only, 1-64 long."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{kind} name {name!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return name


@dataclass(frozen=True)
class Key:
    """A parsed key: its site, whose it is ("agent" or "ego"), that agent's or ego's name, and its leaf."""

    site: str
    publisher: Literal["agent", "ego"]
    name: str
    leaf: str


def parse(key: str) -> Key | None:
    """`coop/<site>/<agent>/<leaf>` or `coop/<site>/ego/<ego>/<leaf>` as a Key; None for any other shape."""
    parts = key.split("/")
    if parts[0] != "coop":
        return None
    if len(parts) == 4 and parts[2] != EGO:
        return Key(parts[1], "agent", parts[2], parts[3])
    if len(parts) == 5 and parts[2] == EGO:
        return Key(parts[1], "ego", parts[3], parts[4])
    return None


def agent_key(site: str, agent: str, leaf: str) -> str:
    return f"coop/{site}/{agent}/{leaf}"


def ego_key(site: str, ego: str, leaf: str) -> str:
    return f"coop/{site}/{EGO}/{ego}/{leaf}"


def tracks(site: str, agent: str) -> str:
    return agent_key(site, agent, TRACK_BATCH.leaf)


def features(site: str, agent: str) -> str:
    return agent_key(site, agent, FEATURES.leaf)


def truth(site: str, camera: str) -> str:
    return agent_key(site, camera, SIM_TRUTH.leaf)


def alive(site: str, agent: str) -> str:
    return agent_key(site, agent, ALIVE)


def forecasts(site: str, ego: str) -> str:
    return ego_key(site, ego, FORECAST_BATCH.leaf)


def poses(site: str, ego: str) -> str:
    return ego_key(site, ego, POSE_ESTIMATE.leaf)


def pose_of(site: str, ego: str, camera: str) -> str:
    """The key of one camera's pose in a reply to a `poses/*` query (`*` for the query itself); never
    published or recorded: the poses themselves go out on `poses`."""
    return f"{poses(site, ego)}/{camera}"


def health(site: str, ego: str) -> str:
    return ego_key(site, ego, HEALTH.leaf)


def unused(key: str) -> str:
    """The recording topic of a valid message on `key` that the ego did not use (a batch late, duplicate or
    from the future): `coop/<site>/<agent>/unused/<leaf>`. It keeps the leaf (and so the channel's schema),
    and `parse` gives None for it, so no reader takes it for a message of the key itself."""
    head, leaf = key.rsplit("/", 1)
    return f"{head}/{UNUSED}/{leaf}"


def key_of_topic(topic: str) -> str:
    """The key a recorded message came on: its topic, but for one marked `unused`, the key without the mark."""
    parts = topic.split("/")
    if len(parts) == 5 and parts[2] != EGO and parts[3] == UNUSED:
        return "/".join(parts[:3] + parts[4:])
    return topic


def refresh(site: str, ego: str) -> str:
    return ego_key(site, ego, REFRESH)


def all_tracks(site: str) -> str:
    return agent_key(site, "*", TRACK_BATCH.leaf)


def all_alive(site: str) -> str:
    return agent_key(site, "*", ALIVE)


def everything(site: str) -> str:
    return f"coop/{site}/**"


def agent_of(key: str) -> str | None:
    """The agent chunk of `coop/<site>/<agent>/<leaf>`, or None for any other shape (ego keys included)."""
    k = parse(key)
    return k.name if k is not None and k.publisher == "agent" else None


def leaf_of(key: str) -> str:
    """The last chunk of a key: 'tracks', 'forecasts', 'poses', 'health', 'features', 'truth', 'alive'."""
    return key.rsplit("/", 1)[-1]
