"""A demo recording as a viewer takes it: read with the official MCAP TypeScript reader (@mcap/core), every
scene message valid against the @foxglove/schemas package's JSON Schema, every coop message against the
schema stored on its channel; the live scene equals what `coop export-scene` builds; the picture.

The npm packages are installed once per session into a temporary folder (skipped when node or npm is
missing); the demo recording is the session's (tests/conftest.py: `coop demo`, the Quick start, with configs/ego.yaml).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from ego.scene.build import FORECASTS_TOPIC, HIDDEN, TF_TOPIC, VISIBLE, is_scene_topic
from ego.scene.schemas import message_schema
from shared import keys
from shared.programs import program_argv
from shared.recording import ChannelSchema, Recorder, read_records
from shared.wire import Header, Track, TrackBatch, encode

pytestmark = pytest.mark.slow

HERE = Path(__file__).resolve().parent
NPM_PACKAGES = ["@mcap/core@2.2", "@foxglove/schemas@2.1.0", "ajv@8", "fzstd@0.1.1"]


def coop(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*program_argv("coop"), *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def checker(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with the npm packages and tests/scene_check.js, installed once per session."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node and npm are needed to read recordings with @mcap/core and @foxglove/schemas")
    d = tmp_path_factory.mktemp("npm")
    (d / "package.json").write_text('{"private": true}\n')
    r = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--loglevel=error", *NPM_PACKAGES], cwd=d,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"npm install failed:\n{r.stdout}\n{r.stderr}"
    shutil.copy(HERE / "scene_check.js", d / "scene_check.js")
    return d


def node(checker: Path, *args: str) -> dict[str, Any]:
    r = subprocess.run(["node", "scene_check.js", *args], cwd=checker, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out: dict[str, Any] = json.loads(r.stdout)
    return out


def _without(obj: Any, keys_: tuple[str, ...] = ("description", "$comment")) -> Any:
    if isinstance(obj, dict):
        return {k: _without(v, keys_) for k, v in obj.items() if k not in keys_}
    if isinstance(obj, list):
        return [_without(v, keys_) for v in obj]
    return obj


def test_the_scene_schemas_are_foxglove_s_but_for_their_descriptions(checker: Path) -> None:
    published = node(checker, "schemas")
    for name in ("SceneUpdate", "FrameTransforms"):
        assert _without(message_schema(name)) == _without(published[name])
        assert message_schema(name)["title"] == published[name]["title"] == f"foxglove.{name}"


def test_every_message_of_a_demo_recording_validates(checker: Path, demo_recording: Path) -> None:
    out = node(checker, "validate", str(demo_recording))
    assert out["errors"] == [] and out["footer"]
    assert out["messages"] == len(list(read_records(demo_recording)))
    topics, channels = out["topics"], out["channels"]
    assert {TF_TOPIC, "/scene/cameras", "/scene/cam2_tracks", "/scene/fused_tracks", FORECASTS_TOPIC} <= set(topics)
    for topic, t in topics.items():
        assert t["validated"] == t["count"] > 0, topic
        ch = channels[topic]
        assert (ch["schemaEncoding"], ch["messageEncoding"]) == ("jsonschema", "json"), topic
        if is_scene_topic(topic):
            assert t["against"] == "@foxglove/schemas"
            assert ch["schema"] == ("foxglove.FrameTransforms" if topic == TF_TOPIC else "foxglove.SceneUpdate")
        else:
            assert t["against"] == "stored" and ch["schema"].startswith("coop."), topic
    forecasts = [json.loads(r.data) for r in read_records(demo_recording) if r.topic == FORECASTS_TOPIC]
    assert sum(len(m["entities"]) for m in forecasts) > 0  # there were forecasts to draw


def test_the_checker_refuses_a_bad_scene_message_and_a_bad_coop_message(checker: Path, tmp_path: Path) -> None:
    """The validation above can fail: an entity without `frame_locked`, a track batch whose track is not an
    object, each against the schema its channel names."""
    rec = Recorder(tmp_path, "bad", fsync=False)
    good = TrackBatch(Header("cam1", 0, 5, 0.0), [Track(1, np.zeros(3), np.zeros(3), None, True)])
    rec.write(keys.tracks("s", "cam1"), encode(good))
    rec.write(keys.tracks("s", "cam1"), encode(good).replace(b'"tracks":[{', b'"tracks":[7,{'))
    entity = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "ego_ground", "id": "x", "lifetime": {"sec": 0, "nsec": 0},
              "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [],
              "texts": [], "models": []}
    schema = ChannelSchema("foxglove.SceneUpdate", json.dumps(message_schema("SceneUpdate")).encode())
    rec.write("/scene/x", json.dumps({"deletions": [], "entities": [{**entity, "frame_locked": False}]}).encode(),
              schema=schema)
    rec.write("/scene/x", json.dumps({"deletions": [], "entities": [entity]}).encode(), schema=schema)
    rec.close()
    assert rec.path is not None
    out = node(checker, "validate", str(rec.path))
    assert sorted(e["topic"] for e in out["errors"]) == ["/scene/x", keys.tracks("s", "cam1")]
    assert out["topics"]["/scene/x"] == {"count": 2, "validated": 1, "against": "@foxglove/schemas"}
    assert out["topics"][keys.tracks("s", "cam1")]["validated"] == 1


def test_export_scene_of_the_demo_without_its_scene_equals_the_live_scene(demo_recording: Path, tmp_path: Path) -> None:
    live = [(r.topic, r.log_time_ns, r.data) for r in read_records(demo_recording) if is_scene_topic(r.topic)]
    stripped = Recorder(tmp_path, "stripped", fsync=False)
    for r in read_records(demo_recording):
        if not is_scene_topic(r.topic):
            stripped.write(r.topic, r.data, r.log_time_ns, r.publish_time_ns)
    stripped.close()
    assert stripped.path is not None
    out = tmp_path / "out.mcap"
    r = coop("export-scene", str(stripped.path), str(out))
    assert r.returncode == 0, r.stderr
    assert f"{len(live)} scene messages of ego ego1" in r.stdout
    assert [(x.topic, x.log_time_ns, x.data) for x in read_records(out) if is_scene_topic(x.topic)] == live


def test_scene_picture_draws_the_demo(demo_recording: Path, tmp_path: Path) -> None:
    png = tmp_path / "scene.png"
    r = coop("scene-picture", str(demo_recording), str(png), "--width", "600")
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] == 600
    # the fused tracks are drawn in their colours: seen (green) or hidden (orange) from the ego camera
    near = [np.all(np.abs(img.astype(int) - [int(c * 255) for c in rgb[::-1]]) <= 30, axis=2).sum()
            for rgb in (VISIBLE, HIDDEN)]
    assert sum(near) > 50, near
