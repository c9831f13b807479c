"""time per tick of cross-camera fusion, vectorised vs per observation

`coop bench-fusion`: the ego's `TrackFusion.step` + `due` per tick, median ms, for the per-observation
reference (`ego.bench.fusion_reference`, the implementation of commit 1e4deec) and the vectorised one, side by
side on the same synthetic sites (`ego.bench.fusion.synthetic_site`: every walker seen by two cameras, with
coasting, id swaps, drop-outs and lost ticks) of `--agents` cameras x `--tracks` tracks. The ratio is
reference / vectorised; `same` says whether both gave the same due windows at every tick. `kalman` is the
vectorised fusion building its due windows with the Kalman smoother (fusion.window: kalman, the default).
A second table times that smoother alone, element by element as shipped against the stacked-matrix reference
(`ego.bench.smoother_reference`), on the same random walks.
"""

from __future__ import annotations

import argparse

from ego.bench.fusion import SiteSpec, bench_site, bench_smoother


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int, nargs="+", default=[10, 50, 100, 200], help="cameras of each site")
    p.add_argument("--tracks", type=int, default=20, help="tracks per camera")
    p.add_argument("--ticks", type=int, default=60, help="ticks stepped per site")
    p.add_argument("--warmup", type=int, default=20, help="first ticks not timed (histories filling)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sites (default 0)")
    p.add_argument("--smoother-tracks", type=int, nargs="*", default=[40, 1000, 4000],
                   help="tracks of each smoother-alone timing (none: skip that table)")


def run(args: argparse.Namespace) -> int:
    print(f"median ms per tick (step + due) over ticks {args.warmup}..{args.ticks - 1}")
    print(f"{'agents':>6} {'tracks':>6} {'obs/tick':>8} {'reference':>10} {'vectorised':>10} {'ratio':>7} {'same':>5} {'kalman':>8}")
    for n in args.agents:
        r = bench_site(SiteSpec(n, args.tracks), args.ticks, args.warmup, args.seed)
        print(f"{r.agents:6d} {r.tracks:6d} {r.observations:8.0f} {r.reference_ms:10.1f} {r.vectorised_ms:10.1f} "
              f"{r.reference_ms / r.vectorised_ms:7.1f} {'yes' if r.same else 'NO':>5} {r.kalman_ms:8.1f}")
    if args.smoother_tracks:
        print("\nwindow smoother alone, median ms per call (14 ticks, the window's 8 returned)")
        print(f"{'tracks':>6} {'stacked':>8} {'element-wise':>12} {'ratio':>6} {'max |diff|':>10} {'with manoeuvres':>15}")
        for n in args.smoother_tracks:
            t = bench_smoother(n)
            print(f"{n:6d} {t.stacked_ms:8.2f} {t.elementwise_ms:12.2f} {t.stacked_ms / t.elementwise_ms:6.1f} "
                  f"{t.max_diff:10.1e} {t.maneuver_ms:15.2f}")
    return 0
