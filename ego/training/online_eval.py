"""`coop eval --online`: each ETH/UCY test scene streamed in time order through the ego's live calibration.

A scene file's sorted unique frames are its ticks (0.4 s apart). At each tick, every pedestrian annotated on
the 8 ticks up to it is forecast in one call (the scene at that tick, as the ego forecasts its due tracks),
and the pedestrians annotated at the tick are the truths that check the forecasts of the 12 ticks before
(`ego.forecast.online_calibration.OnlineCalibration`, the class coop-ego runs). Two states see the same
forecasts: the static one keeps the offline radii (`<fold>.regions.json`), the online one adapts them.
Coverage is counted on the checks after the scene's first `warmup_s`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ego.forecast.base import Forecaster
from ego.forecast.online_calibration import OnlineCalibration
from ego.forecast.regions import Regions, base_radii
from ego.training.eth_ucy import backward_velocities, read_annotations, split_files
from shared.timegrid import OBS_STEPS, PRED_STEPS, STEP_S


@dataclass
class OnlineScore:
    """One scene's figures: `coverage` {"static"|"online": (C,) shares of checks inside} after the warm-up,
    `checks` after the warm-up (all steps), `ade` (m) of the forecasts whose 12 truths all came, `windows`
    those forecasts, `scales_end` (12, C) the online state's factors at the end."""

    coverage: dict[str, np.ndarray]
    checks: int
    ade: float
    windows: int
    scales_end: np.ndarray


def scene_tracks(rows: np.ndarray) -> tuple[np.ndarray, dict[int, dict[int, np.ndarray]]]:
    """(frames (T,), ped -> {tick index -> position (2,) m}) of one annotation file's rows (R, 4)."""
    frames = np.unique(rows[:, 0])
    idx = np.searchsorted(frames, rows[:, 0])
    tracks: dict[int, dict[int, np.ndarray]] = {}
    for (_, ped, x, y), i in zip(rows, idx):
        tracks.setdefault(int(ped), {})[int(i)] = np.array([x, y])
    return frames, tracks


def stream_scene(forecaster: Forecaster, rows: np.ndarray, base: np.ndarray, targets: tuple[float, ...],
                 gamma: float, bound: float, warmup_s: float = 60.0, seed: int = 0) -> OnlineScore:
    """Streams one scene (`rows` (R, 4) frame, ped, x, y) through a static and an online calibration of
    offline radii `base` (12, C) for `targets`; see the module docstring."""
    frames, tracks = scene_tracks(rows)
    static = OnlineCalibration(base, targets, gamma, bound, adapt=False)
    online = OnlineCalibration(base, targets, gamma, bound, adapt=True)
    warm_tick = int(round(warmup_s / STEP_S))
    snap: dict[str, np.ndarray] = {}
    errs: list[float] = []
    for t in range(len(frames)):
        if t == warm_tick:
            snap = {"static": static.hits.copy(), "online": online.hits.copy(), "checks": online.checks.copy()}
        truths = {p: tr[t] for p, tr in tracks.items() if t in tr}
        alive = {p for p, tr in tracks.items() if any(s in tr for s in range(t - PRED_STEPS, t + 1))}
        static.observe(t, truths, alive)
        online.observe(t, truths, alive)
        peds = [p for p in sorted(truths) if all(s in tracks[p] for s in range(t - OBS_STEPS + 1, t + 1))]
        if not peds:
            continue
        xy = np.array([[tracks[p][s] for s in range(t - OBS_STEPS + 1, t + 1)] for p in peds])
        obs = np.concatenate([xy, backward_velocities(xy)], axis=-1).astype(np.float32)
        means, covs = forecaster.forecast(obs, seed=seed * 1_000_003 + t)
        for p, m, c in zip(peds, means, covs):
            static.publish(p, t, m, c)
            online.publish(p, t, m, c)
            fut = [tracks[p].get(t + k) for k in range(1, PRED_STEPS + 1)]
            if all(f is not None for f in fut):
                errs.append(float(np.linalg.norm(np.array(fut) - m, axis=-1).mean()))
    if not snap:  # a scene shorter than the warm-up: everything counts
        snap = {"static": np.zeros_like(static.hits), "online": np.zeros_like(online.hits),
                "checks": np.zeros_like(online.checks)}
    n = int((online.checks - snap["checks"]).sum())
    cov = {name: (cal.hits.sum(0) - snap[name].sum(0)) / max(n, 1) for name, cal in (("static", static),
                                                                                   ("online", online))}
    return OnlineScore(cov, n, float(np.mean(errs)) if errs else float("nan"), len(errs), online.scales())


def online_fold(forecaster: Forecaster, data: Path, fold: str, regions: Regions | None, targets: tuple[float, ...],
                gamma: float, bound: float, warmup_s: float, seed: int, split: str = "test") -> dict[str, OnlineScore]:
    """file stem -> its OnlineScore, for every file of `fold`'s `split` (test; val to choose gamma without the
    test scenes); the offline radii from `regions` (None: the Gaussian's)."""
    base = base_radii(targets, regions)
    return {path.stem: stream_scene(forecaster, read_annotations(path), base, targets, gamma, bound, warmup_s, seed)
            for path in split_files(data, fold, split)}


def online_table(results: dict[str, dict[str, OnlineScore]], targets: tuple[float, ...], warmup_s: float,
                 split: str = "test") -> str:
    """Markdown: per scene file, coverage of each target's regions after the warm-up, static vs online."""
    cols = " | ".join(f"{100 * p:.3g} % static / online" for p in targets)
    rows = [f"| fold | scene | checks | {cols} | within ±2 % (online) | ADE (m), windows |",
            "|---|---|---|" + "---|" * len(targets) + "---|---|"]
    errors: list[float] = []
    for fold, scenes in results.items():
        for stem, s in scenes.items():
            cells = " | ".join(f"{100 * s.coverage['static'][j]:.1f} / {100 * s.coverage['online'][j]:.1f}"
                               for j in range(len(targets)))
            ok = sum(abs(s.coverage["online"][j] - p) <= 0.02 for j, p in enumerate(targets))
            errors += [abs(float(s.coverage["online"][j]) - p) for j, p in enumerate(targets)]
            rows.append(f"| {fold} | {stem} | {s.checks} | {cells} | {ok} of {len(targets)} | "
                        f"{s.ade:.3f}, {s.windows} |")
    if errors:
        rows.append(f"\nOnline: {sum(e <= 0.02 for e in errors)} of {len(errors)} scene × coverage cells within ±2 %; "
                    f"mean |error| {100 * sum(errors) / len(errors):.2f} %, largest {100 * max(errors):.1f} %.")
    head = (f"Online: each {split} scene streamed tick by tick; coverage of the checks after its first {warmup_s:g} s "
            "(every step pooled), offline radii (static) vs adapted online (ACI on the radius).\n\n")
    return head + "\n".join(rows) + "\n"
