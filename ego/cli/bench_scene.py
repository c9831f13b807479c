"""Time building and encoding one tick's Foxglove scene: the JSON the ego writes against foxglove-sdk.

Builds the same synthetic ticks (`--pedestrians`, each forecast and seen by two cameras) as the ego's scene
dicts and encodes them with msgspec (what the ego writes) and the standard library's json (what
foxglove-sdk's Channel.log does with a dict); when foxglove-sdk is importable, builds the same values as its
classes and encodes them (Protobuf, its classes' only encoding). Prints medians per tick, the bytes, and the
package's installed size, dependencies and import time.
"""

from __future__ import annotations

import argparse
import importlib

from ego.bench.scene import bench_tick, import_ms, package_facts


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pedestrians", type=int, nargs="+", default=[3, 20, 100], help="forecasts per tick")
    p.add_argument("--reps", type=int, default=30, help="timed repetitions per figure (median)")


def run(args: argparse.Namespace) -> int:
    try:
        fx = importlib.import_module("foxglove")
    except ImportError:
        fx = None
        print("foxglove-sdk is not installed: only the JSON written here is timed (pip install foxglove-sdk)")
    print("median ms per tick; bytes of the tick's scene messages")
    head = f"{'P':>5} {'build dicts':>12} {'msgspec JSON':>13} {'stdlib JSON':>12} {'JSON bytes':>11}"
    if fx is not None:
        head += f" {'SDK objects':>12} {'SDK encode':>11} {'Protobuf bytes':>15}"
    print(head)
    for n in args.pedestrians:
        r = bench_tick(n, args.reps, fx)
        line = (f"{n:5d} {r['build_ms']:12.2f} {r['msgspec_ms']:13.2f} {r['stdlib_json_ms']:12.2f} "
                f"{int(r['json_bytes']):11d}")
        if fx is not None:
            line += f" {r['sdk_build_ms']:12.2f} {r['sdk_encode_ms']:11.2f} {int(r['protobuf_bytes']):15d}"
        print(line)
    for dist, module in (("foxglove-sdk", "foxglove"), ("msgspec", "msgspec")):
        facts = package_facts(dist)
        if facts is None:
            continue
        print(f"{dist} {facts['version']}: {facts['installed_bytes'] / 1e6:.1f} MB installed, "
              f"depends on {', '.join(facts['requires']) or 'nothing'}; import {import_ms(module):.0f} ms")
    return 0
