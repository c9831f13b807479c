"""cv2.dnn YOLO person detector on small ONNX models this test exports itself (torch.onnx, both layouts).

The model is a real network with a YOLO head on a 20x20 grid of 32-pixel cells: a cell whose mean
green minus red exceeds 0.5 is a "person" (class 0), red minus green a "car" (class 1); every box is
96x96 pixels centred on its cell. So the right answer for any image is known exactly.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from agent.detect.dnn import DnnDetector, DnnDetectorConfig, decode_yolo, letterbox
from agent.ground_mapping import HomographyMapping
from shared.errors import ConfigError

INPUT = 640
STRIDE = 32
BOX = 96.0
GREEN = (0, 255, 0)  # BGR
RED = (0, 0, 255)


class TinyYolo(torch.nn.Module):
    cx: torch.Tensor
    cy: torch.Tensor

    def __init__(self, layout: str) -> None:
        super().__init__()
        n = INPUT // STRIDE
        gy, gx = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
        self.register_buffer("cx", ((gx.flatten() + 0.5) * STRIDE).float())
        self.register_buffer("cy", ((gy.flatten() + 0.5) * STRIDE).float())
        self.layout = layout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = torch.nn.functional.avg_pool2d(x, STRIDE).flatten(2)  # (1, 3, N) cell means, RGB
        r, g = m[:, 0], m[:, 1]
        person = torch.sigmoid(30 * (g - r - 0.5))
        car = torch.sigmoid(30 * (r - g - 0.5))
        wh = torch.full_like(r, BOX)
        cx, cy = self.cx.expand_as(r), self.cy.expand_as(r)
        if self.layout == "v5":
            obj = torch.maximum(person, car)
            cls = [person / obj.clamp(min=1e-6), car / obj.clamp(min=1e-6)]
            return torch.stack([cx, cy, wh, wh, obj, *cls], dim=2)  # (1, N, 5 + 2)
        return torch.stack([cx, cy, wh, wh, person, car], dim=1)  # (1, 4 + 2, N)


@pytest.fixture(scope="module", params=["v5", "v8"])
def model_path(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("onnx") / f"tiny_{request.param}.onnx"
    with warnings.catch_warnings():
        # torch 2.13 warns that the TorchScript-based exporter is legacy; it needs no onnxscript
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(TinyYolo(request.param), (torch.zeros(1, 3, INPUT, INPUT),), str(path),
                          dynamo=False, opset_version=13, input_names=["images"], output_names=["output"])
    return path


CM_PER_PX = HomographyMapping(np.diag([0.01, 0.01, 1.0]))  # ground = pixels / 100


def _detector(model_path: Path, **kw: object) -> DnnDetector:
    return DnnDetector(DnnDetectorConfig(model_path=str(model_path), **kw), CM_PER_PX)  # type: ignore[arg-type]


def test_finds_the_person_and_ignores_the_car(model_path: Path, video_dir: Path) -> None:
    # a real scene as canvas: real content must not fire; 480x640 is letterboxed with 80 px bands
    hotel = cv2.imread(str(video_dir / "eth_hotel_frame" / "reference.png"))
    assert hotel is not None
    img = cv2.resize(hotel, (640, 480))
    assert len(_detector(model_path).detect(img)) == 0
    img[144:176, 320:352] = GREEN  # one cell: input rows 224-256 (row 7), columns 320-352 (col 10)
    img[300:332, 64:96] = RED
    det = _detector(model_path).detect(img)
    assert len(det) == 1 and det.frame == "ground"
    np.testing.assert_allclose(det.boxes_px[0], [336 - 48, 160 - 48, 96, 96], atol=1e-4)
    # the foot point (bottom centre of the box) through the mapping
    np.testing.assert_allclose(det.positions[0], [3.36, 2.08, 0.0], atol=1e-6)
    assert det.confidence[0] > 0.99


def test_non_maximum_suppression(model_path: Path) -> None:
    img = np.zeros((480, 640, 3), np.uint8)
    img[144:176, 320:384] = GREEN  # two neighbouring cells: boxes offset by 32 px, IoU 0.5
    assert len(_detector(model_path, nms_threshold=0.45).detect(img)) == 1
    assert len(_detector(model_path, nms_threshold=0.6).detect(img)) == 2


def test_letterbox_maps_back_to_a_larger_image(model_path: Path) -> None:
    img = np.zeros((960, 1280, 3), np.uint8)  # scale 0.5, 160-pixel bands at the top and bottom
    img[288:352, 640:704] = GREEN
    boxes, scores = _detector(model_path).boxes(img)
    assert len(boxes) == 1
    np.testing.assert_allclose(boxes[0], [672 - 96, 320 - 96, 192, 192], atol=1e-4)
    _, scale, pad = letterbox(img, INPUT)
    assert scale == 0.5 and pad == (0.0, 80.0)


def test_position_from_depth(model_path: Path) -> None:
    k = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    img = np.zeros((480, 640, 3), np.uint8)
    img[144:176, 320:352] = GREEN
    depth = np.full((480, 640), 4.0, np.float32)
    depth[130:190, 300:370] = 2.0  # the person, in front of a wall at 4 m
    depth[160, 336] = np.nan
    det = DnnDetector(DnnDetectorConfig(model_path=str(model_path)), CM_PER_PX, k=k).detect(img, depth)
    assert det.frame == "camera" and len(det) == 1
    np.testing.assert_allclose(det.positions[0], [(336 - 320) * 2.0 / 500, (160 - 240) * 2.0 / 500, 2.0],
                               atol=1e-9)


def test_decode_layouts_and_errors(tmp_path: Path) -> None:
    v5 = np.zeros((1, 100, 7), np.float32)  # 100 candidates, 2 classes
    v5[0, 1] = [100, 50, 20, 40, 0.9, 0.8, 0.2]
    boxes, scores = decode_yolo(v5, "auto", 0, 0.5)
    np.testing.assert_allclose(boxes, [[90, 30, 20, 40]])
    np.testing.assert_allclose(scores, [0.72], rtol=1e-6)
    v8 = np.ascontiguousarray(np.delete(v5, 4, axis=2).transpose(0, 2, 1))  # (1, 4 + 2, 100), no objectness
    boxes8, scores8 = decode_yolo(v8, "auto", 0, 0.5)
    np.testing.assert_allclose(boxes8, boxes)
    np.testing.assert_allclose(scores8, [0.8], rtol=1e-6)
    assert len(decode_yolo(v5, "v5", 1, 0.1)[0]) == 0  # class 1 is not the best class anywhere
    with pytest.raises(ConfigError, match="person_class 5"):
        decode_yolo(v5, "v5", 5, 0.5)
    with pytest.raises(ConfigError, match="is not a file"):
        DnnDetectorConfig(model_path=str(tmp_path / "missing.onnx"))
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ConfigError, match="cannot load"):
        DnnDetector(DnnDetectorConfig(model_path=str(junk)), CM_PER_PX)
    with pytest.raises(ConfigError, match="multiple of 32"):
        DnnDetectorConfig(model_path=str(junk), input_size=100)
