"""Messages whose wire bytes are pinned in tests/fixtures/wire-golden.jsonl (written by the encoder the project
had before `shared.wire`, see tests/test_wire.py): values that exercise the wire's rounding, float layout,
full-precision fields, free text and refusals.

`messages(ns)` builds them from the domain types in `ns` (Header, Track, TrackBatch, Forecast, ForecastBatch,
PoseEstimate, Health), so the same function builds them for the old encoder and for the new one.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np

# values whose rounding to 1e-6 or whose layout (exponent form, -0.0, integers) is easy to get wrong
EDGE_FLOATS = [0.0, -0.0, 1e-7, -4e-7, 5e-7, 5.000001e-7, 1e-6, 2.5e-6, 9.9999995e-6, 1e-5, 1.5e-5, -3.2e-5,
               9.99e-5, 1e-4, 0.0001234565, 0.1234565, 0.30000000000000004, 1.0000005, 2.0000025, 123.4567895,
               9999.9999995, -9999.999999, 1e4, -1e4, 1 / 3, -2 / 3, 0.0078125, 0.0000005, 1234.5678905]


def messages(ns: Any) -> list[tuple[str, Any]]:
    """(name, message) pairs; a name starting with "invalid" is a message the encoder must refuse."""
    rng = np.random.default_rng(13)
    H = ns.Header
    out: list[tuple[str, Any]] = []
    edge = np.array(EDGE_FLOATS)

    def cov3(scale: float) -> np.ndarray:
        a = rng.normal(size=(3, 3)) * scale
        return a @ a.T

    tracks = [ns.Track(i, rng.normal(size=3) * 5, rng.normal(size=3), cov3(0.1) if i % 3 else None, bool(i % 2))
              for i in range(20)]
    out.append(("tracks-20", ns.TrackBatch(H("cam1", 41, 4_250_000_123, 1_712_345_678.123456), tracks)))
    edge_tracks = [ns.Track(i, edge[[i, i + 1, i + 2]], np.clip(edge[[i + 2, i, i + 1]], -100, 100),
                            np.diag(np.abs(edge[[i, i + 1, i + 2]])), True) for i in range(len(EDGE_FLOATS) - 2)]
    out.append(("tracks-edge", ns.TrackBatch(H("cam-2_x", 0, 0, 0.0), edge_tracks, "ground")))
    out.append(("tracks-empty", ns.TrackBatch(H("a", 2**53, 2**40, 1e11), [])))
    out.append(("tracks-int-stamp", ns.TrackBatch(H("cam1", 1, 2, 3), [ns.Track(7, [1, 2, 3], [0, 0, 0], None, 1)])))
    out.append(("tracks-tiny-stamp", ns.TrackBatch(H("cam1", 1, 2, 1.5e-5), [])))

    def forecast(i: int, scale: float = 1.0) -> Any:
        a = rng.normal(size=(12, 2, 2)) * 0.3
        covs = a @ a.transpose(0, 2, 1) * scale
        return ns.Forecast(i, ["cam1", "cam2"][: 1 + i % 2], bool(i % 2), 4_250_000_100 + i, 0.4 * (i % 3),
                           rng.normal(size=4) * 3, rng.normal(size=(12, 2)).cumsum(axis=0), covs)

    fs = [forecast(i) for i in range(20)]
    out.append(("forecasts-20", ns.ForecastBatch(H("ego1", 9, 4_250_000_124, 1_712_345_678.5), fs, "lstm",
                                                 [("cam1", 41), ("cam2", 40)])))
    small = forecast(3, 1e-5)
    small.state = edge[:4].copy()
    small.means = np.resize(edge, (12, 2))
    out.append(("forecasts-small", ns.ForecastBatch(H("ego1", 10, 5, 6.0), [small], "constant_velocity", [])))
    out.append(("forecasts-free-text", ns.ForecastBatch(H("ego1", 11, 5, 6.0), [forecast(1)], "lstm, v2: [é]\u2028\"", [])))
    out.append(("forecasts-empty", ns.ForecastBatch(H("ego1", 12, 5, 6.0), [], "", [])))

    c, s = math.cos(0.3), math.sin(0.3)
    R = np.array([[c, -s, 1.2e-17], [s, c, -3e-9], [-1.2e-17, 3e-9, 1.0]])
    out.append(("pose", ns.PoseEstimate(H("ego1", 1, 5, 1_712_345_678.25), "cam1", "cam2", R,
                                        np.array([1.0 / 3, -2.5e-6, 7.123456789]), "estimated", True, 0.123456789,
                                        2.5e-5, 143, 0.7000005, 1_712_345_600.1234567)))
    out.append(("pose-identity", ns.PoseEstimate(H("ego1", 2, 5, 1.0), "cam2", "cam2", np.eye(3), np.zeros(3),
                                                 "configured")))
    out.append(("health", ns.Health(H("ego1", 3, 5, 1_712_345_678.75),
                                    {"ticks": 10, "rejected_invalid": 2, "clock_skewed_cam1": 0},
                                    {"cam1": 0.0123456789, "cam2": 2.5e-5}, {"fuse_ms": 0.3, "forecast_ms": 12.0000005},
                                    "ok")))
    out.append(("health-free-text", ns.Health(H("ego1", 4, 5, 2.0), {"é": 1, "a,b:[c]": 2}, {}, {"x\ty": 1e-5},
                                              "stale: cam1; budget: 5 samples " + "x" * 300)))
    # refused: what the receiver would refuse must not leave
    bad = ns.Track(1, np.array([np.nan, 0.0, 0.0]), np.zeros(3), None, True)
    out.append(("invalid-nan", ns.TrackBatch(H("cam1", 1, 1, 1.0), [bad])))
    out.append(("invalid-range", ns.TrackBatch(H("cam1", 1, 1, 1.0), [ns.Track(1, np.array([2e4, 0, 0]), np.zeros(3),
                                                                                None, True)])))
    out.append(("invalid-sender", ns.TrackBatch(H("cam 1", 1, 1, 1.0), [])))
    out.append(("invalid-sender-comma", ns.TrackBatch(H("a,1e-5", 1, 1, 1.0), [])))
    far = forecast(2)
    far.means = far.means + 2e4
    out.append(("invalid-forecast-range", ns.ForecastBatch(H("ego1", 1, 1, 1.0), [far], "lstm", [])))
    out.append(("invalid-model", ns.ForecastBatch(H("ego1", 1, 1, 1.0), [], "m" * 65, [])))
    out.append(("invalid-age", ns.ForecastBatch(H("ego1", 1, 1, 1.0), [ns.Forecast(1, ["cam1"], True, 1, -1.0, np.zeros(4),
                                                np.zeros((12, 2)), np.zeros((12, 2, 2)))], "lstm", [])))
    out.append(("invalid-pose-source", ns.PoseEstimate(H("ego1", 1, 1, 1.0), "cam1", "cam2", np.eye(3), np.zeros(3),
                                                       "guessed")))
    out.append(("invalid-health-key", ns.Health(H("ego1", 1, 1, 1.0), {"k" * 65: 1}, {}, {})))
    out.append(("invalid-health-negative", ns.Health(H("ego1", 1, 1, 1.0), {}, {"cam1": -1.0}, {})))
    return out


def namespace(module: Any) -> SimpleNamespace:
    """The domain types of a module that exports them."""
    names = ("Header", "Track", "TrackBatch", "Forecast", "ForecastBatch", "PoseEstimate", "Health")
    return SimpleNamespace(**{n: getattr(module, n) for n in names})
