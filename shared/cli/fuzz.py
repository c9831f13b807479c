"""fuzz every decoder (messages, features, configs) with mutated inputs: cases/s, rejections by reason

`coop fuzz`: runs the engine of `shared.fuzz` over the wire registry's codecs and the config loaders, a
per-case time limit set by `--time-limit`, and prints the cases per second, each target's rejections by
reason, the slowest case, and any escape (an error that is not the typed one) or hang; their inputs are
written to `--findings`. Exit 1 if there was any.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from shared.fuzz import fuzz


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cases", type=int, default=100_000, help="mutated inputs to try in all (default 100000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the mutations: the same seed tries the same cases")
    p.add_argument("--time-limit", type=float, default=2.0, help="seconds a case may take before it is a hang")
    p.add_argument("--findings", default="fuzz-findings", help="where inputs that escaped or hung are written")
    p.add_argument("--top", type=int, default=8, help="rejection reasons shown per target")


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    totals = fuzz(args.cases, args.seed, args.time_limit, Path(args.findings))
    dt = time.perf_counter() - t0
    print(f"coop fuzz: {totals.cases} cases in {dt:.1f} s = {totals.cases / dt:.0f} cases/s "
          f"(seed {args.seed}, time limit {args.time_limit} s per case)")
    for name, counts in sorted(totals.reasons.items()):
        n = sum(counts.values())
        ok = counts.get("ok", 0)
        rejected = sorted(((k, v) for k, v in counts.items() if k != "ok"), key=lambda kv: -kv[1])
        print(f"  {name:32s} {n:7d} cases, {ok:6d} accepted ({ok / max(n, 1):.2f}), rejected by reason:")
        shown = ", ".join(f"{k} {v}" for k, v in rejected[:args.top])
        more = len(rejected) - args.top
        print(f"      {shown}" + (f", ... {more} more reasons" if more > 0 else ""))
    print(f"  slowest case: {totals.max_case_s * 1e3:.1f} ms (case {totals.slowest[0]}, {totals.slowest[1]})")
    print(f"  escaped (not a typed error): {len(totals.escapes)}; hung (> {args.time_limit} s): {len(totals.hangs)}")
    for i, name, typ, tb in totals.escapes[:5]:
        print(f"    case {i} {name}: {typ}\n      " + tb.strip().replace("\n", "\n      "))
    for i, name in totals.hangs[:5]:
        print(f"    case {i} {name}: hung")
    if totals.escapes or totals.hangs:
        print(f"  inputs written to {args.findings}/")
    return 1 if totals.escapes or totals.hangs else 0
