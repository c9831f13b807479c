"""The agent's plug-in points and rooms: the live agent on a real camera never loads the simulator (nor
torch); sources and detectors are chosen by kind from one table each; a detector added to the registry
loads from YAML and runs; `kind: auto` resolves as before; the command modules keep their contract."""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal, get_args

import cv2
import numpy as np
import pytest

from agent.config import SourceKind, load_agent_config
from agent.detect import registry
from agent.detect.background import BackgroundSettings
from agent.detect.base import Detections, DetectorContext, DetectorKind, DetectorSettings
from agent.detect.depth import DepthSettings
from agent.detect.registry import DETECTORS, SETTINGS, AutoSettings, resolve
from agent.ground_mapping import PositionFrame, ground_plane_from_tilt
from agent.image_source import RecordedImageSource
from agent.source_factory import SOURCES, build_source
from agent.sources import Frame
from shared.config_loader import bounded
from shared.errors import ConfigError
from shared.paths import PROJECT_ROOT

LOADED = """
import json, sys
import agent.daemon
from agent.config import load_agent_config
from agent.source_factory import build_source
src = build_source(load_agent_config(sys.argv[1]))
for i in range(3):
    src.detections(i / src.fps)
src.features("cam1", 0.0)
watched = ("agent.sim", "torch")
print(json.dumps({"loaded": sorted(m for m in sys.modules if m.split(".")[0] == "torch" or m.startswith(watched)),
                  "frame": src.frame}))
"""


def _tiny_folder(root: Path) -> Path:
    """An image folder of 6 frames (96x72: a dark block moving over a grey floor), a homography of 5 cm per
    pixel seen from above, and an agent config playing it through the background detector."""
    frames = root / "frames"
    frames.mkdir(parents=True)
    for i in range(6):
        img = np.full((72, 96, 3), 170, np.uint8)
        img[20:60, 10 + 8 * i:24 + 8 * i] = 40
        cv2.imwrite(str(frames / f"frame_{i:03d}.png"), img)
    np.savetxt(root / "H.txt", np.diag([0.05, 0.05, 1.0]))
    cfg = root / "agent.yaml"
    cfg.write_text("source:\n  kind: images\n  path: frames\n  fps: 10\n  homography: H.txt\n"
                   "  detector: {kind: background, method: mog2}\n")
    return cfg


def _modules_loaded(config: Path) -> dict[str, object]:
    out = subprocess.run([sys.executable, "-c", LOADED, str(config)], cwd=PROJECT_ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def test_the_live_agent_on_an_image_folder_loads_no_simulator(tmp_path: Path) -> None:
    got = _modules_loaded(_tiny_folder(tmp_path))
    assert got == {"loaded": [], "frame": "ground"}


def test_the_live_agent_on_real_footage_loads_no_simulator(video_dir: Path, tmp_path: Path) -> None:
    """PETS 2009 S2.L1 (real frames, 7 fps) through the background detector and its ground homography."""
    pets = video_dir / "pets2009_s2l1_view001_dev"
    cfg = tmp_path / "agent.yaml"
    cfg.write_text(f"source:\n  kind: images\n  path: {pets / 'frames'}\n  fps: 7\n"
                   f"  homography: {pets / 'calibration' / 'H_image_to_ground.txt'}\n")
    assert _modules_loaded(cfg) == {"loaded": [], "frame": "ground"}


def test_a_simulated_source_does_load_the_simulator(tmp_path: Path) -> None:
    """The check above can fail: the simulated source loads agent.sim (and still no torch)."""
    cfg = tmp_path / "agent.yaml"
    cfg.write_text(f"source: {{kind: simulated, scenario: {PROJECT_ROOT / 'configs' / 'demo_scenario.yaml'}}}\n")
    got = _modules_loaded(cfg)
    loaded = got["loaded"]
    assert isinstance(loaded, list) and "agent.sim.simulator" in loaded and "agent.sim.render" in loaded
    assert not any(m.split(".")[0] == "torch" for m in loaded)


# ----------------------------------------------------------------------------------------------------------
# The tables


def test_one_table_per_plug_in_point() -> None:
    assert list(SOURCES) == list(get_args(SourceKind))
    assert list(SETTINGS) == ["auto", *DETECTORS]
    for kind, entry in DETECTORS.items():
        kind_field = next(f for f in fields(entry.settings) if f.name == "kind")
        assert kind_field.default == kind and issubclass(entry.settings, DetectorSettings)
    assert AutoSettings().kind == "auto"


def test_auto_resolves_to_depth_where_the_source_has_depth() -> None:
    auto = AutoSettings(method="image", threshold=60.0, depth_step=4, max_width_m=1.5)
    assert resolve(auto, True) == DepthSettings(depth_step=4, max_width_m=1.5)
    assert resolve(auto, False) == BackgroundSettings(method="image", threshold=60.0, max_width_m=1.5)
    # the fields of auto are those of both detectors it may become
    names = {f.name for f in fields(AutoSettings)}
    assert names == {f.name for f in fields(BackgroundSettings)} | {f.name for f in fields(DepthSettings)}


def test_fields_of_another_detector_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "agent.yaml"
    p.write_text("source: {kind: tum_rgbd, path: f, intrinsics: [500, 500, 320, 240], "
                 "detector: {kind: depth, method: image}}\n")
    with pytest.raises(ConfigError, match=r"source\.detector: unknown field 'method'") as e:
        load_agent_config(p)
    assert str(p) in str(e.value)
    p.write_text("source: {kind: images, path: f, homography: H.txt, detector: {kind: yolo}}\n")
    with pytest.raises(ConfigError) as e:
        load_agent_config(p)
    assert str(e.value) == (f"{p}: source.detector.kind: expected one of ['auto', 'background', 'depth', 'dnn', "
                            "'silhouette'], "
                            "got 'yolo'")


@dataclass(frozen=True)
class DarkSettings(DetectorSettings):
    """A detector written for this test: one detection at the centroid of the pixels darker than `level`."""

    kind: Literal["dark"] = "dark"
    level: int = bounded(100, 0, 255)


class DarkDetector:
    def __init__(self, settings: DarkSettings, ctx: DetectorContext) -> None:
        assert ctx.mapping is not None
        self.level, self.mapping = settings.level, ctx.mapping

    @property
    def frame(self) -> PositionFrame:
        return self.mapping.frame

    def detect_frame(self, frame: Frame) -> Detections:
        vs, us = np.nonzero(frame.image.max(axis=2) < self.level)
        if len(us) == 0:
            return Detections.empty(self.frame)
        px = np.array([[us.mean(), vs.mean()]])
        return Detections(self.mapping.to_position(px), np.ones(1), self.frame, anchors_px=px)


def test_a_registered_detector_loads_from_yaml_and_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Adding a detector is its module and its line in DETECTORS (SETTINGS, the loader's table, is built from
    DETECTORS at import: a test registering one at run time adds it to both)."""
    monkeypatch.setitem(DETECTORS, "dark", DetectorKind(DarkSettings, DarkDetector))
    monkeypatch.setitem(SETTINGS, "dark", DarkSettings)
    cfg = _tiny_folder(tmp_path)
    cfg.write_text("source:\n  kind: images\n  path: frames\n  fps: 10\n  homography: H.txt\n"
                   "  anchor: centroid\n  detector: {kind: dark, level: 90}\n")
    agent = load_agent_config(cfg)
    assert agent.source.detector == DarkSettings(level=90) and agent.source.detector_kind == "dark"
    src = build_source(agent)
    assert isinstance(src, RecordedImageSource) and isinstance(src.detector.detector, DarkDetector)
    xs = [src.detections(i / 10.0)[0][0, 0] for i in range(6)]
    # the block's centre moves 8 px = 0.4 m per frame (centroid: no foot correction)
    np.testing.assert_allclose(np.diff(xs), 0.4, atol=1e-9)
    np.testing.assert_allclose(xs[0], 0.05 * 16.5, atol=1e-9)
    cfg.write_text("source: {kind: images, path: frames, fps: 10, homography: H.txt, detector: {kind: dark, "
                   "level: 300}}\n")
    with pytest.raises(ConfigError, match=r"source\.detector\.level: expected a value <= 255"):
        load_agent_config(cfg)
    # built outside a source too, through the same table
    built = registry.build_detector(DarkSettings(), DetectorContext(plane=ground_plane_from_tilt(1.0),
                                                                    mapping=src.detector.mapping))
    assert isinstance(built, DarkDetector) and built.frame == "ground"


# ----------------------------------------------------------------------------------------------------------
# Command modules


@pytest.mark.parametrize("name", ["bench_detect", "render_footage", "simulate", "track_eval"])
def test_command_modules_keep_the_contract(name: str) -> None:
    """A one-line help as the docstring's first line, add_arguments(parser) and run(args) -> int."""
    module = importlib.import_module(f"agent.cli.{name}")
    assert module.__doc__ is not None
    first = module.__doc__.splitlines()[0]
    assert 20 < len(first) <= 100 and first == first.strip() and not first.endswith(".")
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    with pytest.raises(SystemExit) as e:
        parser.parse_args(["--help"])
    assert e.value.code == 0
    assert callable(module.run)
