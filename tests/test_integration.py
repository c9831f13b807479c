"""End to end: two simulated agents and the ego as real processes on loopback, judged on the MCAP record."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import breakup_chunk, make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader

from agent.sim.simulator import pedestrian_positions, visible
from shared import keys
from shared.bus import free_loopback_port, open_session
from shared.config import DEMO_SCENARIO, BusConfig
from shared.geometry import camera_to_ground
from shared.recording import read_records
from shared.scenario import load_scenario, world_to_camera
from shared.timegrid import OBS_STEPS, STEP_S
from shared.wire import ForecastBatch, Health, PoseEstimate, TrackBatch, decode
from tests.daemons import ROOT, Site, health_when, replay_forecasts

pytestmark = pytest.mark.slow


@dataclass
class DemoRun:
    site: Site
    path: Path  # the ego's recording
    poses_replies: list[PoseEstimate]  # what the poses queryable answered, before the refresh of cam1
    poses_raw: list[bytes]  # ... as they came
    each_replies: dict[str, bytes]  # reply key -> encoded pose, of a poses/* query with default consolidation
    refreshed_health: Health  # the ego's health once the refreshed pose of cam1 was accepted
    ignored_health: Health  # ... and after a refresh of its own camera and of one not configured


BATCHES = 120  # per agent: 48 s of simulated time (16 s at speed 3)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> DemoRun:
    """The demo site (speed 3) until the ego has taken BATCHES batches of each agent. On the way, once cam1's
    pose is recovered from the agents' features, the ego is asked `refresh?camera=cam1`."""
    site = Site(free_loopback_port(), tmp_path_factory.mktemp("demo"), speed=3.0)
    try:
        site.start_ego()
        site.start_agent("cam1")
        site.start_agent("cam2")
        with open_session(BusConfig(connect=[site.endpoint])) as s:
            def counted(name: str, at_least: int, timeout: float) -> Health:
                h = health_when(s, lambda h: h.counters.get(name, 0) >= at_least, timeout)
                assert h is not None, site.log("ego")[-3000:]
                return h

            counted("pose_accepted_cam1", 1, 60.0)
            raw = [r.ok.payload.to_bytes() for r in s.get(keys.poses("demo", "ego1"), timeout=5.0,
                                                          consolidation=zenoh.ConsolidationMode.NONE)
                   if r.ok is not None]
            replies = [decode(b, PoseEstimate) for b in raw]
            each = {str(r.ok.key_expr): r.ok.payload.to_bytes()
                    for r in s.get(keys.pose_of("demo", "ego1", "*"), timeout=5.0) if r.ok is not None}
            asked = [r.ok.payload.to_bytes() for r in s.get(keys.refresh("demo", "ego1") + "?camera=cam1",
                                                              timeout=5.0) if r.ok is not None]
            assert asked == [b"queued cam1"], asked
            refreshed = counted("pose_accepted_cam1", 2, 30.0)
            for cam in ("cam2", "cam9"):  # the ego's own camera, a camera not configured: nothing to do
                list(s.get(keys.refresh("demo", "ego1") + f"?camera={cam}", timeout=5.0))
            ignored = counted("tracks_accepted", 2 * BATCHES, 90.0)
    finally:
        codes = site.stop()
    assert codes == {"ego": 0, "cam1": 0, "cam2": 0}, {k: site.log(k)[-2000:] for k in codes}
    (path,) = site.recordings()
    return DemoRun(site, path, replies, raw, each, refreshed, ignored)


def load(path: Path) -> tuple[dict[str, list[TrackBatch]], list[ForecastBatch]]:
    tracks: dict[str, list[TrackBatch]] = {}
    forecasts = []
    for r in read_records(path):
        if r.topic.endswith("/tracks"):
            b = decode(r.data, TrackBatch)
            tracks.setdefault(b.header.sender, []).append(b)
        elif r.topic.endswith("/forecasts"):
            forecasts.append(decode(r.data, ForecastBatch))
    return tracks, forecasts


def test_tracks_from_both_agents_and_forecasts_every_tick(demo_run: DemoRun) -> None:
    path = demo_run.path
    tracks, forecasts = load(path)
    assert set(tracks) == {"cam1", "cam2"}
    for cam, batches in tracks.items():
        ticks = [b.header.tick for b in batches]
        assert len(ticks) > 80 and ticks == list(range(ticks[0], ticks[0] + len(ticks))), cam
        assert sum(len(b.tracks) for b in batches) > 100
    fticks = [f.header.tick for f in forecasts]
    assert fticks == list(range(fticks[0], fticks[0] + len(fticks)))  # no tick without a ForecastBatch
    assert sum(len(f.forecasts) for f in forecasts) > 150


def test_hidden_pedestrian_is_forecast_from_the_other_camera(demo_run: DemoRun) -> None:
    """While walker 2 is behind the wall for the ego (cam2), the ego still forecasts it from cam1, and its
    transformed positions match the simulator's truth.

    Which ticks count: those at which cam1's recorded batch holds a track updated near walker 2 while the ego's
    camera cannot see it, a track cam1 has reported for the 8 ticks a forecast needs, since the ego knew its pose,
    in batches that reached the ego in time. A loaded machine costs ticks on both sides: an agent short of CPU
    skips frames and so reports the walker less often, and a batch that comes late is not fused. At (nearly)
    every tick left the ego must forecast the walker, fresh from that tick's batch.

    Tolerance: cam1 sees walker 2 at 6-12 m, where its depth noise (0.01 + 0.0015 z^2) is 0.06-0.23 m
    (1 sigma), mostly along cam1's ray; the Kalman filter averages over about 4 frames, halving it. The pose is
    recovered from the rendered views (0.1-0.3 deg, under 1 cm here), which adds at most 0.06 m at 12 m. So
    the median error should stay under 0.15 m and the 95th percentile under 0.4 m.
    """
    site, path = demo_run.site, demo_run.path
    tracks, forecasts = load(path)
    sc = load_scenario(DEMO_SCENARIO)
    ego_cam, cam1 = sc.camera("cam2"), sc.camera("cam1")

    def walker2(tick: int) -> np.ndarray:
        xy = pedestrian_positions(sc, tick * STEP_S - site.epoch)[2]
        return np.array([xy[0], xy[1], sc.target_height_m])

    # from the first tick the ego could place cam1's tracks (it then knew cam1's pose); ForecastBatch.inputs
    # says which agents' batches each tick used
    first = min(fb.header.tick for fb in forecasts if any("cam1" in f.sources for f in fb.forecasts))
    ids = {b.header.tick: {t.id for t in b.tracks} for b in tracks["cam1"]}
    used = {fb.header.tick: {a for a, _ in fb.inputs} for fb in forecasts}
    reported = set()
    for b in tracks["cam1"]:
        k = b.header.tick
        if k - OBS_STEPS + 1 < first or visible(sc, ego_cam, walker2(k)):
            continue
        at = world_to_camera(cam1, walker2(k)[None])[0]
        if any(t.visible and np.linalg.norm(t.p - at) < 0.5
               and all(t.id in ids.get(j, ()) and "cam1" in used.get(j, ()) for j in range(k - OBS_STEPS + 1, k + 1))
               for t in b.tracks):
            reported.add(k)
    errors = {}
    for fb in forecasts:
        for f in fb.forecasts:
            if f.ego_sees or f.sources != ["cam1"] or f.age_s > 0 or f.obs_tick not in reported:
                continue
            truth = pedestrian_positions(sc, f.obs_tick * STEP_S - site.epoch)
            world = np.array([[xy[0], xy[1], sc.target_height_m] for xy in truth.values()])
            d = np.linalg.norm(camera_to_ground(world_to_camera(ego_cam, world)) - f.state[:2], axis=1)
            if list(truth)[int(np.argmin(d))] == 2:
                errors[f.obs_tick] = float(d.min())
    assert len(reported) >= 15, f"cam1 reported the hidden walker at only {len(reported)} ticks"
    assert len(errors) >= 0.9 * len(reported), f"forecast at {len(errors)} of the {len(reported)} ticks cam1 reported it"
    e = list(errors.values())
    assert np.median(e) < 0.15 and np.percentile(e, 95) < 0.4, (np.median(e), np.percentile(e, 95))


def test_pose_of_cam1_is_recovered_from_features(demo_run: DemoRun) -> None:
    from ego.pose.metrics import rotation_error_deg
    from shared.scenario import relative_pose
    from shared.wire import PoseEstimate

    path = demo_run.path
    poses = [decode(r.data, PoseEstimate) for r in read_records(path) if r.topic.endswith("/poses")]
    cam1 = [p for p in poses if p.camera == "cam1"]
    assert cam1 and cam1[-1].source == "estimated"
    sc = load_scenario(DEMO_SCENARIO)
    R, t = relative_pose(sc.camera("cam2"), sc.camera("cam1"))
    assert rotation_error_deg(cam1[-1].R, R) < 0.5 and np.linalg.norm(cam1[-1].t - t) < 0.05


def test_poses_queryable_answers_and_refresh_estimates_again(demo_run: DemoRun) -> None:
    """README: a query on coop/<site>/ego/<ego>/poses returns the current poses (with ConsolidationMode.NONE;
    one on poses/* returns each on its own key, for any client); one on
    coop/<site>/ego/<ego>/refresh?camera=cam1 asks for cam1 to be estimated again. Refreshing the ego's own
    camera or one not configured asks for nothing."""
    replies = {p.camera: p for p in demo_run.poses_replies}
    assert set(replies) == {"cam1", "cam2"} and replies["cam1"].source == "estimated", replies
    # poses/* with Zenoh's default consolidation: every pose, each on its camera's own key
    each = demo_run.each_replies
    assert sorted(each.values()) == sorted(demo_run.poses_raw), each
    assert {k: decode(b, PoseEstimate).camera for k, b in each.items()} == {
        keys.pose_of("demo", "ego1", c): c for c in replies}
    assert all(p.reference == "cam2" for p in replies.values())
    c = demo_run.refreshed_health.counters
    assert c["pose_accepted_cam1"] == 2 and not [k for k in c if k.startswith("pose_refused")], c
    c = demo_run.ignored_health.counters  # long after the refresh?camera=cam2 and ?camera=cam9
    assert c["pose_accepted_cam1"] == 2, c
    assert not [k for k in c if k.startswith("pose_") and k != "pose_accepted_cam1"], c
    # the refreshed estimate was published (and so recorded) as a second pose of cam1, a later one
    poses = [decode(r.data, PoseEstimate) for r in read_records(demo_run.path) if r.topic.endswith("/poses")]
    cam1 = [p for p in poses if p.camera == "cam1" and p.source == "estimated"]
    assert len(cam1) == 2 and cam1[0].header.tick < cam1[1].header.tick, [p.header for p in cam1]


def test_replay_reproduces_live_forecasts(demo_run: DemoRun, tmp_path: Path) -> None:
    path = demo_run.path
    # the bytes as recorded, live and replayed, every field but the header's sent_at (the wall clock)
    live, replayed = replay_forecasts(path, tmp_path / "replayed.mcap", timeout=120)
    assert len(live) > 80 and sum(b'"gid"' in x for x in live) > 40
    first_diff = next((i for i, (a, b) in enumerate(zip(live, replayed)) if a != b), None)
    assert first_diff is None, (live[first_diff][:300], replayed[first_diff][:300])  # type: ignore[index]
    assert len(replayed) == len(live)


def test_inspect_reports_topics(demo_run: DemoRun) -> None:
    path = demo_run.path
    r = subprocess.run([sys.executable, "-m", "shared.cli", "inspect", str(path), "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    import json

    s = json.loads(r.stdout)
    assert not s["truncated"]
    assert s["topics"]["coop/demo/cam1/tracks"]["schema"] == "coop.TrackBatch"
    assert s["topics"]["coop/demo/ego/ego1/forecasts"]["gaps"] == []


def _messages_per_chunk(path: Path) -> tuple[list[int], list[int]]:
    """(end offset, message count) of every chunk of an intact MCAP file, in file order."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    ends = [c.chunk_start_offset + c.chunk_length for c in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)]
    with open(path, "rb") as f:
        counts = [sum(isinstance(r, Message) for r in breakup_chunk(rec))
                  for rec in StreamReader(f, emit_chunks=True).records if isinstance(rec, Chunk)]
    return ends, counts


def test_inspect_on_a_truncated_file_reads_every_intact_chunk(demo_run: DemoRun, tmp_path: Path) -> None:
    """README: a file cut short (a SIGKILL, a full disk) is read up to its last intact chunk, and `coop inspect`
    says where it was truncated. Cut at the end of a chunk, one byte before it, and inside the next chunk."""
    data = demo_run.path.read_bytes()
    full = [(r.topic, r.data) for r in read_records(demo_run.path)]
    ends, counts = _messages_per_chunk(demo_run.path)
    assert len(ends) >= 6 and sum(counts) == len(full)
    k = len(ends) // 2
    for cut, intact in ((ends[k], k + 1), (ends[k] - 1, k), ((ends[k] + ends[k + 1]) // 2, k + 1), (8, 0)):
        cut_file = tmp_path / f"cut-{cut}.mcap"
        cut_file.write_bytes(data[:cut])
        n = sum(counts[:intact])
        assert [(r.topic, r.data) for r in read_records(cut_file, recover=True)] == full[:n], (cut, intact)
        with pytest.raises(Exception):  # noqa: B017 - a strict reader refuses the torn file
            list(read_records(cut_file))
    cut_file = tmp_path / f"cut-{ends[k] - 1}.mcap"
    r = subprocess.run([sys.executable, "-m", "shared.cli", "inspect", str(cut_file), "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["truncated"] and s["messages"] == sum(counts[:k])
    assert sum(t["count"] for t in s["topics"].values()) == sum(counts[:k])
    r = subprocess.run([sys.executable, "-m", "shared.cli", "inspect", str(cut_file)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and f"(truncated at offset {s['truncated']}: every intact chunk read)" in r.stdout.splitlines()[0]
    # a file that is not an MCAP recording at all is refused, not reported as truncated
    (tmp_path / "notes.mcap").write_text("not a recording\n")
    r = subprocess.run([sys.executable, "-m", "shared.cli", "inspect", str(tmp_path / "notes.mcap")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "notes.mcap: not an MCAP file" in r.stderr and "Traceback" not in r.stderr


def test_agent_without_ego_keeps_running(free_port: Callable[[], int], tmp_path: Path) -> None:
    """An agent whose ego is not there yet does not crash; it exits cleanly on SIGTERM."""
    site = Site(free_port(), tmp_path)
    site.start_agent("cam1")
    time.sleep(3.0)
    assert site.procs["cam1"].poll() is None, site.log("cam1")
    assert site.stop()["cam1"] == 0


def test_coop_replay_feeds_a_fresh_ego(demo_run: DemoRun, free_port: Callable[[], int], tmp_path: Path) -> None:
    """`coop replay` republishes a recording's agent traffic (retimed to now) into a new ego, which forecasts it.
    The new ego runs on the first one's pose registry state, as when an incident is replayed on its node."""
    live_site, path = demo_run.site, demo_run.path
    site = Site(free_port(), tmp_path, speed=3.0)
    site.start_ego("--state-dir", str(live_site.record_dir / "state"))
    time.sleep(1.5)
    clock = ["--clock-speed", "3", "--clock-epoch", repr(site.epoch)]
    r = subprocess.run([sys.executable, "-m", "shared.cli", "replay", str(path), "--connect", site.endpoint, *clock],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert site.stop()["ego"] == 0
    (rec,) = site.recordings()
    tracks, forecasts = load(rec)
    original, _ = load(path)
    n_orig = sum(len(v) for v in original.values())
    assert sum(len(v) for v in tracks.values()) == n_orig  # every batch arrived and was recorded
    _, live = load(path)
    # the fresh ego forecasts the replayed pedestrians about as often as the live one did
    assert sum(len(f.forecasts) for f in forecasts) > 0.8 * sum(len(f.forecasts) for f in live)
