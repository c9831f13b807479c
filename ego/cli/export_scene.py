"""Add the Foxglove scene channels to a recording: cameras, tracks, fused tracks and forecasts in 3-D.

`coop export-scene IN.mcap OUT.mcap` writes OUT with every coop message of IN, byte for byte, and the scene
channels built from them as the live ego builds them with `recording.scene: true` (scene channels already in
IN are built again); `--scene-only` writes the scene alone. `--config` takes the ego's YAML for its ground
pitch and the frustum drawn per camera (default: the built-in ego's).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ego.config import EgoConfig, load_ego_config
from ego.scene.build import SceneSettings
from ego.scene.export import export_scene
from shared.errors import CoopError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="IN.mcap", help="a recording (a torn tail after a crash is tolerated)")
    p.add_argument("output", metavar="OUT.mcap", help="where the recording with its scene goes")
    p.add_argument("--scene-only", action="store_true", help="write the scene channels alone")
    p.add_argument("--config", default=None, help="the ego's YAML (ground pitch, recording.frustum)")
    p.add_argument("--site", default=None, help="the site, when the file holds several")
    p.add_argument("--ego", default=None, help="the ego whose view to draw, when the file holds several")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_ego_config(args.config) if args.config else EgoConfig()
        settings = SceneSettings(cfg.ground_pitch_down_deg, cfg.recording.frustum)
        s = export_scene(Path(args.input), Path(args.output), settings, args.site, args.ego, args.scene_only)
    except CoopError as exc:
        print(f"coop export-scene: {exc}", file=sys.stderr)
        return 2
    print(f"{args.output}: {s.scene} scene messages of ego {s.ego} (site {s.site})"
          + ("" if args.scene_only else f" beside {s.copied} messages copied")
          + ("; the input was truncated: read up to its last intact chunk" if s.truncated else ""))
    return 0
