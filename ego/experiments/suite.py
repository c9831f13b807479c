"""The whole experiment suite: build the worlds, record them with `coop simulate`, run the five parts and the
pose from pedestrians (`tracks_pose`; also alone, `run_tracks_pose`).

The ego side never imports the agent side: each world is written as a scenario YAML, recorded by
`coop simulate` in a subprocess, and read back from its MCAP file (tracks, features, truth), which is the
project's real interface between the two.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ego.config import FusionConfig
from ego.experiments import (
    cooperation,
    divergence,
    layouts,
    noise_sweep,
    occlusion,
    tracks_pose,
    transform_accuracy,
)
from ego.experiments.ego_runs import ForecastRecord, run_ego
from ego.experiments.pose_noise import pose_params
from ego.experiments.sim_recording import SimRun, load_sim_run
from ego.experiments.tracks import pedestrian_tracks, truth_ground
from ego.forecast.base import Forecaster
from ego.pose.base import PoseResult
from ego.pose.estimate import estimate_pose
from ego.pose.metrics import rotation_error_deg
from ego.pose_registry import PoseEntry
from shared.errors import CoopError
from shared.forecast_jump import jump_stats
from shared.geometry import rotation_angle_deg
from shared.scenario import Scenario, Turn, load_scenario
from shared.timegrid import OBS_STEPS

SEGMENT_STEPS = 28  # 11.2 s per pedestrian: tracker start-up, 8 observed, 12 future, and some slack
INTERMITTENT = "1:3"  # seconds after appearance the ego does not see a pedestrian (paper's intermittent case)
PARTIAL = "0:1"  # ... and the partial case


@dataclass(frozen=True)
class SuiteConfig:
    """What to run. Lists of noise levels are relative (0.05 = 5 %)."""

    out: Path
    eth_ucy: Path
    seed: int = 1
    quick: bool = False
    scenarios: tuple[Path, ...] = ()
    ego: str = "cam2"
    relative_yaws_deg: tuple[float, ...] = (5.0, 10.0, 20.0, 30.0, 40.0)
    baseline_m: float = 1.0
    trajectories: int = 8
    occlusion_yaw_deg: float = 20.0
    noise_levels: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5)
    coverage_levels: tuple[float, ...] = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5)
    draws: int = 20
    coverage_draws: int = 20
    crowd_s: float = 60.0
    layouts: tuple[str, ...] = ("wall", "pillars", "screen")
    jobs: int = 2
    tracks_pose_s: float = 90.0  # pose from pedestrians: simulated seconds per world
    tracks_pose_turns_at_s: tuple[float, ...] = (45.0,)  # ... when camera B turns (one recording each)
    tracks_pose_turns_deg: tuple[float, ...] = (5.0, 10.0)
    window: str = "kalman"  # how the ego builds the observed window (fusion.window: kalman | backward_difference)
    window_accel_std: float | None = None  # the smoother's noises (fusion.window_*; None: the config's default)
    window_maneuver_accel_std: float | None = None
    velocity_uncertainty: bool | None = None  # fusion.velocity_uncertainty (None: the config's default)

    @property
    def fusion_window(self) -> FusionConfig:
        """The fusion settings the suite's ego runs build their observed windows with."""
        given: dict[str, Any] = {"window_accel_std": self.window_accel_std,
                                 "window_maneuver_accel_std": self.window_maneuver_accel_std,
                                 "velocity_uncertainty": self.velocity_uncertainty}
        return replace(FusionConfig(window=self.window),  # type: ignore[arg-type]
                       **{k: v for k, v in given.items() if v is not None})

    @classmethod
    def quick_preset(cls, **kw: Any) -> SuiteConfig:
        """The reduced run the tests use: two placements, five pedestrians, three noise levels, one layout."""
        return cls(quick=True, relative_yaws_deg=(10.0, 30.0), trajectories=5, noise_levels=(0.02, 0.1, 0.4),
                   coverage_levels=(0.0, 0.1, 0.4), draws=8, coverage_draws=8, crowd_s=24.0, layouts=("wall",),
                   tracks_pose_s=40.0, tracks_pose_turns_at_s=(20.0,), **kw)


@dataclass
class Job:
    """One `coop simulate` run."""

    name: str
    scenario: Path
    duration_s: float
    seed: int
    recording: Path
    occlusions: list[str] = field(default_factory=list)


def simulate_all(jobs: list[Job], workers: int) -> float:
    """Run every job as `python -m shared.cli simulate ...` subprocesses, `workers` at a time; seconds taken."""
    started = time.perf_counter()

    def one(job: Job) -> None:
        cmd = [sys.executable, "-m", "shared.cli", "simulate", "--scenario", str(job.scenario),
               "--duration", f"{job.duration_s:.3f}", "--seed", str(job.seed), "--out", str(job.recording)]
        for o in job.occlusions:
            cmd += ["--occlusion", o]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise CoopError(f"coop simulate failed for {job.name} ({job.scenario}): {proc.stderr.strip()[-2000:]}")

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        list(pool.map(one, jobs))
    return time.perf_counter() - started


def recover_pose(run: SimRun, ego: str, other: str) -> tuple[PoseResult, int]:
    """The pose of `other` relative to the ego (X_other = R X_ego + t) from the two cameras' recorded features,
    as a registry gets it: the k-th features of both are matched until one pose is accepted. Returns the
    accepted (or the last refused) result and how many attempts it took."""
    fa, fb = run.camera(ego).features, run.camera(other).features
    if not fa or not fb:
        raise CoopError(f"{run.path}: no features recorded for {ego if not fa else other}")
    n = min(len(fa), len(fb))
    for k in range(n):
        res = estimate_pose(fa[k], fb[k])
        if res.ok:
            return res, k + 1
    return res, n


def pose_entry(res: PoseResult) -> PoseEntry | None:
    if not res.ok or res.R is None or res.t is None:
        return None
    return PoseEntry(res.R, res.t, "estimated", float(res.rotation_sigma_deg), float(res.translation_sigma_m),
                     res.inliers, float(res.residual_px))


def pose_row(run: SimRun, ego: str, other: str, res: PoseResult, attempts: int) -> dict[str, Any]:
    """The recovered pose against the true one."""
    R_true, t_true = run.camera(ego).poses[other]
    row: dict[str, Any] = {
        "camera": other, "status": res.status, "reason": res.reason, "method": res.method, "attempts": attempts,
        "matches": res.matches, "inliers": res.inliers,
        "true_rotation_deg": rotation_angle_deg(np.eye(3), R_true), "true_baseline_m": float(np.linalg.norm(t_true)),
        "rpy_true_deg": pose_params(R_true, t_true)[:3].tolist(),
        "rotation_sigma_deg": _num(res.rotation_sigma_deg), "translation_sigma_m": _num(res.translation_sigma_m),
    }
    if res.ok and res.R is not None and res.t is not None:
        row.update(rotation_error_deg=rotation_error_deg(res.R, R_true),
                   translation_error_m=float(np.linalg.norm(res.t - t_true)), rpy_deg=pose_params(res.R, res.t)[:3].tolist())
    return row


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass
class Placement:
    """A camera pair with the placed ETH/UCY segments: the world and its recordings."""

    name: str
    ego: str
    other: str
    scenario: Scenario
    pitch_ego: float
    pitch_other: float
    run: SimRun | None = None


def build_worlds(cfg: SuiteConfig, log: Callable[[str], None]) -> tuple[list[Placement], Placement, list[tuple[str, Path, int]], list[Job], dict[str, Any]]:
    """Scenario files and simulate jobs of every part: the Q1-Q3 placements, the Q4 placement, Q5 layouts."""
    work = cfg.out / "worlds"
    rec = cfg.out / "recordings"
    segs = layouts.select_segments(cfg.eth_ucy, cfg.trajectories, SEGMENT_STEPS, cfg.seed)
    info: dict[str, Any] = {"segments": [{"scene": s.scene, "source": s.source, "ped_id": s.ped_id,
                                          "first_frame": s.first_frame} for s in segs]}
    pairs: list[tuple[str, Scenario, str, str]] = []
    if cfg.scenarios:
        for path in cfg.scenarios:
            sc = load_scenario(path)
            ego = sc.camera(cfg.ego).name
            for c in sc.cameras:
                if c.name != ego:
                    pairs.append((f"{sc.site}-{c.name}", sc, ego, c.name))
        q4_base = pairs[0]
    else:
        for yaw in cfg.relative_yaws_deg:
            pairs.append((f"yaw{yaw:g}", layouts.pair_scenario(f"yaw{yaw:g}", yaw, cfg.baseline_m), "cam2", "cam1"))
        q4_base = (f"yaw{cfg.occlusion_yaw_deg:g}",
                   layouts.pair_scenario("occl", cfg.occlusion_yaw_deg, cfg.baseline_m), "cam2", "cam1")
    jobs: list[Job] = []
    placements: list[Placement] = []

    def placed(name: str, sc: Scenario, ego: str, other: str, seed: int) -> tuple[Scenario, float]:
        pos = layouts.place_segments(sc, sc.camera(ego), sc.camera(other), segs, seed)
        ann = work / f"{name}-pedestrians.txt"
        layouts.write_annotations(ann, pos)
        return replace(layouts.with_segments(sc, ann), site=_site(name)), layouts.duration_of(pos)

    for i, (name, sc, ego, other) in enumerate(pairs):
        world, dur = placed(name, sc, ego, other, cfg.seed + i)
        path = layouts.write_scenario(world, work / f"{name}.yaml")
        pl = Placement(name, ego, other, world, world.camera(ego).pitch_down_deg, world.camera(other).pitch_down_deg)
        placements.append(pl)
        jobs.append(Job(name, path, dur, 100 * cfg.seed + i, rec / f"{name}.mcap"))
    name, sc, ego, other = q4_base
    world, dur = placed("occlusion", sc, ego, other, cfg.seed + 50)
    path = layouts.write_scenario(world, work / "occlusion.yaml")
    q4 = Placement("occlusion", ego, other, world, world.camera(ego).pitch_down_deg, world.camera(other).pitch_down_deg)
    for kind, window in (("intermittent", INTERMITTENT), ("partial", PARTIAL)):
        jobs.append(Job(f"occlusion-{kind}", path, dur, 100 * cfg.seed + 60, rec / f"occlusion-{kind}.mcap",
                        [f"{ego}:{window}"]))
    crowds: list[tuple[str, Path, int]] = []
    if cfg.scenarios:
        for j, path in enumerate(cfg.scenarios):
            sc = load_scenario(path)
            crowds.append((sc.site, Path(path), -1))
            jobs.append(Job(f"layout-{sc.site}", Path(path), cfg.crowd_s, 100 * cfg.seed + 70 + j, rec / f"layout-{sc.site}.mcap"))
    else:
        for j, lay in enumerate(lay for lay in layouts.BUILTIN_LAYOUTS if lay.name in cfg.layouts):
            src, n = layouts.crowd_source(cfg.eth_ucy, lay.scene, cfg.crowd_s, lay.centre, lay.rotation_deg)
            path = layouts.write_scenario(replace(layouts.layout_scenario(lay, src), site=_site(lay.name)),
                                          work / f"layout-{lay.name}.yaml")
            crowds.append((lay.name, path, n))
            jobs.append(Job(f"layout-{lay.name}", path, cfg.crowd_s, 100 * cfg.seed + 70 + j, rec / f"layout-{lay.name}.mcap"))
    log(f"{len(jobs)} worlds: {len(placements)} camera placements x {len(segs)} pedestrians, 2 occlusion runs, "
        f"{len(crowds)} cooperation layouts")
    return placements, q4, crowds, jobs, info


def _site(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "_-" else "-" for ch in name)[:64]


def part_q1_q2_q3(cfg: SuiteConfig, placements: list[Placement], forecaster: Forecaster, kind: str,
                  figures: Path, log: Callable[[str], None]) -> dict[str, Any]:
    """Q1 transform accuracy, Q2 KL/entropy, Q3 pose noise, on the camera placements."""
    from ego.experiments import figures as fig

    out: dict[str, Any] = {"placements": []}
    all_pairs = []
    cases = []
    step_curves: dict[str, np.ndarray] = {}
    all_peds: list[transform_accuracy.PedComparison] = []
    steps_rows: list[list[Any]] = []
    examples_case: tuple[noise_sweep.NoiseCase, int, float] | None = None
    own_runs: list[tuple[str, list[ForecastRecord]]] = []  # (placement, the ego's forecasts from its own view)
    for pl in placements:
        assert pl.run is not None
        res, tries = recover_pose(pl.run, pl.ego, pl.other)
        prow = pose_row(pl.run, pl.ego, pl.other, res, tries)
        recovered = (res.R, res.t) if res.ok and res.R is not None and res.t is not None else None
        peds = transform_accuracy.compare_placement(pl.run, pl.ego, pl.other, recovered, pl.pitch_ego, pl.pitch_other)
        summary = transform_accuracy.summarize_placement(peds)
        fig.transform_figure(figures / f"q1_{pl.name}.png",
                             f"{pl.name}: relative rotation {prow['true_rotation_deg']:.1f} deg, baseline "
                             f"{prow['true_baseline_m']:.2f} m, pose {res.status} {res.reason}", peds)
        step_curves[f"{pl.name} recovered"] = transform_accuracy.error_by_step(peds)
        all_peds += peds
        for pc in peds:
            for i in range(len(pc.ticks)):
                rec_xy = pc.other_recovered[i] if pc.other_recovered is not None else (np.nan, np.nan)
                steps_rows.append([pl.name, pc.pid, int(pc.ticks[i]), int(pc.steps[i]),
                                   *(float(v) for v in np.asarray(rec_xy) - pc.own[i]),
                                   *(float(v) for v in pc.other_true[i] - pc.own[i]),
                                   *(float(v) for v in pc.own[i] - pc.truth[i])])
        row: dict[str, Any] = {"name": pl.name, "pose": prow, **summary}
        entry = pose_entry(res)
        if entry is not None:
            truth = truth_ground(pl.run.camera(pl.ego), pl.pitch_ego)
            own = run_ego(pl.run, pl.ego, [pl.ego], {}, forecaster, kind, pl.pitch_ego, fusion_window=cfg.fusion_window)
            own_runs.append((pl.name, own))
            trans = run_ego(pl.run, pl.ego, [pl.other], {pl.other: entry}, forecaster, kind, pl.pitch_ego,
                            fusion_window=cfg.fusion_window)
            pairs = divergence.pair_forecasts(own, trans, truth)
            all_pairs.append(pairs)
            row["q2_pairs"] = len(pairs)
            cases.append(_noise_case(pl, res, pairs, truth))
            if examples_case is None or abs(prow["true_rotation_deg"] - 19.1) < examples_case[2]:
                examples_case = (cases[-1], 0, abs(prow["true_rotation_deg"] - 19.1))
        out["placements"].append(row)
        log(f"Q1 {pl.name}: pose {res.status} {res.reason} ({prow.get('rotation_error_deg', float('nan')):.2f} deg), "
            f"{summary.get('pedestrians', 0)} pedestrians")
    step_curves["all placements, true pose"] = transform_accuracy.error_by_step(all_peds, "other_true")
    fig.error_by_step_figure(figures / "q1_error_by_step.png", step_curves)
    out["steps_header"] = ["placement", "pedestrian", "tick", "step", "rec_minus_own_x_m", "rec_minus_own_y_m",
                           "true_minus_own_x_m", "true_minus_own_y_m", "own_minus_truth_x_m", "own_minus_truth_y_m"]
    out["steps"] = steps_rows
    pairs = divergence.ForecastPairs.concat(all_pairs)
    out["q2"] = divergence.summarize(pairs, forecaster, seed=cfg.seed)
    out["q2"]["pedestrians"] = sum(len(set(p.pid.tolist())) for p in all_pairs)  # per placement: ids repeat
    # how much the own-view forecasts move from tick to tick (gids repeat across placements: one sender each)
    out["q2"]["jump"] = jump_stats((name, r.tick, r.forecast) for name, recs in own_runs for r in recs).as_dict()
    out["q2"]["window"] = cfg.window
    if len(pairs):
        q2 = out["q2"]
        fig.kl_figure(figures / "q2_kl_entropy.png", q2["kl_mean"], q2["entropy_mean"], q2["kl_mean_over_h_mean"])
    cases = [c for c in cases if c.tracks]
    if cases:
        sweeps = [noise_sweep.ade_sweep(cases, list(cfg.noise_levels), k, cfg.draws, cfg.seed) for k in ("rotation", "translation")]
        out["q3_ade"] = sweeps
        fig.noise_ade_figure(figures / "q3_ade_vs_sigma.png", sweeps)
        if examples_case is not None:
            case, ti, _ = examples_case
            for k in ("rotation", "translation"):
                draws = noise_sweep.example_draws(case, ti, [0.02, 0.4], k, cfg.draws, cfg.seed)
                fig.noise_examples_figure(figures / f"q3_examples_{k}.png", case.tracks[ti][2], draws, k)
            out["q3_example_placement"] = case.name
        t0 = time.perf_counter()
        cov = [noise_sweep.coverage_sweep([c for c in cases if c.instants], list(cfg.coverage_levels), k,
                                          cfg.coverage_draws, forecaster, cfg.seed) for k in ("rotation", "translation")]
        out["q3_coverage"] = cov
        from ego.training.metrics import NOMINAL_2SIGMA

        fig.coverage_figure(figures / "q3_coverage.png", cov, NOMINAL_2SIGMA)
        log(f"Q3 coverage sweep: {time.perf_counter() - t0:.1f} s")
    return out


def _noise_case(pl: Placement, res: PoseResult, pairs: divergence.ForecastPairs,
                truth: dict[int, dict[int, np.ndarray]]) -> noise_sweep.NoiseCase:
    """Camera 1's tracks with their truth, and one forecast instant per pedestrian (its first Q2 pair)."""
    assert pl.run is not None and res.R is not None and res.t is not None
    tracks_o = pedestrian_tracks(pl.run.camera(pl.other))
    tracks = []
    for pid in sorted(tracks_o):
        o = tracks_o[pid]
        keep = np.array([int(k) in truth and pid in truth[int(k)] for k in o.ticks])
        if keep.any():
            tracks.append((o.p[keep], o.cov[keep], np.array([truth[int(k)][pid] for k in o.ticks[keep]])))
    instants = []
    seen: set[int] = set()
    for i in range(len(pairs)):
        pid, tick = int(pairs.pid[i]), int(pairs.tick[i])
        if pid in seen or pid not in tracks_o:
            continue
        o = tracks_o[pid]
        idx = {int(k): j for j, k in enumerate(o.ticks)}
        window = [tick - OBS_STEPS + 1 + j for j in range(OBS_STEPS)]
        if all(k in idx for k in window):
            rows = [idx[k] for k in window]
            instants.append((o.p[rows], o.v[rows[0]], pairs.truth[i]))
            seen.add(pid)
    return noise_sweep.NoiseCase(pl.name, pose_params(res.R, res.t), float(res.rotation_sigma_deg),
                                 float(res.translation_sigma_m), tracks, instants, pl.pitch_ego)


def part_q4(cfg: SuiteConfig, q4: Placement, runs: dict[str, SimRun], forecaster: Forecaster, kind: str,
            figures: Path, log: Callable[[str], None]) -> dict[str, Any]:
    """Q4: intermittent and partial occlusion, cooperative and ego alone."""
    from ego.experiments import figures as fig

    out: dict[str, Any] = {}
    for name, run in runs.items():
        res, tries = recover_pose(run, q4.ego, q4.other)
        entry = pose_entry(res)
        truth = truth_ground(run.camera(q4.ego), q4.pitch_ego)
        alone = run_ego(run, q4.ego, [q4.ego], {}, forecaster, kind, q4.pitch_ego, fusion_window=cfg.fusion_window)
        coop = run_ego(run, q4.ego, [q4.ego, q4.other], {q4.other: entry} if entry else {}, forecaster, kind, q4.pitch_ego,
                       fusion_window=cfg.fusion_window)
        result, examples = occlusion.evaluate(run, q4.ego, coop, alone, truth, q4.pitch_ego)
        result["pose"] = pose_row(run, q4.ego, q4.other, res, tries)
        out[name] = result
        shown = [e for e in examples if e.coop is not None][:4]
        fig.occlusion_figure(figures / f"q4_{name}.png", f"{name} occlusion: forecasts at T = 3.2 s", shown, q4.ego)
        log(f"Q4 {name}: cooperative {result['cooperative']['at_instant'].get('n', 0)} forecasts at T = 3.2 s, "
            f"ego alone {result['ego_alone']['at_instant'].get('n', 0)}")
    return out


def part_q5(cfg: SuiteConfig, crowds: list[tuple[str, Path, int]], runs: dict[str, SimRun], forecaster: Forecaster,
            kind: str, figures: Path, log: Callable[[str], None]) -> dict[str, Any]:
    """Q5: value of cooperation over crowds and occlusion layouts."""
    from ego.experiments import figures as fig

    out: dict[str, Any] = {"layouts": []}
    for name, scenario_path, n_peds in crowds:
        run = runs[name]
        sc = load_scenario(scenario_path)
        ego = sc.camera(cfg.ego).name if cfg.scenarios else sc.cameras[0].name
        pitch = sc.camera(ego).pitch_down_deg
        poses, rows = {}, []
        for c in run.cameras:
            if c == ego:
                continue
            res, tries = recover_pose(run, ego, c)
            rows.append(pose_row(run, ego, c, res, tries))
            entry = pose_entry(res)
            if entry is not None:
                poses[c] = entry
        truth = truth_ground(run.camera(ego), pitch)
        cls = cooperation.classes(run, ego)
        alone = run_ego(run, ego, [ego], {}, forecaster, kind, pitch, fusion_window=cfg.fusion_window)
        coop = run_ego(run, ego, [ego, *sorted(poses)], poses, forecaster, kind, pitch, fusion_window=cfg.fusion_window)
        out["layouts"].append({
            "name": name, "ego": ego, "cameras": list(run.cameras), "pedestrians_in_window": n_peds,
            "pedestrians_seen": len({pid for (_, pid) in cls}), "poses": rows,
            "ego_alone": cooperation.evaluate_mode(alone, truth, cls),
            "cooperative": cooperation.evaluate_mode(coop, truth, cls),
            "paired": cooperation.paired(alone, coop, truth, cls),
        })
        log(f"Q5 {name}: {len(cls)} pedestrian-ticks, cameras with a pose: {sorted(poses)}")
    lays = out["layouts"]
    names = [lay["name"] for lay in lays]

    def get(mode: str, cl: str, key: str) -> list[float]:
        return [lay[mode][cl].get(key) for lay in lays]  # type: ignore[index]

    fig.cooperation_figure(figures / "q5_share_hidden_with_forecast.png", names,
                           get("ego_alone", "hidden_from_ego", "share_with_forecast"),
                           get("cooperative", "hidden_from_ego", "share_with_forecast"),
                           "share with a forecast", "pedestrians hidden from the ego: share of time with a forecast")
    fig.cooperation_figure(figures / "q5_ade.png", names, get("ego_alone", "hidden_from_ego", "ade_m"),
                           get("cooperative", "hidden_from_ego", "ade_m"), "ADE [m]",
                           "pedestrians hidden from the ego: ADE of their forecasts")
    return out


def tracks_pose_jobs(cfg: SuiteConfig) -> tuple[list[tuple[str, Job, Scenario]], dict[str, int]]:
    """The pose-from-pedestrians worlds (`tracks_pose.WORLDS`), each steady and with camera B turned by each of
    `tracks_pose_turns_deg` at each of `tracks_pose_turns_at_s` (the simulator turns it: one recording each), as
    (world, simulate job, its scenario), and the number of pedestrians in each world's crowd window."""
    jobs, peds = [], {}
    turns = [None] + [Turn(at_s=at, yaw_deg=deg) for deg in cfg.tracks_pose_turns_deg for at in cfg.tracks_pose_turns_at_s]
    for i, (name, angle) in enumerate(tracks_pose.WORLDS.items()):
        for turn in turns:
            tag = f"tracks-{name}" + (f"-turn{turn.yaw_deg:g}at{turn.at_s:g}" if turn is not None else "")
            sc, n = tracks_pose.world(_site(tag), angle, cfg.eth_ucy, cfg.tracks_pose_s, turn)
            path = layouts.write_scenario(sc, cfg.out / "worlds" / f"{tag}.yaml")
            # one seed per world: the steady and the turned runs see the same crowd, detections and tracker up to
            # the turn
            jobs.append((name, Job(tag, path, cfg.tracks_pose_s, 100 * cfg.seed + 80 + i,
                                   cfg.out / "recordings" / f"{tag}.mcap"), sc))
        peds[name] = n
    return jobs, peds


def part_tracks_pose(cfg: SuiteConfig, jobs: list[tuple[str, Job, Scenario]], peds: dict[str, int], figures: Path,
                     log: Callable[[str], None]) -> dict[str, Any]:
    """Pose from pedestrians on the recorded worlds of `tracks_pose_jobs`."""
    runs: dict[str, list[tuple[SimRun, Scenario]]] = {}
    for name, job, sc in jobs:
        runs.setdefault(name, []).append((load_sim_run(job.recording), sc))
    return tracks_pose.evaluate(runs, peds, cfg.tracks_pose_turns_at_s, figures / "tracks_pose.png", log)


def run_tracks_pose(cfg: SuiteConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The pose-from-pedestrians section alone (`coop experiments --only tracks-pose`): its worlds, their
    recordings and the results (JSON-ready); the figure in `cfg.out / "figures"`."""
    t_start = time.perf_counter()
    figures = cfg.out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    jobs, peds = tracks_pose_jobs(cfg)
    sim_s = simulate_all([j for _, j, _ in jobs], cfg.jobs)
    log(f"simulated {len(jobs)} recordings in {sim_s:.1f} s")
    t = time.perf_counter()
    results: dict[str, Any] = {"tracks_pose": part_tracks_pose(cfg, jobs, peds, figures, log)}
    results["runtime"] = {"simulate_s": sim_s, "tracks_pose_s": time.perf_counter() - t,
                          "total_s": time.perf_counter() - t_start}
    results["recordings"] = {j.name: str(j.recording) for _, j, _ in jobs}
    return results


def run_suite(cfg: SuiteConfig, forecaster: Forecaster, kind: str, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Everything: worlds, recordings, the five parts. Returns the results (JSON-ready); figures are
    written to `cfg.out / "figures"`."""
    t_start = time.perf_counter()
    figures = cfg.out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    placements, q4, crowds, jobs, info = build_worlds(cfg, log)
    tp_jobs, tp_peds = tracks_pose_jobs(cfg)
    jobs = jobs + [j for _, j, _ in tp_jobs]
    sim_s = simulate_all(jobs, cfg.jobs)
    log(f"simulated {len(jobs)} worlds in {sim_s:.1f} s")
    by_name = {j.name: j for j in jobs}
    for pl in placements:
        pl.run = load_sim_run(by_name[pl.name].recording)
    timings: dict[str, float] = {"simulate_s": sim_s}
    t = time.perf_counter()
    results: dict[str, Any] = {"segments": info["segments"]}
    results["q1_q2_q3"] = part_q1_q2_q3(cfg, placements, forecaster, kind, figures, log)
    timings["q1_q2_q3_s"] = time.perf_counter() - t
    t = time.perf_counter()
    q4_runs = {k: load_sim_run(by_name[f"occlusion-{k}"].recording) for k in ("intermittent", "partial")}
    results["q4"] = part_q4(cfg, q4, q4_runs, forecaster, kind, figures, log)
    timings["q4_s"] = time.perf_counter() - t
    t = time.perf_counter()
    q5_runs = {name: load_sim_run(by_name[f"layout-{name}"].recording) for name, _, _ in crowds}
    results["q5"] = part_q5(cfg, crowds, q5_runs, forecaster, kind, figures, log)
    timings["q5_s"] = time.perf_counter() - t
    t = time.perf_counter()
    results["tracks_pose"] = part_tracks_pose(cfg, tp_jobs, tp_peds, figures, log)
    timings["tracks_pose_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    results["runtime"] = timings
    results["recordings"] = {j.name: str(j.recording) for j in jobs}
    return results
