"""Offline simulation of every camera of a scenario: the records `coop simulate` writes to an MCAP file.

Each camera runs the simulated detector (`agent.sim.simulator.detect`) through the same `AgentPipeline` the
daemon runs (Kalman tracker, 0.4 s grid), as fast as the CPU allows instead of on a clock. Per camera the
records are, on the keys of the wire protocol:

* `coop/<site>/<cam>/tracks`: one `coop.TrackBatch` per grid tick (JSON, camera frame);
* `coop/<site>/<cam>/features`: ORB features messages (binary, `shared.wire.features` wire format) of the
  camera's rendered view of the static scene, with z-depth at the keypoints, for the pose registry: one at
  t = 0 and one every `features_every_s` after, each from a fresh frame (fresh image and depth noise);
* `coop/<site>/<cam>/truth`: per grid tick, the ground truth (`truth_message`, a `coop.SimTruth`): every pedestrian
  present, in this camera's OpenCV frame (m), whether it is in the camera's field of view and range, and
  whether the camera can see it (in view, no wall in between, not hidden by an occlusion window); plus the
  true relative pose of every other camera, X_other = R X_this + t.

Time: the simulated clock starts at the epoch 0, so scenario time t is also the time since the epoch and
grid tick k is scenario time 0.4 k s. Log times of the records are those simulated times (ns), so a
recording is the same byte for byte for the same scenario, duration and seed, except for the `sent_at`
wall-clock field of the track batches (latency bookkeeping only).

Occlusion windows (`Occlusion`) hide pedestrians from one camera during an interval measured from each
pedestrian's appearance (first annotation of an ETH/UCY pedestrian; walkers are present from t = 0), the
way a passing vehicle would: the camera's detector does not report them then.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from agent.config import TrackerConfig
from agent.pipeline import AgentPipeline
from agent.sim.render import render
from agent.sim.simulator import (
    ETH_ID_BASE,
    EthUcyTracks,
    detect,
    detection_covariance,
    line_of_sight,
    pedestrian_positions,
    project,
)
from agent.sim.sources import SimulatedSource
from shared import keys
from shared.errors import ConfigError
from shared.features import DEFAULT_N_FEATURES, extract_features
from shared.recording import Recorder
from shared.scenario import Scenario, SimCamera, relative_pose, world_to_camera
from shared.timegrid import time_of
from shared.wire import Features, Intrinsics, SimTruth, TruthPedestrian, encode, encode_features


@dataclass(frozen=True)
class Occlusion:
    """Camera `camera` cannot see any pedestrian from `start_s` to `end_s` (seconds since it appeared)."""

    camera: str
    start_s: float
    end_s: float

    @classmethod
    def parse(cls, text: str) -> Occlusion:
        """'CAMERA:START:END' (seconds since each pedestrian appears; END may be 'inf')."""
        parts = text.split(":")
        try:
            if len(parts) != 3:
                raise ValueError
            start, end = float(parts[1]), float(parts[2])
        except ValueError:
            raise ConfigError(f"--occlusion {text!r}: expected CAMERA:START:END in seconds, e.g. cam2:1:3") from None
        if not (math.isfinite(start) and start >= 0.0 and end > start):
            raise ConfigError(f"--occlusion {text!r}: expected 0 <= START < END, got {start} and {end}")
        return cls(parts[0], start, end)

    def hides(self, since_appearance_s: float) -> bool:
        return self.start_s <= since_appearance_s < self.end_s


def appearance_times(scenario: Scenario, eth: EthUcyTracks | None) -> dict[int, float]:
    """Ground-truth id -> scenario time (s) at which the pedestrian appears (walkers: 0)."""
    out = {i: 0.0 for i in range(len(scenario.walkers))}
    if eth is not None:
        out.update({ETH_ID_BASE + pid: float(ts[0]) for pid, ts in zip(eth.ids, eth.times)})
    return out


def in_view(cam: SimCamera, X_cam: np.ndarray) -> bool:
    """In front of the camera, within its range and inside its image (walls not considered)."""
    if X_cam[2] <= 0.1 or float(np.linalg.norm(X_cam)) > cam.max_range_m:
        return False
    u, v = project(cam, X_cam)[0]
    k = cam.intrinsics
    return bool(0 <= u < k.width and 0 <= v < k.height)


def noisy_depth(cam: SimCamera, depth: np.ndarray, seed: int, correlation_px: float = 3.0) -> np.ndarray:
    """A rendered z-depth image (m) as the camera's depth sensor reports it: Gaussian noise of the camera's
    sigma_z = a + b z^2, spatially correlated over about `correlation_px` pixels (a stereo or structured-
    light sensor matches windows, so neighbouring pixels share their error); 0 stays 0 (nothing was hit)."""
    rng = np.random.default_rng(seed)
    z = depth.astype(np.float64)
    blurred = np.asarray(cv2.GaussianBlur(rng.normal(0.0, 1.0, z.shape), (0, 0), correlation_px), dtype=np.float64)
    field = blurred / max(float(blurred.std()), 1e-12)
    out = z + field * (cam.depth_noise_a + cam.depth_noise_b * z * z)
    out[(z <= 0) | (out <= 0)] = 0.0
    return out.astype(np.float32)


IMAGE_NOISE = 2.0  # grey levels, as `agent.sim.render.render` adds


def camera_features(scenario: Scenario, cam: SimCamera, seed: int, depth_noise: bool = True, seq: int = 0,
                    stamp: float = 0.0, view: tuple[np.ndarray, np.ndarray] | None = None,
                    n_features: int = DEFAULT_N_FEATURES) -> Features:
    """ORB features with depth of the camera's rendered view of the static scene (sender = camera name);
    `seed` draws the image and depth noise of this frame. `view`: the noise-free (image, depth) of
    `render(scenario, cam, None, noise_seed=None)`, to render the static scene once for many frames."""
    image, depth = view if view is not None else render(scenario, cam, None, noise_seed=None)[:2]
    noisy = image.astype(np.float64) + np.random.default_rng(seed).normal(0.0, IMAGE_NOISE, image.shape)
    image = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    if depth_noise:
        depth = noisy_depth(cam, depth, seed + 1)
    k = cam.intrinsics
    return extract_features(image, Intrinsics(k.fx, k.fy, k.cx, k.cy), depth, n_features=n_features, sender=cam.name,
                            seq=seq, stamp=stamp)


def truth_message(
    scenario: Scenario, cam: SimCamera, tick: int, t: float, eth: EthUcyTracks | None,
    appear: dict[int, float], occlusions: list[Occlusion],
) -> SimTruth:
    """The ground truth of camera `cam` at grid tick `tick` (scenario time t, s).

    `pedestrians`: id, p (3,) in the camera's OpenCV frame (m, the tracked point at target height),
    since_appear_s, in_view, visible. `poses`: other camera -> (R (3, 3), t (3,) m) with
    X_other = R X_this + t. Cameras with a `turn` are taken as they are at t.
    """
    cam = cam.at(t)
    rows = []
    for pid, xy in sorted(pedestrian_positions(scenario, t, eth).items()):
        world = np.array([xy[0], xy[1], scenario.target_height_m])
        X = world_to_camera(cam, world[None])[0]
        since = t - appear.get(pid, 0.0)
        seen = in_view(cam, X)
        visible = seen and line_of_sight(scenario, cam, world[:2]) and not any(
            o.camera == cam.name and o.hides(since) for o in occlusions
        )
        rows.append(TruthPedestrian(int(pid), X, since, bool(seen), bool(visible)))
    poses = {other.name: relative_pose(cam, other.at(t)) for other in scenario.cameras if other.name != cam.name}
    return SimTruth(cam.name, tick, t, rows, poses)


def simulate_camera(
    scenario: Scenario, camera: str, duration_s: float, seed: int, occlusions: list[Occlusion],
    tracker: TrackerConfig, publish_coasting_s: float = 0.8, depth_noise: bool = True, features_every_s: float = 10.0,
) -> Iterator[tuple[int, str, bytes]]:
    """(log time ns, key, payload) records of one camera over [0, duration_s], in time order. Features are
    recorded at t = 0 and every `features_every_s` after (a fresh frame, so fresh sensor noise, each time: what
    a registry that asks again after a refused pose would get)."""
    source = SimulatedSource(scenario, camera, seed, epoch=0.0)
    cam = source.cam
    eth = source.eth
    appear = appearance_times(scenario, eth)
    site = scenario.site
    mine = [o for o in occlusions if o.camera == camera]
    feature_seed = 10_000 * seed + 100 * sum(map(ord, camera))
    n_features = int(math.floor(duration_s / features_every_s + 1e-9)) + 1 if features_every_s > 0 else 1
    image, depth, _ = render(scenario, cam, None, noise_seed=None)
    for k in range(n_features):
        t_f = k * features_every_s
        f = camera_features(scenario, cam, feature_seed + 2 * k, depth_noise, seq=k, stamp=t_f, view=(image, depth))
        yield int(round(t_f * 1e9)), keys.features(site, camera), encode_features(f)
    pipeline = AgentPipeline(camera, tracker, publish_coasting_s, first_tick=0)
    n_frames = int(math.floor(duration_s * cam.fps + 1e-9)) + 1
    for i in range(n_frames):
        t = i / cam.fps
        cam_t = cam.at(t)  # turned from its `turn` on
        dets = detect(scenario, cam_t, t, source.rng, eth)
        keep = [
            j for j, pid in enumerate(dets.truth_ids)
            if pid < 0 or not any(o.hides(t - appear.get(int(pid), 0.0)) for o in mine)
        ]
        positions = dets.positions[keep]
        covs = np.array([detection_covariance(cam_t, p) for p in positions]).reshape(-1, 3, 3)
        for batch in pipeline.add_frame(t, positions, covs):
            tick = batch.header.tick
            t_tick = time_of(tick)
            ns = int(round(t_tick * 1e9))
            truth = truth_message(scenario, cam, tick, t_tick, eth, appear, occlusions)
            yield ns, keys.truth(site, camera), encode(truth)
            yield ns, keys.tracks(site, camera), encode(batch)


def simulate(
    scenario: Scenario, duration_s: float, seed: int, occlusions: list[Occlusion] | None = None,
    tracker: TrackerConfig | None = None, depth_noise: bool = True, features_every_s: float = 10.0,
) -> list[tuple[int, str, bytes]]:
    """All cameras' records, merged in time order (ties: camera order of the scenario)."""
    occlusions = occlusions or []
    names = [c.name for c in scenario.cameras]
    for o in occlusions:
        if o.camera not in names:
            raise ConfigError(f"--occlusion: scenario has no camera {o.camera!r} (cameras: {names})")
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ConfigError(f"--duration: expected a positive number of seconds, got {duration_s}")
    tracker = tracker or TrackerConfig()
    out: list[tuple[int, int, int, str, bytes]] = []
    for ci, name in enumerate(names):
        records = simulate_camera(scenario, name, duration_s, seed, occlusions, tracker, depth_noise=depth_noise,
                                  features_every_s=features_every_s)
        for n, (ns, key, data) in enumerate(records):
            out.append((ns, ci, n, key, data))
    out.sort(key=lambda r: (r[0], r[1], r[2]))
    return [(ns, key, data) for ns, _, _, key, data in out]


def write_recording(records: list[tuple[int, str, bytes]], out: Path) -> None:
    """Write (log time ns, key, payload) records to the MCAP file `out` (replaced if it exists)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = Recorder(out.parent, prefix=f".{out.stem}", rotate_bytes=float("inf"), rotate_s=float("inf"),
                   flush_s=float("inf"), fsync=False)
    for ns, key, data in records:
        rec.write(key, data, log_time_ns=ns, publish_time_ns=ns)
    rec.close()
    if rec.path is not None:
        rec.path.replace(out)
