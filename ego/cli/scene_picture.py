"""Draw one moment of a recording's Foxglove scene top-down to a PNG, as a 3-D viewer looking down shows it.

`coop scene-picture REC.mcap OUT.png` draws the first tick with the most forecasts among those with
pedestrians both seen by the ego camera and hidden from it (`--at SECONDS` after the first scene message
instead); a recording without scene channels is drawn from
the scene `coop export-scene` would build (`--config` as there).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

from ego.config import EgoConfig, load_ego_config
from ego.scene.build import FUSED_TOPIC, HIDDEN, VISIBLE, SceneSettings, agent_colour
from ego.scene.picture import busiest, draw_frame, legend, scene_frames
from shared.errors import CoopError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", metavar="REC.mcap", help="a recording with scene channels (recording.scene)")
    p.add_argument("output", metavar="OUT.png", help="the picture to write")
    p.add_argument("--at", type=float, default=None, help="seconds after the first scene message")
    p.add_argument("--width", type=int, default=900, help="image width in pixels (default 900)")
    p.add_argument("--bounds", type=float, nargs=4, default=None, metavar=("X0", "X1", "Y0", "Y1"),
                   help="metres of the ego ground plane to show (default: what is drawn)")
    p.add_argument("--config", default=None, help="the ego's YAML, for a recording without scene channels")


def _bgr(rgb: tuple[float, float, float]) -> tuple[int, int, int]:
    return int(rgb[2] * 255), int(rgb[1] * 255), int(rgb[0] * 255)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_ego_config(args.config) if args.config else EgoConfig()
        frames = scene_frames(Path(args.recording), SceneSettings(cfg.ground_pitch_down_deg, cfg.recording.frustum))
    except CoopError as exc:
        print(f"coop scene-picture: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"coop scene-picture: {args.recording}: cannot read ({exc.strerror})", file=sys.stderr)
        return 2
    if not frames:
        print(f"coop scene-picture: {args.recording}: no scene to draw", file=sys.stderr)
        return 2
    if args.at is None:
        frame = busiest(frames)
    else:
        t = frames[0].log_time_ns + args.at * 1e9
        frame = min(frames, key=lambda f: abs(f.log_time_ns - t))
    at = (frame.log_time_ns - frames[0].log_time_ns) / 1e9
    img = draw_frame(frame, args.width, tuple(args.bounds) if args.bounds else None)
    agents = sorted(t[len("/scene/"):-len("_tracks")] for t in frame.messages if t.endswith("_tracks")
                    and t not in (FUSED_TOPIC,))
    img = legend(img, [
        (f"{Path(args.recording).name} at +{at:.1f} s, seen from above; grid 1 m; frame ego_ground", (200, 200, 200)),
        ("fused track (big dot) and forecast: seen by the ego camera", _bgr(VISIBLE)),
        ("fused track and forecast: hidden from the ego camera, known from another camera", _bgr(HIDDEN)),
        ("per forecast step: the 1-sigma ellipse filled, the 2-sigma one outlined", (200, 200, 200)),
        *((f"{a}: its view (lines from its label) and its own tracks (small dots; arrows: 1 s at their velocity)",
           _bgr(agent_colour(a))) for a in agents),
    ])
    if not cv2.imwrite(args.output, img, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        print(f"coop scene-picture: cannot write {args.output}", file=sys.stderr)
        return 2
    print(f"{args.output}: the scene at +{at:.1f} s ({len(frame.forecasts())} forecasts), {img.shape[1]}x{img.shape[0]}")
    return 0
