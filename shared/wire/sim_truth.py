"""coop.SimTruth: the simulator's ground truth of one camera at one grid tick, on `coop/<site>/<camera>/truth`.

Recorded by `coop simulate` beside the camera's TrackBatches (never published live): every pedestrian present,
in the camera's OpenCV frame (m, the tracked point at target height) with the time since it appeared, whether
it is in the camera's field of view and range (`in_view`) and whether the camera can see it (`visible`: in
view, no wall in between, not hidden by an occlusion window); and the true pose of every other camera,
X_other = R X_this + t (R row-major, full precision). Positions and times are rounded to 1e-6.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Annotated, Final, Literal

import msgspec
import numpy as np

from shared.wire.codec import (
    Name,
    Stamp,
    TickNumber,
    TrackId,
    Vec3Position,
    decode_json,
    encode_json,
    json_decoder,
    json_schema,
    plain,
    round6,
)
from shared.wire.header import check_sender
from shared.wire.spec import MessageSpec

NAME: Final = "coop.SimTruth"
MAX_PEDESTRIANS = 4096
MAX_CAMERAS = 256
MAX_BYTES = 1024 * 1024
DESCRIPTION = ("The simulator's ground truth at one tick: every pedestrian in one camera's frame (m), whether "
               "the camera sees it, and the true pose of every other camera")


@dataclass(frozen=True)
class TruthPedestrian:
    """One pedestrian at one tick in one camera's frame: p (3,) m, OpenCV camera frame."""

    id: int
    p: np.ndarray
    since_appear_s: float
    in_view: bool
    visible: bool


@dataclass
class SimTruth:
    """sender: the camera; tick and its scenario time t (s); poses: other camera -> (R (3, 3), t (3,) m)."""

    sender: str
    tick: int
    t: float
    pedestrians: list[TruthPedestrian]
    poses: dict[str, tuple[np.ndarray, np.ndarray]]


class TruthPedestrianWire(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    id: TrackId
    p: Vec3Position
    since_appear_s: Annotated[float, msgspec.Meta(ge=-1.0e7, le=1.0e7)]
    in_view: bool
    visible: bool


class TruthPoseWire(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    R: Annotated[list[Annotated[float, msgspec.Meta(ge=-1.0001, le=1.0001)]], msgspec.Meta(min_length=9, max_length=9)]
    t: Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]


class SimTruthWire(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    schema: Literal["coop.SimTruth"]
    version: Literal[1]
    sender: Name
    tick: TickNumber
    t: Stamp
    frame: Literal["camera"]
    pedestrians: Annotated[list[TruthPedestrianWire], msgspec.Meta(max_length=MAX_PEDESTRIANS)]
    poses: Annotated[dict[Name, TruthPoseWire], msgspec.Meta(max_length=MAX_CAMERAS)]


SCHEMA = json_schema(SimTruthWire, NAME, DESCRIPTION)
_DECODER = json_decoder(SimTruthWire)


def decode_sim_truth(payload: bytes, known_senders: AbstractSet[str] | None = None) -> SimTruth:
    """Bytes of a recording -> SimTruth; raises MessageError (reasons as in `shared.wire.codec`)."""
    w = decode_json(payload, _DECODER, NAME, MAX_BYTES)
    check_sender(w.sender, known_senders)
    peds = [TruthPedestrian(p.id, np.array(p.p, dtype=float), p.since_appear_s, p.in_view, p.visible)
            for p in w.pedestrians]
    poses = {name: (np.array(v.R, dtype=float).reshape(3, 3), np.array(v.t, dtype=float)) for name, v in w.poses.items()}
    return SimTruth(w.sender, w.tick, w.t, peds, poses)


def encode_sim_truth(msg: SimTruth) -> bytes:
    """Compact JSON bytes of `msg`; ValueError if it is not a valid SimTruth."""
    n = len(msg.pedestrians)
    ps = round6(np.array([np.reshape(p.p, 3) for p in msg.pedestrians], dtype=float).reshape(n, 3)).tolist()
    since = round6(np.array([p.since_appear_s for p in msg.pedestrians], dtype=float)).tolist()
    peds = [TruthPedestrianWire(int(p.id), ps[i], since[i], bool(p.in_view), bool(p.visible))
            for i, p in enumerate(msg.pedestrians)]
    poses = {name: TruthPoseWire(np.asarray(R, dtype=float).reshape(9).tolist(), np.asarray(t, dtype=float).reshape(3).tolist())
             for name, (R, t) in msg.poses.items()}
    w = SimTruthWire(NAME, 1, msg.sender, plain(msg.tick), round(float(msg.t), 6), "camera", peds, poses)
    return encode_json(w, (), _DECODER, NAME)


SPEC: MessageSpec[SimTruth] = MessageSpec(NAME, "truth", "agent", SimTruth, MAX_BYTES, "json", SCHEMA,
                                          encode_sim_truth, decode_sim_truth)
