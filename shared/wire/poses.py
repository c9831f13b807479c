"""coop.PoseEstimate: where one camera sits relative to another, on `coop/<site>/ego/<ego>/poses`.

X_camera = R X_reference + t (R a rotation, row-major; t metres), with its `source` (configured, estimated,
chained, tracks: from co-observed pedestrians, or stored) and quality: rotation and translation sigmas,
inliers, residual. R, t and the sigmas go on the wire at full precision (a replay must transform with exactly the pose the live ego used); residual and
estimated_at are rounded to 1e-6.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Annotated, Any, Final, Literal

import msgspec
import numpy as np

from shared.errors import MessageError
from shared.wire.codec import (
    Count,
    Name,
    Stamp,
    Vec3Position,
    decode_json,
    encode_json,
    json_decoder,
    json_schema,
    plain,
)
from shared.wire.header import Header, WireHeader, check_sender
from shared.wire.spec import MessageSpec

NAME: Final = "coop.PoseEstimate"
MAX_BYTES = 16 * 1024
DESCRIPTION = "Pose of `camera` relative to `reference`: X_camera = R X_reference + t (R row-major, t metres)"
# The largest quality figures the wire takes (a stored pose beyond them could not be published).
MAXIMA = {"rot_std_deg": 360.0, "trans_std_m": 1.0e4, "residual": 1.0e6, "estimated_at": 1.0e11, "inliers": 2**53}


@dataclass
class PoseEstimate:
    header: Header
    camera: str
    reference: str
    R: np.ndarray
    t: np.ndarray
    source: str
    scale_known: bool = True
    rot_std_deg: float = 0.0
    trans_std_m: float = 0.0
    inliers: int = 0
    residual: float = 0.0
    estimated_at: float = 0.0


RotationEntry = Annotated[float, msgspec.Meta(ge=-1.0001, le=1.0001)]


class PoseEstimateWire(WireHeader, forbid_unknown_fields=True, gc=False):
    schema: Literal["coop.PoseEstimate"]
    version: Literal[1]
    camera: Name
    reference: Name
    R: Annotated[list[RotationEntry], msgspec.Meta(min_length=9, max_length=9)]
    t: Vec3Position
    source: Literal["configured", "estimated", "chained", "tracks", "stored"]
    scale_known: bool
    rot_std_deg: Annotated[float, msgspec.Meta(ge=0.0, le=MAXIMA["rot_std_deg"])]
    trans_std_m: Annotated[float, msgspec.Meta(ge=0.0, le=MAXIMA["trans_std_m"])]
    inliers: Count
    residual: Annotated[float, msgspec.Meta(ge=0.0, le=MAXIMA["residual"])]
    estimated_at: Stamp


SCHEMA = json_schema(PoseEstimateWire, NAME, DESCRIPTION)
_DECODER = json_decoder(PoseEstimateWire)


def decode_pose_estimate(payload: bytes, known_senders: AbstractSet[str] | None = None) -> PoseEstimate:
    """Bytes from the bus -> PoseEstimate; raises MessageError (reasons as in `shared.wire.codec`; an R that is
    not a rotation is `out_of_range`)."""
    w = decode_json(payload, _DECODER, NAME, MAX_BYTES)
    check_sender(w.sender, known_senders)
    R = np.array(w.R, dtype=float).reshape(3, 3)
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise MessageError("out_of_range", "$.R is not a rotation matrix")
    return PoseEstimate(w.header(), w.camera, w.reference, R, np.array(w.t, dtype=float), w.source, w.scale_known,
                        w.rot_std_deg, w.trans_std_m, w.inliers, w.residual, w.estimated_at)


def encode_pose_estimate(msg: PoseEstimate) -> bytes:
    """Compact JSON bytes of `msg`; ValueError if it is not a valid PoseEstimate."""
    h = msg.header
    source: Any = msg.source  # a str until the decoder has checked the bytes
    w = PoseEstimateWire(
        NAME, 1, h.sender, plain(h.seq), plain(h.tick), plain(h.sent_at), msg.camera, msg.reference,
        np.asarray(msg.R, dtype=float).reshape(9).tolist(), np.asarray(msg.t, dtype=float).reshape(3).tolist(),
        source, bool(msg.scale_known), float(msg.rot_std_deg), float(msg.trans_std_m), int(msg.inliers),
        round(float(msg.residual), 6), round(float(msg.estimated_at), 6),
    )
    return encode_json(w, (), _DECODER, NAME)


SPEC: MessageSpec[PoseEstimate] = MessageSpec(NAME, "poses", "ego", PoseEstimate, MAX_BYTES, "json", SCHEMA,
                                              encode_pose_estimate, decode_pose_estimate)
