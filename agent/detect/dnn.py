"""Person detection with `cv2.dnn` on a user-supplied ONNX detector in the common YOLO output layout
(`kind: dnn`).

Supported outputs (one image, N candidate boxes, C classes, boxes as centre x, centre y, width, height in
the network's input pixels):

* "v5" layout, (1, N, 5 + C): cx, cy, w, h, objectness, C class scores; score = objectness * class score
  (YOLOv5/v7 exports).
* "v8" layout, (1, 4 + C, N): cx, cy, w, h, C class scores, no objectness (YOLOv8/v11 exports).
* "auto" takes "v8" when the second axis is the shorter one, else "v5".

The image is letterboxed (aspect kept, grey padding) to the network's square input, scores are kept for
the person class only, then non-maximum suppression. A box's position is its foot point (bottom centre)
through a ground mapping, or with a depth image the median depth of the box's centre region
back-projected at the box centre (camera frame 3-D).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import cv2
import numpy as np

from agent.detect.base import Detections, DetectorContext, DetectorSettings, PersonSizeLimits
from agent.ground_mapping import GroundMapping, PositionFrame, backproject_depth
from agent.sources import Frame
from shared.config_loader import bounded
from shared.errors import ConfigError

YoloLayout = Literal["auto", "v5", "v8"]
LETTERBOX_GREY = 114  # the padding value YOLO models are trained with


@dataclass(frozen=True)
class DnnDetectorConfig:
    """Settings of `DnnDetector`.

    model_path: the ONNX file. input_size: the network's square input side, pixels. person_class: the
    class index of "person" (0 in COCO). score_threshold, nms_threshold: on the person score and the box
    IoU. swap_rb: feed RGB (YOLO exports expect RGB; frames are BGR). size: optional person size limits
    checked through the ground mapping (height is measurable only with a calibrated camera).
    """

    model_path: str
    input_size: int = 640
    layout: YoloLayout = "auto"
    person_class: int = 0
    score_threshold: float = 0.4
    nms_threshold: float = 0.45
    swap_rb: bool = True
    size: PersonSizeLimits | None = None

    def __post_init__(self) -> None:
        if not Path(self.model_path).is_file():
            raise ConfigError(f"dnn detector: 'model_path' {self.model_path!r} is not a file (an ONNX model)")
        if not (isinstance(self.input_size, int) and self.input_size >= 32 and self.input_size % 32 == 0):
            raise ConfigError(f"dnn detector: 'input_size' must be a multiple of 32, got {self.input_size!r}")
        if self.layout not in ("auto", "v5", "v8"):
            raise ConfigError(f"dnn detector: 'layout' must be auto, v5 or v8, got {self.layout!r}")
        if not (0 < self.score_threshold < 1 and 0 < self.nms_threshold <= 1):
            raise ConfigError("dnn detector: need 0 < score_threshold < 1 and 0 < nms_threshold <= 1")
        if self.person_class < 0:
            raise ConfigError(f"dnn detector: 'person_class' must be >= 0, got {self.person_class}")


def letterbox(image: np.ndarray, size: int) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Resize (aspect kept) and pad an image to (size, size); returns (image, scale, (pad_x, pad_y)), so
    that input pixel = image pixel * scale + pad."""
    h, w = image.shape[:2]
    scale = min(size / w, size / h)
    nw, nh = int(round(w * scale)), int(round(h * scale))
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nw, nh) != (w, h) else image
    px, py = (size - nw) // 2, (size - nh) // 2
    out = cv2.copyMakeBorder(resized, py, size - nh - py, px, size - nw - px, cv2.BORDER_CONSTANT,
                             value=(LETTERBOX_GREY,) * 3)
    return out, scale, (float(px), float(py))


def decode_yolo(
    output: np.ndarray, layout: YoloLayout, person_class: int, score_threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """A YOLO output tensor -> (boxes (K, 4) as x, y, w, h in input pixels, scores (K,)) of the person
    class scoring at least score_threshold (before NMS)."""
    out = np.asarray(output, dtype=np.float32)
    if out.ndim == 3:
        if out.shape[0] != 1:
            raise ConfigError(f"dnn detector: expected a batch of one image, got output {out.shape}")
        out = out[0]
    if out.ndim != 2:
        raise ConfigError(f"dnn detector: expected a YOLO output (1, N, 5+C) or (1, 4+C, N), got {output.shape}")
    if layout == "auto":
        layout = "v8" if out.shape[0] < out.shape[1] else "v5"
    if layout == "v8":
        rows = out.T  # (N, 4 + C)
        if person_class >= rows.shape[1] - 4:
            raise ConfigError(f"dnn detector: person_class {person_class} but the model has "
                              f"{rows.shape[1] - 4} classes")
        scores = rows[:, 4 + person_class]
    else:
        rows = out
        if person_class >= rows.shape[1] - 5:
            raise ConfigError(f"dnn detector: person_class {person_class} but the model has "
                              f"{rows.shape[1] - 5} classes")
        scores = rows[:, 4] * rows[:, 5 + person_class]
    # a box counts only where the person is the best class: a confident "car" is no person
    cls = rows[:, 4:] if layout == "v8" else rows[:, 5:]
    best = np.argmax(cls, axis=1) == person_class
    keep = (scores >= score_threshold) & best
    r = rows[keep]
    boxes = np.c_[r[:, 0] - 0.5 * r[:, 2], r[:, 1] - 0.5 * r[:, 3], r[:, 2], r[:, 3]]
    return boxes.astype(np.float64), scores[keep].astype(np.float64)


def non_max_suppression(boxes: np.ndarray, scores: np.ndarray, score_threshold: float,
                        nms_threshold: float) -> np.ndarray:
    """Indices of the boxes (x, y, w, h) kept by OpenCV's NMS, best first."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    idx = cv2.dnn.NMSBoxes(boxes.tolist(), scores.tolist(), score_threshold, nms_threshold)
    return np.asarray(idx, dtype=np.int64).reshape(-1)


class DnnDetector:
    """Persons from an ONNX YOLO model through cv2.dnn (CPU).

    mapping: turns foot points (box bottom centres) into positions, in `mapping.frame`.
    k: (3, 3) intrinsics; when given and `detect` gets a depth image, positions are camera-frame 3-D from
    depth instead (frame "camera").
    """

    def __init__(self, config: DnnDetectorConfig, mapping: GroundMapping | None = None,
                 k: np.ndarray | None = None) -> None:
        if mapping is None and k is None:
            raise ConfigError("dnn detector: needs a ground mapping or intrinsics (with depth) to place people")
        self.config = config
        self.mapping = mapping
        self.k = None if k is None else np.asarray(k, dtype=np.float64)
        try:
            self.net = cv2.dnn.readNetFromONNX(config.model_path)
        except cv2.error as e:
            raise ConfigError(f"dnn detector: OpenCV cannot load {config.model_path!r} as ONNX ({e})") from e

    def boxes(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) BGR uint8 -> person boxes (K, 4) x, y, w, h in image pixels and scores (K,), after NMS."""
        c = self.config
        lb, scale, (px, py) = letterbox(image, c.input_size)
        blob = cv2.dnn.blobFromImage(lb, 1.0 / 255.0, (c.input_size, c.input_size), swapRB=c.swap_rb)
        self.net.setInput(blob)
        out = self.net.forward()
        boxes, scores = decode_yolo(out, c.layout, c.person_class, c.score_threshold)
        keep = non_max_suppression(boxes, scores, c.score_threshold, c.nms_threshold)
        boxes, scores = boxes[keep], scores[keep]
        # back from letterboxed input pixels to image pixels
        boxes = np.c_[(boxes[:, 0] - px) / scale, (boxes[:, 1] - py) / scale, boxes[:, 2] / scale,
                      boxes[:, 3] / scale]
        return boxes.reshape(-1, 4), scores

    @property
    def frame(self) -> PositionFrame:
        """The frame of its positions: "camera" when it places boxes by depth (given intrinsics), else the
        mapping's."""
        if self.k is not None or self.mapping is None:
            return "camera"
        return self.mapping.frame

    def detect_frame(self, frame: Frame) -> Detections:
        """`detect` of the frame's colour image and depth (the `Detector` protocol)."""
        return self.detect(frame.image, frame.depth)

    def detect(self, image: np.ndarray, depth: np.ndarray | None = None) -> Detections:
        """Detections of one frame; with `depth` ((H, W) metres, NaN = none) and intrinsics, 3-D from depth."""
        boxes, scores = self.boxes(image)
        if depth is not None and self.k is not None:
            return self._from_depth(boxes, scores, depth)
        if self.mapping is None:
            raise ConfigError("dnn detector: no ground mapping and no depth for this frame")
        foot = np.c_[boxes[:, 0] + 0.5 * boxes[:, 2], boxes[:, 1] + boxes[:, 3]]
        head = np.c_[boxes[:, 0] + 0.5 * boxes[:, 2], boxes[:, 1]]
        positions = self.mapping.to_position(foot)
        height_m, width_m = self.mapping.person_size(foot, head, boxes[:, 2])
        keep = np.all(np.isfinite(positions), axis=1)
        if self.config.size is not None:
            keep &= self.config.size.accepts(height_m, width_m, np.full(len(boxes), np.nan))
        return Detections(positions=positions[keep], confidence=scores[keep], frame=self.mapping.frame,
                          boxes_px=boxes[keep], anchors_px=foot[keep], height_m=height_m[keep],
                          width_m=width_m[keep])

    def _from_depth(self, boxes: np.ndarray, scores: np.ndarray, depth: np.ndarray) -> Detections:
        assert self.k is not None
        h, w = depth.shape[:2]
        centres, zs = [], []
        for x, y, bw, bh in boxes:
            # the central half of the box is mostly the person, its edges mostly background
            x0, x1 = int(max(0, x + 0.25 * bw)), int(min(w, x + 0.75 * bw + 1))
            y0, y1 = int(max(0, y + 0.25 * bh)), int(min(h, y + 0.75 * bh + 1))
            patch = depth[y0:y1, x0:x1]
            vals = patch[np.isfinite(patch) & (patch > 0)] if patch.size else np.zeros(0)
            zs.append(float(np.median(vals)) if len(vals) else np.nan)
            centres.append([x + 0.5 * bw, y + 0.5 * bh])
        c = np.array(centres).reshape(-1, 2)
        positions = backproject_depth(c, np.array(zs), self.k)
        keep = np.all(np.isfinite(positions), axis=1)
        n = int(keep.sum())
        return Detections(positions=positions[keep], confidence=scores[keep], frame="camera",
                          boxes_px=boxes[keep], anchors_px=c[keep], height_m=np.full(n, np.nan),
                          width_m=np.full(n, np.nan), from_depth=True)


# ----------------------------------------------------------------------------------------------------------
# Settings in the agent's config, and the factory


@dataclass(frozen=True)
class DnnSettings(DetectorSettings):
    """`source.detector` with `kind: dnn`: an ONNX YOLO model (what is not here keeps `DnnDetectorConfig`'s
    defaults). model: the ONNX file (relative to the config file). input_size: the square network input, a
    multiple of 32. score_threshold: the person score a box needs. With depth, boxes are placed by depth."""

    kind: Literal["dnn"] = "dnn"
    model: str | None = None
    input_size: int = bounded(640, 32, 4096)
    score_threshold: float = bounded(0.4, 0.01, 0.99)

    path_fields: ClassVar[tuple[str, ...]] = ("model",)
    places_by_depth: ClassVar[bool] = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.model:
            raise ValueError("field 'model': kind 'dnn' needs the path of an ONNX model file")
        if self.input_size % 32:
            raise ValueError(f"field 'input_size': expected a multiple of 32, got {self.input_size}")


def build(settings: DnnSettings, ctx: DetectorContext) -> DnnDetector:
    """The DNN detector `settings` describe: boxes placed by depth where the source has depth (with the
    context's intrinsics), else their foot points through the context's ground mapping."""
    assert settings.model is not None
    return DnnDetector(DnnDetectorConfig(model_path=settings.model, input_size=settings.input_size,
                                         score_threshold=settings.score_threshold, size=settings.size_limits()),
                       ctx.mapping, ctx.k if ctx.has_depth else None)
