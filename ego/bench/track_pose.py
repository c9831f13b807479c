"""Time per tick the ego spends on poses from co-observed pedestrians (ego/track_pose.py), beside the rest of
its tick (fusion and constant-velocity forecasts) as the baseline, on the same batches.

`coop bench-track-pose` or `python -m ego.bench.track_pose` [--recording LOG.mcap] [--agents N --tracks M --ticks T]`:

* a recording (default: tests/fixtures/pre-wire.mcap, a 45 s run of the demo site): the batches each of
  its live ticks used, through EgoPipeline with `pose_from_tracks` on and off;
* a synthetic site (`synthetic_batches`): N cameras that all see the same M pedestrians (the worst case for
  association: every pair co-observes every pedestrian), each in its own camera frame with 5 cm noise.

Prints the median, 95th percentile and largest ms per tick of the pose monitors, and of the tick without them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ego.config import EgoConfig, PoseFromTracksConfig
from ego.forecast.registry import make_forecaster
from ego.pipeline import EgoPipeline
from ego.pose_registry import registry_from_config
from ego.replay import load_recording, used_batches
from shared.errors import CoopError
from shared.geometry import euler_to_matrix
from shared.wire import Header, Track, TrackBatch

DEMO_RECORDING = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "pre-wire.mcap"


def synthetic_batches(agents: int, tracks: int, ticks: int, seed: int = 0, seen: dict[int, range] | None = None
                      ) -> tuple[list[str], list[dict[str, TrackBatch]], list[tuple[np.ndarray, np.ndarray]]]:
    """Camera names (the first is the ego's), per tick camera -> its batch, and each camera's true pose
    (R, t), X_c = R X_ego + t. Pedestrians walk (random accelerations, reflected at the edges) on a 12 m x
    12 m square 6-18 m in front of the ego camera, 1 m below it; camera c sees all of them (or those of
    `seen[c]`, pedestrian indices) from its own pose (yaw about the ego's vertical, offset up to 5 m)."""
    seen = seen or {}
    rng = np.random.default_rng(seed)
    names = [f"cam{i:03d}" for i in range(agents)]
    poses = [(np.eye(3), np.zeros(3))] + [
        (euler_to_matrix([0.0, float(rng.uniform(-180, 180)), 0.0]), rng.uniform(-5, 5, 3) * [1, 0, 1])
        for _ in range(agents - 1)
    ]
    ids = [rng.permutation(10_000)[:tracks] for _ in range(agents)]
    pos = np.c_[rng.uniform(-6, 6, tracks), np.full(tracks, 1.0), rng.uniform(6, 18, tracks)]
    vel = np.c_[rng.normal(0, 1, tracks), np.zeros(tracks), rng.normal(0, 1, tracks)]
    out = []
    cov = 0.05**2 * np.eye(3)
    for k in range(ticks):
        vel += np.c_[rng.normal(0, 0.2, tracks), np.zeros(tracks), rng.normal(0, 0.2, tracks)]
        pos += 0.4 * vel
        for axis, lo, hi in ((0, -6, 6), (2, 6, 18)):
            out_of = (pos[:, axis] < lo) | (pos[:, axis] > hi)
            vel[out_of, axis] *= -1
        tick = 1000 + k
        batches = {}
        for c, (R, t) in enumerate(poses):
            p = pos @ R.T + t + rng.normal(0, 0.05, pos.shape)
            batches[names[c]] = TrackBatch(Header(names[c], k, tick, 0.0), [
                Track(int(ids[c][j]), p[j], vel[j] @ R.T, cov, True) for j in seen.get(c, range(tracks))])
        out.append(batches)
    return names, out, poses


def recording_batches(path: Path, cfg: EgoConfig) -> list[tuple[int, dict[str, TrackBatch]]]:
    """(tick, agent -> batch) of every live tick of a recording, as the live ego used them."""
    batches, live, _ = load_recording(path, cfg)
    return [(fb.header.tick, used_batches(batches, fb)) for fb in live]


def time_ticks(cfg: EgoConfig, ticks: list[tuple[int, dict[str, TrackBatch]]]) -> tuple[list[float], list[float]]:
    """(ms of the pose monitors, ms of the rest of the tick) per tick, constant-velocity forecasts."""
    pipeline = EgoPipeline(cfg, make_forecaster("constant_velocity", None, 1, 1), registry_from_config(cfg))
    tracks_ms, rest_ms = [], []
    for tick, batches in ticks:
        t0 = time.perf_counter()
        r = pipeline.process_tick(tick, batches)
        total = (time.perf_counter() - t0) * 1e3
        tracks_ms.append(r.timings_ms.get("pose_tracks_ms", 0.0))
        rest_ms.append(total - tracks_ms[-1])
    return tracks_ms, rest_ms


def figures(ms: list[float]) -> str:
    q = statistics.quantiles(ms, n=20)[-1] if len(ms) > 1 else ms[0]
    return f"median {statistics.median(ms):7.2f}  p95 {q:7.2f}  max {max(ms):7.2f} ms"


def report(what: str, cfg: EgoConfig, ticks: list[tuple[int, dict[str, TrackBatch]]]) -> None:
    on, rest = time_ticks(cfg, ticks)
    _, off = time_ticks(replace(cfg, pose_from_tracks=PoseFromTracksConfig(enabled=False)), ticks)
    print(f"{what}: {len(ticks)} ticks")
    print(f"  pose monitors        : {figures(on)}")
    print(f"  rest of the tick (on): {figures(rest)}")
    print(f"  tick without monitors: {figures(off)}  (baseline)")


def run_bench(recording: Path, agents: int, tracks: int, ticks: int) -> int:
    """Both reports (the recording's, the synthetic site's); exit status 0, or 2 on bad input (message on
    stderr)."""
    if agents < 2 or tracks < 1 or ticks < 2:
        print(f"bench-track-pose: need --agents >= 2, --tracks >= 1, --ticks >= 2 (got {agents}, {tracks}, {ticks})",
              file=sys.stderr)
        return 2
    cfg = EgoConfig()
    try:
        ticks_of_recording = recording_batches(recording, cfg)
    except CoopError as exc:
        print(f"bench-track-pose: {exc}", file=sys.stderr)
        return 2
    report(f"demo site, {recording.name}", cfg, ticks_of_recording)
    names, batches, _ = synthetic_batches(agents, tracks, ticks)
    site = replace(cfg, camera=names[0], agents=names)
    report(f"synthetic site, {agents} cameras x {tracks} tracks", site,
           [(b[names[0]].header.tick, b) for b in batches])
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ego.bench.track_pose", description=__doc__.splitlines()[0])
    p.add_argument("--recording", type=Path, default=DEMO_RECORDING, help="a recording of the demo site's ego1")
    p.add_argument("--agents", type=int, default=20, help="cameras of the synthetic site (default 20)")
    p.add_argument("--tracks", type=int, default=20, help="pedestrians every camera sees (default 20)")
    p.add_argument("--ticks", type=int, default=150, help="ticks of the synthetic site (default 150, 60 s)")
    args = p.parse_args(argv)
    return run_bench(args.recording, args.agents, args.tracks, args.ticks)


if __name__ == "__main__":
    raise SystemExit(main())
