"""every method on every pair of a pairs.txt folder against ground truth, and the calibration of the sigmas

`coop pose-eval [DIR] [--simulated N]`: `ego.pose.evaluation.evaluate_pairs` over the pairs of DIR (default
../shared/data/multiview), printed per pair and summarised per method with AUC@5/10 deg (refusals count as
failures, beside the paper's pipeline), then the calibration table of the reported sigmas on those pairs
(per method, and per data set and method), the diagnostics of a timed ground truth (TUM's motion capture:
its own uncertainty for an assumed timestamp error, --gt-time-sigma-ms, and the errors against its clock
shifted by -50..50 ms), and with --simulated N the calibration on N simulated pairs of each kind (or all as
one JSON object). --features orb,orb3000,sift runs everything per feature kind and compares them.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from ego.cli.pose import add_estimator_arguments, exit_2_on_bad_input, fmt
from ego.pose.base import PoseConfig
from ego.pose.calibration import calibration_table, format_calibration, format_calibration_by_dataset
from ego.pose.datasets import load_pairs
from ego.pose.estimate import METHODS
from ego.pose.evaluation import (
    FALSE_MATCH_PX,
    SHORT_BASELINE_M,
    calibration_by_dataset,
    calibration_errors,
    evaluate_pairs,
    ground_truth_timing,
    row_dict,
    simulated_accuracy,
    simulated_calibration,
    simulated_runs,
    summarize,
    time_shift_scan,
)
from ego.pose.feature_kinds import FEATURE_KINDS
from shared.errors import ConfigError
from shared.paths import default_data_dir

# The diagnostic's assumed timestamp error (ms): a uniform spread over one 30 Hz frame interval, 33.3 / sqrt(12).
GT_TIME_SIGMA_MS = 9.6
# Shifts (ms) of the ground truth's clock at which the diagnostic scores the estimates again.
GT_SHIFTS_MS = tuple(range(-50, 51, 10))


def add_arguments(p: argparse.ArgumentParser) -> None:
    default = default_data_dir("multiview")
    p.add_argument(
        "directory", type=Path, nargs="?", default=default,
        help=f"folder with pairs.txt (or pairs_with_gt.txt), or a folder of such folders (default {default})",
    )  # fmt: skip
    p.add_argument(
        "--methods", default=",".join(METHODS), help="comma-separated methods to compare (default all)"
    )
    add_estimator_arguments(p)
    p.add_argument(
        "--max-rotation-error",
        type=float,
        default=5.0,
        help="an accepted pose beyond this (deg) is counted as wrong",
    )
    p.add_argument(
        "--max-direction-error",
        type=float,
        default=30.0,
        help="an accepted pose without metric scale beyond this direction error of t (deg) is counted as wrong",
    )
    p.add_argument(
        "--simulated", type=int, default=0, metavar="N",
        help="also check the calibration on N simulated pairs of each kind (RGB-D, one depth, none; default 0)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="first seed of the simulated pairs (default 0)")
    p.add_argument(
        "--features", default="orb", metavar="KINDS",
        help=f"comma-separated feature kinds to evaluate, of {', '.join(FEATURE_KINDS)} (default orb, the agents'); "
        "the per-pair rows and calibration are of the first, and with several a table compares them",
    )  # fmt: skip
    p.add_argument(
        "--gt-time-sigma-ms", type=float, default=GT_TIME_SIGMA_MS, metavar="MS",
        help="assumed error (1 sigma, ms) of each frame's timestamp against a timed ground truth (TUM's motion "
        "capture), for the diagnostic of the ground truth's own uncertainty (default %(default)s: a 30 Hz "
        "frame's 33 ms interval, over which the rolling shutter exposes it, as a uniform spread: 33/sqrt(12))",
    )  # fmt: skip
    p.add_argument(
        "--json", action="store_true", help="print one JSON object (per-pair rows and the summary)"
    )


def run(args: argparse.Namespace) -> int:
    """Exit status: 0 done, 2 bad input (message on stderr)."""
    return exit_2_on_bad_input(_run, args)


def _run(args: argparse.Namespace) -> int:
    if args.directory is None:
        raise ConfigError("no DIR given and ../shared/data/multiview not found")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ConfigError(f"--methods: unknown {bad}, choose from {METHODS}")
    if args.simulated < 0:
        raise ConfigError(f"--simulated must be >= 0, got {args.simulated}")
    if not args.gt_time_sigma_ms >= 0:
        raise ConfigError(f"--gt-time-sigma-ms must be >= 0, got {args.gt_time_sigma_ms}")
    kinds = [k.strip() for k in args.features.split(",") if k.strip()]
    bad = [k for k in kinds if k not in FEATURE_KINDS]
    if bad or not kinds:
        raise ConfigError(f"--features: unknown {bad}, choose from {FEATURE_KINDS}")
    pairs = load_pairs(args.directory)
    cfg = PoseConfig(matcher=args.matcher)
    by_kind = {k: evaluate_pairs(pairs, methods, cfg, args.n_features, k) for k in dict.fromkeys(kinds)}
    rows = by_kind[kinds[0]]
    summaries = {k: summarize(r, args.max_rotation_error, args.max_direction_error) for k, r in by_kind.items()}
    summary = summaries[kinds[0]]
    errors = calibration_errors(rows, pairs)
    real = {m: calibration_table([e for e in errors if e.method == m]) for m in dict.fromkeys(e.method for e in errors)}
    per_dataset = calibration_by_dataset(errors, pairs)
    timing = ground_truth_timing(errors, pairs, 1e-3 * args.gt_time_sigma_ms)
    scan = time_shift_scan(rows, pairs, [1e-3 * s for s in GT_SHIFTS_MS])
    sim: dict[str, dict[str, Any]] = {}
    sim_counts: dict[str, int] = {}
    sim_accuracy: dict[str, dict[str, dict[str, Any]]] = {}
    if args.simulated:
        runs = simulated_runs(args.simulated, cfg, args.seed, ("auto", "paper"))
        by, sim_counts = simulated_calibration(runs, cfg)
        sim = {m: calibration_table(v) for m, v in by.items()}
        sim_accuracy = simulated_accuracy(runs, cfg)
    if args.json:
        print(json.dumps({"pairs": [row_dict(r) for r in rows], "summary": summary,
                          "features": {k: {"pairs": [row_dict(r) for r in by_kind[k]], "summary": summaries[k]}
                                       for k in by_kind},
                          "calibration": {"pairs": real, "by_dataset": per_dataset, "simulated": sim,
                                          "simulated_counts": sim_counts},
                          "simulated_accuracy": _finite(sim_accuracy),
                          "ground_truth": {"time_sigma_ms": args.gt_time_sigma_ms, "timing": _finite(timing),
                                           "shift_scan": _finite(scan)}}))  # fmt: skip
        return 0
    w = max(len(r.pair) for r in rows)
    head = f"{'pair':{w}s} {'gt rot':>7s} {'gt |t|':>7s}  {'method':15s} {'status':8s} {'match':>5s} {'inl':>4s} {'R err':>6s} {'t dir':>6s} {'t err':>7s} {'ms':>6s}  reason"
    print(head)
    print(
        f"{'':{w}s} {'deg':>7s} {'m':>7s}  {'':15s} {'':8s} {'':>5s} {'':>4s} {'deg':>6s} {'deg':>6s} {'cm':>7s}"
    )
    last = ""
    for r in rows:
        name = r.pair if r.pair != last else ""
        last = r.pair
        used = r.result.method if r.result.method == r.method else f"{r.method}:{r.result.method}"
        print(
            f"{name:{w}s} {r.gt_rot_deg:7.2f} {r.gt_baseline_m:7.3f}  {used:15s} {r.result.status:8s} {r.result.matches:5d} {r.result.inliers:4d} "
            f"{fmt(r.rot_err_deg):>6s} {fmt(r.dir_err_deg, digits=1):>6s} {fmt(r.t_err_m, 100):>7s} {r.time_ms:6.1f}  {r.result.reason}"
        )
    print()
    print(
        f"summary over {len(pairs)} pairs (errors of accepted poses; 'wrong' = accepted with rotation error > {args.max_rotation_error} deg "
        f"or, without metric scale, direction error > {args.max_direction_error} deg; AUC of max(R err, t dir) up to 5/10 deg, refusals = failures)"
    )
    print(
        f"{'method':10s} {'ok':>3s} {'refused':>7s} {'med R':>6s} {'max R':>6s} {'med dir':>7s} {'med t':>6s} {'max t':>6s} {'wrong':>5s} {'AUC@5':>6s} {'AUC@10':>6s} {'med ms':>7s}"
    )
    print(
        f"{'':10s} {'':>3s} {'':>7s} {'deg':>6s} {'deg':>6s} {'deg':>7s} {'cm':>6s} {'cm':>6s} {'':>5s} {'':>6s} {'':>6s} {'':>7s}"
    )
    for m, s in summary.items():
        print(
            f"{m:10s} {s['accepted']:3d} {s['refused']:7d} {fmt(s['median_rot_err_deg']):>6s} {fmt(s['max_rot_err_deg']):>6s} "
            f"{fmt(s['median_dir_err_deg'], digits=1):>7s} {fmt(s['median_t_err_m'], 100):>6s} {fmt(s['max_t_err_m'], 100):>6s} "
            f"{s['wrong_accepted']:5d} {s['auc5']:6.3f} {s['auc10']:6.3f} {s['median_time_ms']:7.1f}"
        )
    if len(by_kind) > 1:
        print()
        print(f"features compared on the {len(pairs)} pairs (ms: median per pair of extracting both images, and of the estimate; "
              f"false: matches of the method's matcher off the true epipolar geometry by > {FALSE_MATCH_PX:g} px, all pairs)")  # fmt: skip
        print(f"{'features':9s} {'method':10s} {'ok':>3s} {'wrong':>5s} {'AUC@5':>6s} {'AUC@10':>6s} {'med R':>6s} "
              f"{'extract':>8s} {'estimate':>8s} {'matches':>7s} {'false':>6s}")  # fmt: skip
        for k, summ in summaries.items():
            for m, s in summ.items():
                share = s["false_matches"] / s["matches"] if s["matches"] else float("nan")
                print(f"{k:9s} {m:10s} {s['accepted']:3d} {s['wrong_accepted']:5d} {s['auc5']:6.3f} {s['auc10']:6.3f} "
                      f"{fmt(s['median_rot_err_deg']):>6s} {s['median_extract_ms']:8.1f} {s['median_estimate_ms']:8.1f} "
                      f"{s['matches']:7d} {fmt(share, 100, 1):>5s}%")  # fmt: skip
    for m, table in real.items():
        print()
        print("\n".join(format_calibration(f"{m} on the {len(pairs)} pairs (estimates accepted or refused as uncertain)", table)))
    if per_dataset:
        print()
        print("\n".join(format_calibration_by_dataset(per_dataset)))
    if timing:
        print()
        print(f"ground truth's own uncertainty (diagnostic, not in the sigmas): motion capture read at each frame's stamp, "
              f"stamps assumed off by {args.gt_time_sigma_ms:g} ms (1 sigma, independent per frame) -> GT sigma = |d pose/d t| x that")  # fmt: skip
        print(f"{'pair':{w}s} {'method':9s} {'R err':>6s} {'R sig':>6s} {'GT R sig':>8s}  {'t err':>6s} {'t sig':>6s} {'GT t sig':>8s}  {'speed deg/s':>11s} {'m/s':>9s}")
        print(f"{'':{w}s} {'':9s} {'deg':>6s} {'deg':>6s} {'deg':>8s}  {'cm':>6s} {'cm':>6s} {'cm':>8s}")
        for d in timing:
            wa, wb = d["angular_speed_deg_s"]
            va, vb = d["linear_speed_m_s"]
            print(f"{d['pair']:{w}s} {d['method']:9s} {d['rot_err_deg']:6.2f} {d['rot_sigma_deg']:6.2f} {d['gt_rot_sigma_deg']:8.2f}  "
                  f"{fmt(d['t_err_m'], 100):>6s} {fmt(d['t_sigma_m'], 100):>6s} {100 * d['gt_t_sigma_m']:8.2f}  {wa:5.1f} {wb:5.1f} {va:4.2f} {vb:4.2f}")  # fmt: skip
    if scan:
        print()
        print("the same estimates against the ground truth read at stamp + shift (diagnostic of a clock offset; nothing uses it)")
        print(f"{'shift ms':>8s} {'n':>3s} {'med R err deg':>13s} {'med R err/sigma':>15s} {'med t err cm':>12s}")
        for d in scan:
            print(f"{1e3 * d['shift_s']:8.0f} {d['n']:3d} {d['median_rot_err_deg']:13.3f} {d['median_rot_z']:15.2f} {fmt(d['median_t_err_m'], 100):>12s}")
    if args.simulated:
        print()
        print(f"simulated: {sim_counts['pairs']} pairs (seeds {args.seed}..{args.seed + args.simulated - 1}, each kind), "
              f"{sim_counts['accepted']} accepted, {sim_counts['wrong']} of them wrong")  # fmt: skip
        for m, table in sim.items():
            print("\n".join(format_calibration(f"{m} on simulated pairs", table)))
        print()
        lo, hi = SHORT_BASELINE_M
        print(f"accuracy on the simulated pairs, the default beside the paper's pipeline (baselines 0.1-1 m; 'no_depth "
              f"short': {100 * lo:g}-{100 * hi:g} cm; errors of accepted poses; AUC of max(R err, t dir) up to 5/10 deg, "
              f"refusals = failures; 'cand.': AUC@5 of every estimate computed, refused or not)")  # fmt: skip
        print(f"{'pairs':15s} {'method':7s} {'n':>4s} {'ok':>4s} {'wrong':>5s} {'med R':>6s} {'med dir':>7s} "
              f"{'AUC@5':>6s} {'AUC@10':>6s} {'cand.@5':>7s}")  # fmt: skip
        for group, per in sim_accuracy.items():
            for m, a in per.items():
                print(f"{group:15s} {m:7s} {a['pairs']:4d} {a['accepted']:4d} {a['wrong_accepted']:5d} "
                      f"{fmt(a['median_rot_err_deg']):>6s} {fmt(a['median_dir_err_deg'], digits=1):>7s} "
                      f"{a['auc5']:6.3f} {a['auc10']:6.3f} {a['candidate_auc5']:7.3f}")  # fmt: skip
    return 0



def _finite(x: Any) -> Any:
    """x with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x
