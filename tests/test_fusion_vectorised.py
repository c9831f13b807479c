"""The vectorised fusion (ego/fusion.py) gives exactly what the per-observation one did
(ego/bench/fusion_reference.py, commit 1e4deec): the same global ids, histories, links and due windows, figure
for figure, at every tick. On recorded sites (the demo, replayed through the ego pipeline twice, once with the
reference fusion in it) and on large synthetic ones (ego/bench/fusion.py: overlapping cameras with noise,
crossings, coasting, id swaps, cameras dropping out and back, lost ticks)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from ego.bench.fusion import SiteSpec, camera_names, synthetic_site
from ego.bench.fusion_reference import TrackFusion as ReferenceFusion
from ego.config import FusionConfig
from ego.daemon import build_config, parse_args
from ego.forecast.registry import make_forecaster
from ego.fusion import TrackFusion, consistency_chi2
from ego.pipeline import EgoPipeline
from ego.pose_registry import PoseEntry, registry_from_config
from ego.replay import load_recording, used_batches
from shared.timegrid import OBS_STEPS
from shared.wire import TrackBatch

ROOT = Path(__file__).resolve().parent.parent
PRE_WIRE = ROOT / "tests" / "fixtures" / "pre-wire.mcap"


def state(f: TrackFusion | ReferenceFusion) -> tuple[Any, ...]:
    """Everything the fusion keeps that a caller can see, as plain values (floats compared exactly)."""
    tracks = [
        (g, t.gid, t.last_tick, [
            (k, s.position.tolist(), s.velocity.tolist(), s.cov.tolist(), s.agent, bool(s.visible), s.sources,
             s.ego_sees) for k, s in t.history.items()])
        for g, t in f.tracks.items()
    ]
    return tracks, sorted(f.links.items()), f._next_gid


def due(f: TrackFusion | ReferenceFusion, tick: int, obs_steps: int = OBS_STEPS, max_gap: int = 2) -> list[Any]:
    return [(tr.gid, arr.dtype, arr.shape, arr.tolist()) for tr, arr in f.due(tick, obs_steps, max_gap)]


def assert_same(vec: TrackFusion, ref: ReferenceFusion, tick: int) -> None:
    assert state(vec) == state(ref), f"tick {tick}"
    assert due(vec, tick) == due(ref, tick), f"tick {tick}"


def replay_both(recording: Path) -> tuple[int, int, int]:
    """Replay a recording as `ego.replay.replay_file` does (the live ego's ticks and batches, its poses
    applied when it applied them) through two pipelines, one with the reference fusion; compare after every
    tick. Returns (ticks, ticks with a due window, most cameras in one fused sample)."""
    cfg = build_config(parse_args([]))
    # the reference predates the smoothed window (fusion.window: kalman): both pipelines build plain windows
    cfg = replace(cfg, fusion=replace(cfg.fusion, window="backward_difference"))
    batches, live, poses = load_recording(recording, cfg)
    registry = registry_from_config(cfg)
    pending = sorted((p for p in poses if p.camera != cfg.camera), key=lambda p: (p.header.tick, p.header.seq))
    vec, ref = (EgoPipeline(cfg, make_forecaster("constant_velocity", None, 1, 1), registry) for _ in range(2))
    ref.fusion = ReferenceFusion(cfg.camera, cfg.fusion.gate_m, vec.fusion.max_age_ticks,  # type: ignore[assignment]
                                 consistency_chi2=vec.fusion.consistency_chi2)
    if live:
        plan = [(fb.header.tick, used_batches(batches, fb)) for fb in live]
    else:
        by_tick: dict[int, dict[str, TrackBatch]] = {}
        for (agent, _, tick), b in batches.items():
            by_tick.setdefault(tick, {}).setdefault(agent, b)
        plan = [(tick, dict(sorted(b.items()))) for tick, b in sorted(by_tick.items())]
    with_due = widest = 0
    for tick, tick_batches in plan:
        while pending and pending[0].header.tick < tick:
            p = pending.pop(0)
            registry.set(p.camera, PoseEntry(p.R, p.t, p.source, p.rot_std_deg, p.trans_std_m, p.inliers, p.residual),
                         persist=False)
        vec.process_tick(tick, tick_batches)
        ref.process_tick(tick, tick_batches)
        assert_same(vec.fusion, ref.fusion, tick)  # type: ignore[arg-type]
        with_due += bool(vec.fusion.due(tick, OBS_STEPS))
        widest = max([widest, *(len(t.history[t.last_tick].sources) for t in vec.fusion.tracks.values())])
    return len(plan), with_due, widest


def test_replay_of_a_demo_recording_fuses_exactly_as_before(demo_recording: Path) -> None:
    ticks, with_due, widest = replay_both(demo_recording)
    assert ticks > 40 and with_due > 10 and widest == 2  # both cameras in one track: the overlap was fused


def test_replay_of_the_pre_wire_recording_fuses_exactly_as_before() -> None:
    ticks, with_due, widest = replay_both(PRE_WIRE)
    assert ticks > 60 and with_due > 30 and widest == 2


def run_both(spec: SiteSpec, ticks: int, seed: int, gate_m: float = 1.0, max_age_ticks: int = 5,
             keep_ticks: int = 8, consistency_chi2: float = math.inf) -> tuple[int, int]:
    """Step both over a synthetic site, comparing at every tick (and due windows of other lengths and gaps
    at some). Returns (global tracks made, ticks at which some track's window had a hole filled)."""
    ego = camera_names(spec.agents)[spec.ego]
    vec = TrackFusion(ego, gate_m, max_age_ticks, keep_ticks, consistency_chi2=consistency_chi2)
    ref = ReferenceFusion(ego, gate_m, max_age_ticks, keep_ticks, consistency_chi2=consistency_chi2)
    filled = 0
    for tick, obs in enumerate(synthetic_site(spec, ticks, seed)):
        vec.step(tick, obs)
        ref.step(tick, obs)
        assert_same(vec, ref, tick)
        if tick % 7 == 0:
            for obs_steps, max_gap in ((1, 0), (4, 1), (12, 3)):
                assert due(vec, tick + 1, obs_steps, max_gap) == due(ref, tick + 1, obs_steps, max_gap)
        filled += any(k not in t.history for t, _ in vec.due(tick, OBS_STEPS)
                      for k in range(t.last_tick - OBS_STEPS + 1, t.last_tick + 1))
    return vec._next_gid - 1, filled


def test_a_large_site_fuses_exactly_as_before() -> None:
    gids, filled = run_both(SiteSpec(50, 20), ticks=60, seed=1)
    assert gids > 500 and filled > 0  # 50 cameras x 20 tracks, two cameras per walker


@pytest.mark.parametrize("seed", [2, 3])
def test_a_site_full_of_swaps_drop_outs_and_lost_ticks_fuses_exactly_as_before(seed: int) -> None:
    spec = SiteSpec(12, 20, ego=5, swap_p=0.1, coast_p=0.25, leave_p=0.03, dropout_p=0.05, lost_tick_p=0.08)
    gids, filled = run_both(spec, ticks=300, seed=seed, gate_m=1.5, max_age_ticks=3, keep_ticks=6)
    assert gids > 500 and filled > 20


@pytest.mark.parametrize("seed", [2, 3])
def test_with_the_consistency_test_on_a_site_full_of_swaps_fuses_as_the_reference_does(seed: int) -> None:
    # the shipped default (fusion.consistency_probability 0.9999) on the swap site above, and a strict one
    # under which far more sightings are refused: both implementations make the same tracks tick for tick
    spec = SiteSpec(12, 20, ego=5, swap_p=0.1, coast_p=0.25, leave_p=0.03, dropout_p=0.05, lost_tick_p=0.08)
    made = {}
    for p in (1.0, FusionConfig().consistency_probability, 0.6):
        made[p], _ = run_both(spec, ticks=300, seed=seed, gate_m=1.5, max_age_ticks=3, keep_ticks=6,
                              consistency_chi2=consistency_chi2(p))
    assert made[1.0] < made[0.6]  # the test refused sightings: more tracks were born


def test_noiseless_cameras_tie_everywhere_and_still_fuse_exactly_as_before() -> None:
    # every camera sees a walker at exactly the same place with covariances of a few traces: distances and
    # ranks tie, the Hungarian assignment meets equal costs
    spec = SiteSpec(20, 20, ego=0, noise_m=0.0, swap_p=0.05, leave_p=0.03, dropout_p=0.02)
    gids, _ = run_both(spec, ticks=150, seed=4, gate_m=3.0)
    assert gids > 200
