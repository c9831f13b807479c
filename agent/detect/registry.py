"""The detector registry: `source.detector.kind` -> (settings type, factory).

To add a detector: write agent/detect/<name>.py with its settings (a frozen dataclass deriving from
`agent.detect.base.DetectorSettings`, `kind: Literal["<name>"] = "<name>"`, fields declared with
`bounded(...)` where they have a range) and `build(settings, context) -> Detector`, then add its line to
`DETECTORS`. The agent's config then loads `kind: <name>` into those settings (unknown fields and values out
of range are errors naming the file and field), and the image pipeline builds and runs it.

`kind: auto` is no detector of its own: depth where the source has depth, else background
(`AutoSettings` takes the fields of both and `resolve` picks one).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from agent.detect import background, depth, dnn, silhouette
from agent.detect.base import Detector, DetectorContext, DetectorKind, DetectorSettings
from shared.errors import ConfigError

DETECTORS: dict[str, DetectorKind[Any]] = {
    "background": DetectorKind(background.BackgroundSettings, background.build),
    "depth": DetectorKind(depth.DepthSettings, depth.build),
    "dnn": DetectorKind(dnn.DnnSettings, dnn.build),
    "silhouette": DetectorKind(silhouette.SilhouetteSettings, silhouette.build),
}


@dataclass(frozen=True)
class AutoSettings(background.BackgroundSettings, depth.DepthSettings):
    """`source.detector` with `kind: auto` (the default): the depth detector where the source has depth
    (simulated_images, tum_rgbd), else the background detector; takes the settings of both."""

    # narrows neither parent's one-value kind: auto is a rule over both, not a kind of either
    kind: Literal["auto"] = "auto"  # type: ignore[assignment]

    # what holds depends on the source: `resolve` gives the settings of the detector that runs
    needs_depth = False
    places_by_depth = False

    def resolve(self, has_depth: bool) -> DetectorSettings:
        """The settings of the detector that runs on a source with (or without) depth."""
        target = depth.DepthSettings if has_depth else background.BackgroundSettings
        names = {f.name for f in dataclasses.fields(target)} - {"kind"}
        return target(**{n: getattr(self, n) for n in names})


# the types `source.detector` is loaded into, by kind: the config loader's table (auto first: the default)
SETTINGS: dict[str, type[DetectorSettings]] = {"auto": AutoSettings,
                                               **{kind: entry.settings for kind, entry in DETECTORS.items()}}


def resolve(settings: DetectorSettings, has_depth: bool) -> DetectorSettings:
    """The settings of the detector that runs: `kind: auto` resolved for a source with (or without) depth."""
    return settings.resolve(has_depth) if isinstance(settings, AutoSettings) else settings


def build_detector(settings: DetectorSettings, ctx: DetectorContext) -> Detector:
    """The detector `settings` name (auto resolved by `ctx.has_depth`), built by its registered factory."""
    resolved = resolve(settings, ctx.has_depth)
    entry = DETECTORS.get(resolved.kind)
    if entry is None:
        raise ConfigError(f"source.detector.kind: expected one of {list(SETTINGS)}, got {resolved.kind!r}")
    return entry.build(resolved, ctx)
