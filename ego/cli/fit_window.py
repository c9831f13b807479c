"""choose the observed window smoother's noise settings on ETH/UCY with tracker-like noise

`coop fit-window [--noise 0.07] [--accel ...] [--maneuver ...] [--versus A,M] [--scenes]`:
`ego.training.window_fit`, every setting of the grid scored on the train split (each source once), the chosen
one (accuracy first, then the lowest +4.8 s jump) and the `--versus` setting scored again on the val split;
with `--scenes`, both on each test scene with constant velocity and with that fold's LSTM. The result goes
into `fusion:` (`window_accel_std`, `window_maneuver_accel_std`) by hand; nothing is written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ego.config import FusionConfig
from ego.forecast.registry import MODELS_DIR, make_forecaster
from ego.training.eth_ucy import FOLDS
from ego.training.window_fit import (
    WindowScore,
    forecast_scores,
    load_noisy,
    load_scene,
    score_grid,
    score_setting,
    select,
)
from shared.config_loader import load_dataclass
from shared.errors import ConfigError
from shared.paths import default_data_dir
from shared.timegrid import OBS_STEPS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--noise", type=float, default=0.07,
                        help="m per axis of white position noise added to the annotations (default 0.07: about "
                             "the demo agents' median published sigma on the ground, 0.03 across and 0.09 in depth)")
    parser.add_argument("--accel", type=float, nargs="+", default=[0.05, 0.075, 0.1, 0.125, 0.15, 0.2, 0.25, 0.4],
                        help="window_accel_std values, m/s^2")
    parser.add_argument("--maneuver", type=float, nargs="+", default=[0.0, 0.3, 0.4, 0.5, 0.75, 1.0],
                        help="window_maneuver_accel_std values, m/s^2 (0: off)")
    parser.add_argument("--tolerance", type=float, default=0.005,
                        help="a setting within this fraction of the best ADE and FDE is as accurate (default 0.005)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the added noise")
    parser.add_argument("--history", type=int, default=8,
                        help="observed steps the smoother runs over (default 8; the ego's tracks often have more: "
                             "windows of history + 12 steps, so a longer one keeps fewer, longer-lived pedestrians)")
    parser.add_argument("--versus", default="0.25,0", metavar="ACCEL,MANEUVER",
                        help="a setting scored beside the chosen one on val and the test scenes (default 0.25,0: "
                             "the default before manoeuvres)")
    parser.add_argument("--scenes", action="store_true",
                        help="also score both on each test scene: constant velocity and the fold's LSTM "
                             "(ego/models/<fold>.pt, 20 samples, mean), fed the whole smoothed window")


def row(s: WindowScore, mark: str = "") -> str:
    return (f"| {s.accel_std:g} | {s.maneuver_accel_std:g} | {s.ade:.4f} | {s.fde:.4f} | {s.jump_median:.3f} | "
            f"{s.jump_p90:.3f} |{mark}")


def run(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ConfigError("--data: ETH/UCY folder not given and ../shared/data/eth_ucy not found")
    if args.history < OBS_STEPS:
        raise ConfigError(f"--history {args.history}: expected at least {OBS_STEPS} observed steps")
    if not args.noise > 0:
        raise ConfigError(f"--noise {args.noise}: expected metres > 0")
    try:
        versus = tuple(float(x) for x in args.versus.split(","))
    except ValueError:
        versus = ()
    if len(versus) != 2:
        raise ConfigError(f"--versus {args.versus!r}: expected ACCEL,MANEUVER, e.g. 0.25,0")
    for a in [*args.accel, versus[0]]:  # every value as the config loader would take it (its bounds, its message)
        load_dataclass(FusionConfig, {"window_accel_std": a}, "fit-window --accel/--versus")
    for m in [*args.maneuver, versus[1]]:
        load_dataclass(FusionConfig, {"window_maneuver_accel_std": m}, "fit-window --maneuver/--versus")
    clean, noisy = load_noisy(args.data, "train", args.noise, args.seed, args.history)
    scores = score_grid(clean, noisy, args.noise, args.accel, args.maneuver)
    chosen = select(scores, args.tolerance)
    default = FusionConfig()
    print(f"fit-window: {len(clean)} train windows of {args.history} + 12 steps (every source once), white noise {args.noise:g} m per axis "
          f"(seed {args.seed}); constant velocity from the smoothed last state; jump: the +4.8 s mean between "
          f"windows on consecutive frames ({scores[0].pairs} pairs, the pedestrian moves a median "
          f"{scores[0].motion_median:.3f} m per step)")
    print("| accel_std | maneuver_accel_std | ADE | FDE | jump median | jump p90 |")
    print("|---|---|---|---|---|---|")
    for s in scores:
        mark = " chosen" if s is chosen else ""
        if (s.accel_std, s.maneuver_accel_std) == (default.window_accel_std, default.window_maneuver_accel_std):
            mark += " configured"
        print(row(s, mark))
    print(f"chosen: window_accel_std {chosen.accel_std:g}, window_maneuver_accel_std {chosen.maneuver_accel_std:g} "
          f"(lowest jump within {100 * args.tolerance:g} % of the best ADE {min(s.ade for s in scores):.4f} and "
          f"FDE {min(s.fde for s in scores):.4f})")
    vc, vn = load_noisy(args.data, "val", args.noise, args.seed, args.history)
    print(f"val split ({len(vc)} windows):")
    print("| accel_std | maneuver_accel_std | ADE | FDE | jump median | jump p90 |")
    print("|---|---|---|---|---|---|")
    both = ((chosen.accel_std, chosen.maneuver_accel_std, " chosen"), (versus[0], versus[1], " versus"))
    for a, m, mark in both:
        print(row(score_setting(vc, vn, args.noise, a, m), mark))
    if args.scenes:
        scene_table(args, both)
    return 0


def scene_table(args: argparse.Namespace, both: tuple[tuple[float, float, str], ...]) -> None:
    """Each test scene, chosen against versus: ADE/FDE and jump of constant velocity from the last state and of
    the fold's LSTM fed the whole window, and their averages over the scenes."""
    print("test scenes (constant velocity | the fold's LSTM; ADE / FDE m, median +4.8 s jump m):")
    print("| scene | windows | setting | CV ADE / FDE | CV jump | LSTM ADE / FDE | LSTM jump |")
    print("|---|---|---|---|---|---|---|")
    sums: dict[str, np.ndarray] = {}
    for fold in FOLDS:
        clean, noisy = load_scene(args.data, fold, args.noise, args.seed, args.history)
        lstm = make_forecaster("lstm", str(MODELS_DIR / f"{fold}.pt"), 20, 2)
        for a, m, mark in both:
            cv = score_setting(clean, noisy, args.noise, a, m)
            ade, fde, jump = forecast_scores(clean, noisy, args.noise, a, m, lstm)
            figures = np.array([cv.ade, cv.fde, cv.jump_median, ade, fde, jump])
            sums[mark] = sums.get(mark, 0) + figures / len(FOLDS)
            print(f"| {fold} | {len(clean)} | {a:g}, {m:g}{mark} | {cv.ade:.3f} / {cv.fde:.3f} | {cv.jump_median:.3f} | "
                  f"{ade:.3f} / {fde:.3f} | {jump:.3f} |")
    for a, m, mark in both:
        f = sums[mark]
        print(f"| average | | {a:g}, {m:g}{mark} | {f[0]:.3f} / {f[1]:.3f} | {f[2]:.3f} | {f[3]:.3f} / {f[4]:.3f} | {f[5]:.3f} |")
