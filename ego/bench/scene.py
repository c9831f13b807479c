"""Building and encoding one tick's scene: the JSON written here against the foxglove-sdk package's classes.

The same synthetic tick (P pedestrians forecast, each seen by two cameras) is built as the scene dicts the
ego writes (`scene_dicts`) and encoded to JSON with msgspec (what the ego does) and with the standard
library's json (what foxglove-sdk's `Channel.log` does with a dict); and, when `foxglove` is importable,
the same values are built as the SDK's message classes and encoded with their `encode()`, which is
Protobuf: the SDK's classes have no JSON encoding and it ships no JSON Schema of them.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from importlib import metadata
from typing import Any

import numpy as np

from ego.bench.timing import median_ms
from ego.scene.build import SceneSettings, encode_scene, scene_dicts
from ego.scene.schemas import ENUMS, MESSAGES
from shared.geometry import euler_to_matrix
from shared.timegrid import PRED_STEPS
from shared.wire import Forecast, ForecastBatch, Header, PoseEstimate, Track, TrackBatch

CAMERAS = ("cam1", "cam2")


def synthetic_tick(pedestrians: int, seed: int = 0) -> tuple[ForecastBatch, list[TrackBatch], dict[str, PoseEstimate]]:
    """A tick of `pedestrians` forecasts (half hidden from the ego camera cam2), each tracked by both
    cameras, with cam1 placed 3 m to the side and turned 30 degrees."""
    rng = np.random.default_rng(seed)
    tick = 4_400_000_000
    poses = {"cam2": PoseEstimate(Header("ego1", 0, tick, 0.0), "cam2", "cam2", np.eye(3), np.zeros(3), "configured"),
             "cam1": PoseEstimate(Header("ego1", 1, tick, 0.0), "cam1", "cam2", euler_to_matrix([0.0, 30.0, 0.0]),
                                  np.array([3.0, 0.0, 1.0]), "estimated")}
    batches = []
    for k, cam in enumerate(CAMERAS):
        tracks = [Track(i, rng.normal(0, 3, 3) + [0, 0.5, 8], rng.normal(0, 1, 3), np.eye(3) * 0.01, bool(i % 3))
                  for i in range(pedestrians)]
        batches.append(TrackBatch(Header(cam, 100 + k, tick, 0.0), tracks))
    forecasts = []
    for i in range(pedestrians):
        state = np.array([*rng.normal(0, 3, 2), *rng.normal(0, 1, 2)])
        means = state[:2] + np.outer(np.arange(1, PRED_STEPS + 1) * 0.4, state[2:])
        a = rng.normal(0, 0.3, (PRED_STEPS, 2, 2))
        covs = a @ np.swapaxes(a, 1, 2) + np.eye(2) * 0.01 * np.arange(1, PRED_STEPS + 1)[:, None, None]
        forecasts.append(Forecast(i, list(CAMERAS), bool(i % 2), tick, 0.0, state, means, covs))
    fb = ForecastBatch(Header("ego1", 7, tick, 0.0), forecasts, "lstm", [(b.header.sender, b.header.seq) for b in batches])
    return fb, batches, poses


def _to_sdk(fx: Any, name: str, d: dict[str, Any]) -> Any:
    """The foxglove-sdk object of Foxglove message `name` with the values of its JSON form `d`."""
    kw = {}
    for field, kind, is_array in MESSAGES[name][1]:
        value = d[field]
        kw[field] = [_value(fx, kind, v) for v in value] if is_array else _value(fx, kind, value)
    return getattr(fx.messages, name)(**kw)


def _value(fx: Any, kind: str, v: Any) -> Any:
    if kind in MESSAGES:
        return _to_sdk(fx, kind, v)
    if kind in ENUMS:  # the SDK's enum members: LINE_LOOP -> LinePrimitiveLineType.LineLoop
        cls = getattr(fx.messages, "LinePrimitiveLineType" if kind == "LineType" else kind)
        name = next(n for n, value in ENUMS[kind][1] if value == v)
        return getattr(cls, "".join(w.capitalize() for w in name.split("_")))
    if kind == "time":
        return fx.messages.Timestamp(v["sec"], v["nsec"])
    if kind == "duration":
        return fx.messages.Duration(v["sec"], v["nsec"])
    return v


def bench_tick(pedestrians: int, reps: int, fx: Any | None) -> dict[str, float]:
    """Median ms per tick of each step, and the bytes of the tick's scene in each encoding."""
    fb, batches, poses = synthetic_tick(pedestrians)
    settings = SceneSettings()

    def build() -> list[tuple[str, Any, dict[str, Any]]]:
        return scene_dicts(1_760_000_000_000_000_000, fb, batches, poses, "cam2", settings)

    dicts = [d for _, _, d in build()]
    out = {
        "build_ms": median_ms(build, reps, warmup=1),
        "msgspec_ms": median_ms(lambda: [encode_scene(d) for d in dicts], reps, warmup=1),
        "stdlib_json_ms": median_ms(lambda: [json.dumps(d).encode() for d in dicts], reps, warmup=1),
        "json_bytes": float(sum(len(encode_scene(d)) for d in dicts)),
    }
    if fx is not None:
        names = ["FrameTransforms" if "transforms" in d else "SceneUpdate" for d in dicts]

        def sdk_objects() -> list[Any]:
            return [_to_sdk(fx, n, d) for n, d in zip(names, dicts)]

        objs = sdk_objects()
        out["sdk_build_ms"] = median_ms(sdk_objects, reps, warmup=1)
        out["sdk_encode_ms"] = median_ms(lambda: [o.encode() for o in objs], reps, warmup=1)
        out["protobuf_bytes"] = float(sum(len(o.encode()) for o in objs))
    return out


def import_ms(module: str, reps: int = 5) -> float:
    """Median wall ms of `python -c "import module"` less that of `python -c pass` (fresh interpreters)."""
    def run(code: str) -> float:
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True)
        return (time.perf_counter() - t) * 1e3
    base = statistics.median(run("pass") for _ in range(reps))
    return statistics.median(run(f"import {module}") for _ in range(reps)) - base


def package_facts(dist: str) -> dict[str, Any] | None:
    """Installed size (bytes of its files), version and declared dependencies of a distribution, or None."""
    try:
        d = metadata.distribution(dist)
    except metadata.PackageNotFoundError:
        return None
    size = sum(f.size or 0 for f in (d.files or []))
    required = [r for r in d.requires or [] if "extra ==" not in r]  # not what an optional extra adds
    return {"version": d.version, "installed_bytes": size, "requires": required}
