"""People as standing silhouettes on the ground plane, for a static colour camera with a ground homography
(`kind: silhouette`).

Background subtraction alone places people badly on real footage: a blob is a group when people walk
together, half a person behind a lamp post, a person plus the ghost they left, and its lowest pixels are
not the feet once a morphological opening has eaten the thin legs (on PETS 2009 the plain blob's foot point
sits a median 7 px, about 0.4 m, above the annotated one). This detector asks instead where a person of
nominal size could stand so that their silhouette is covered by foreground:

1. The camera is recovered from the homography (`camera_from_ground_homography`: square pixels, centred
   principal point), so every foot pixel has the image box of a `person_height_m` x `person_width_m`
   person standing there. Those boxes are laid out once, on a grid of foot pixels.
2. Each frame: OpenCV MOG2 (shadows are not foreground), a closing, no opening (it erases feet). Inside the
   boxes of people who have walked at least `moved_m`, the mask is also the difference to a held copy of
   the background, which is not updated there: MOG2 learns a person who stops into its background within
   seconds, while it must keep learning everywhere else (the light changes).
3. People are found greedily: the box most filled by foreground (integral image, every candidate at once)
   is a person if at least `min_fill` of it is foreground; its pixels are then explained and the next best
   box is sought, so a group's blob yields one person per body and a body split by a post stays one.
4. The foot point is refined from the mask inside the chosen box: its lowest foreground row, and the
   median column of its lower quarter.
5. Detections where one pixel of foot error is more than `max_m_per_px` on the ground are dropped: far off,
   a person is a few pixels tall and cannot be placed usefully.

Positions are in the "ground" frame (the homography's plane, Z = 0), confidence is the box's fill.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import cv2
import numpy as np

from agent.detect.background import colour_difference
from agent.detect.base import Detections, DetectorContext, DetectorSettings
from agent.ground_mapping import (
    HomographyMapping,
    PositionFrame,
    apply_homography,
    camera_from_ground_homography,
    homography_jacobian,
    project,
)
from agent.sources import Frame
from shared.config_loader import bounded
from shared.errors import ConfigError

# ----------------------------------------------------------------------------------------------------------
# The person boxes of a view (pure functions of arrays)


@dataclass(frozen=True)
class PersonGrid:
    """Where a person can stand in one view, and the box they fill.

    foot_px: (N, 2) foot pixels (u, v), full resolution. boxes: (N, 4) int x0, y0, x1, y1 (exclusive) at the
    processing scale, clipped to the image. area: (N,) pixels of each clipped box. usable: (N,) bool, the
    foot's ground resolution is fine enough to report (see `max_m_per_px`).
    """

    foot_px: np.ndarray
    boxes: np.ndarray
    area: np.ndarray
    usable: np.ndarray
    scale: float
    shape: tuple[int, int]  # (rows, cols) at the processing scale


def person_grid(h_uv: np.ndarray, width: int, height: int, *, scale: float, step_px: int, person_height_m: float,
                person_width_m: float, max_m_per_px: float, min_visible: float = 0.5) -> PersonGrid:
    """The boxes of a person standing at every `step_px`-th pixel (processing scale) of a `width` x `height`
    view with ground homography `h_uv`: head at `person_height_m` above the foot (through the recovered
    camera), `person_width_m` wide at the foot. Boxes less than `min_visible` inside the image, less than
    8 px tall, or whose head is not above the foot are left out."""
    p = camera_from_ground_homography(h_uv, width, height)
    rows, cols = int(round(height * scale)), int(round(width * scale))
    vs, us = np.mgrid[0:rows:step_px, 0:cols:step_px]
    foot = (np.c_[us.ravel(), vs.ravel()].astype(np.float64) + 0.5) / scale - 0.5
    ground = apply_homography(h_uv, foot)
    head = project(p, np.c_[ground, np.full(len(ground), person_height_m)])
    jac = homography_jacobian(h_uv, foot)
    m_per_px_u = np.linalg.norm(jac[:, :, 0], axis=1)
    m_per_px_v = np.linalg.norm(jac[:, :, 1], axis=1)
    tall = foot[:, 1] - head[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        wide = person_width_m / m_per_px_u
        centre_u = 0.5 * (foot[:, 0] + head[:, 0])
        box = np.c_[centre_u - wide / 2, head[:, 1], centre_u + wide / 2, foot[:, 1] + 1.0]
        ok = np.all(np.isfinite(box), axis=1) & np.isfinite(ground).all(axis=1) & (tall * scale >= 8)
    box = (box[ok] + 0.5) * scale - 0.5
    full_area = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])
    clipped: np.ndarray = np.asarray(np.round(box), dtype=np.int64)
    clipped[:, [0, 2]] = np.clip(clipped[:, [0, 2]], 0, cols)
    clipped[:, [1, 3]] = np.clip(clipped[:, [1, 3]], 0, rows)
    area = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    visible = (area >= min_visible * full_area) & (area > 0)
    usable = m_per_px_v[ok] <= max_m_per_px
    return PersonGrid(foot[ok][visible], clipped[visible], area[visible].astype(np.float64), usable[visible],
                      scale, (rows, cols))


def box_fill(mask01: np.ndarray, boxes: np.ndarray, area: np.ndarray) -> np.ndarray:
    """(N,) share of each box's pixels that are foreground in a (rows, cols) 0/1 uint8 mask."""
    ii = cv2.integral(mask01).ravel()
    stride = mask01.shape[1] + 1
    x0, y0, x1, y1 = boxes.T
    return (ii[y1 * stride + x1] - ii[y0 * stride + x1] - ii[y1 * stride + x0] + ii[y0 * stride + x0]) / area


def foot_in_box(mask01: np.ndarray, box: np.ndarray, scale: float) -> np.ndarray | None:
    """The foot pixel (u, v), full resolution, of the person filling `box` of a 0/1 mask at `scale`: the
    lowest foreground row within the box's columns (searched a sixth of the box below it, where the box's
    nominal height was short), and the median column of the foreground in the lowest quarter. None when the
    box holds fewer than 6 foreground pixels."""
    x0, y0, x1, y1 = (int(v) for v in box)
    below = min(mask01.shape[0], y1 + (y1 - y0) // 6 + 1)
    ys, xs = np.nonzero(mask01[y0:below, x0:x1])
    if len(ys) < 6:
        return None
    bottom = int(ys.max())
    low = ys >= bottom - 0.25 * (y1 - y0)
    return (np.array([float(np.median(xs[low])) + x0, bottom + y0]) + 0.5) / scale - 0.5


def appearance(bgr: np.ndarray, mask01: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, 6) mean CIE Lab colour (OpenCV's 8-bit scaling) of the foreground in the upper and the lower half
    of each box (x0, y0, x1, y1) of a BGR image and its 0/1 mask: coat and trousers, what tells two walkers
    apart. A half without foreground takes the whole half's mean."""
    out = np.zeros((len(boxes), 6))
    for i, (x0, y0, x1, y1) in enumerate(np.asarray(boxes, dtype=np.int64).reshape(-1, 4)):
        if x1 <= x0 or y1 <= y0:
            continue
        lab = cv2.cvtColor(np.ascontiguousarray(bgr[y0:y1, x0:x1]), cv2.COLOR_BGR2LAB)
        mid = (y1 - y0) // 2
        for j, (a, b) in enumerate(((0, mid), (mid, y1 - y0))):
            region, fg = lab[a:b].reshape(-1, 3), mask01[y0 + a:y0 + b, x0:x1].reshape(-1) > 0
            if fg.any():
                out[i, 3 * j:3 * j + 3] = region[fg].mean(axis=0)
            elif len(region):
                out[i, 3 * j:3 * j + 3] = region.mean(axis=0)
    return out


def fit_people(mask01: np.ndarray, grid: PersonGrid, min_fill: float, max_people: int) -> list[tuple[int, float]]:
    """Greedy explanation of a 0/1 foreground mask by person boxes: [(candidate index, fill)], best first.

    The box with the largest foreground share is a person if the share is >= min_fill; its pixels are then
    removed from the mask (explained) and the search repeats, at most max_people times. Explaining only
    lowers shares, so after the first pass only the boxes then above min_fill are scored again."""
    left = mask01.copy()
    fill = box_fill(left, grid.boxes, grid.area)
    alive = np.nonzero(fill >= min_fill)[0]
    found: list[tuple[int, float]] = []
    while len(alive) and len(found) < max_people:
        best = int(np.argmax(fill[alive]))
        k = int(alive[best])
        found.append((k, float(fill[k])))
        x0, y0, x1, y1 = grid.boxes[k]
        left[y0:y1, x0:x1] = 0
        b = grid.boxes[alive]
        touched = (b[:, 0] < x1) & (b[:, 2] > x0) & (b[:, 1] < y1) & (b[:, 3] > y0)
        fill[alive[touched]] = box_fill(left, b[touched], grid.area[alive[touched]])
        alive = alive[fill[alive] >= min_fill]
    return found


# ----------------------------------------------------------------------------------------------------------
# The detector


@dataclass
class _Walker:
    """A person the detector saw in the previous frame: where, where first seen (or last released), which
    box, whether they have walked `moved_m` since, and when their box last showed motion (s)."""

    xy: np.ndarray
    origin: np.ndarray
    moved: bool
    box: np.ndarray
    stirred_t: float


@dataclass(frozen=True)
class SilhouetteConfig:
    """Settings of `SilhouetteDetector` (see the module docstring for what each step does)."""

    scale: float = 0.5
    step_px: int = 2
    person_height_m: float = 1.75
    person_width_m: float = 0.45
    min_fill: float = 0.4
    close_px: int = 10
    history: int = 300
    var_threshold: float = 25.0
    hold_threshold: float = 40.0
    moved_m: float = 1.0
    link_m: float = 0.6
    max_m_per_px: float = 0.2
    max_people: int = 40
    refresh_frames: int = 4
    motion_threshold: float = 20.0
    min_motion: float = 0.02
    hold_still_s: float = 3.0


class SilhouetteDetector:
    """MOG2 foreground with held backgrounds for people who stop, explained by person boxes.

    `detect(image, t)` takes (H, W, 3) BGR uint8 frames in order and returns ground-frame `Detections`;
    `last_blobs_px` holds the bottom-centre pixels of the frame's foreground blobs (before the person
    model), for scoring the stages of the pipeline.
    """

    def __init__(self, config: SilhouetteConfig, h_uv: np.ndarray) -> None:
        self.config = config
        self.h_uv = np.asarray(h_uv, dtype=np.float64)
        self.grid: PersonGrid | None = None
        self._mog = cv2.createBackgroundSubtractorMOG2(history=config.history, varThreshold=config.var_threshold,
                                                       detectShadows=True)
        self._held: np.ndarray | None = None
        self._frames = 0
        self._previous: np.ndarray | None = None
        self._walkers: list[_Walker] = []
        self._kernel = np.ones((max(1, round(config.close_px * config.scale)),) * 2, np.uint8)
        self._last_mask: np.ndarray | None = None

    @property
    def frame(self) -> PositionFrame:
        return "ground"

    @property
    def last_blobs_px(self) -> np.ndarray:
        """(M, 2) bottom-centre pixels (full resolution) of the latest frame's foreground blobs, before the
        person model (for scoring the stages of the pipeline)."""
        if self._last_mask is None or self.grid is None:
            return np.zeros((0, 2))
        return _blob_bottoms(self._last_mask, self.grid.scale)

    def detect_frame(self, frame: Frame) -> Detections:
        return self.detect(frame.image, frame.t)

    def _grid_for(self, image: np.ndarray) -> PersonGrid:
        h, w = image.shape[:2]
        if self.grid is None:
            c = self.config
            self.grid = person_grid(self.h_uv, w, h, scale=c.scale, step_px=c.step_px,
                                    person_height_m=c.person_height_m, person_width_m=c.person_width_m,
                                    max_m_per_px=c.max_m_per_px)
            if len(self.grid.boxes) == 0:
                raise ConfigError("silhouette detector: no place in the view where a person fits (check the "
                                  "homography and person_height_m)")
        elif self.grid.shape != (int(round(h * self.config.scale)), int(round(w * self.config.scale))):
            raise ConfigError(f"silhouette detector: frame {w}x{h} differs from the first frame's size")
        return self.grid

    def foreground(self, small: np.ndarray, t: float) -> np.ndarray:
        """(rows, cols) 0/1 uint8 foreground at the processing scale (before the closing) of the frame at
        time t (s).

        A person's box is held while they have walked and keep stirring: a standing person moves a little
        (at least `min_motion` of their box changes by `motion_threshold` from frame to frame within
        `hold_still_s`), a ghost (the background a person uncovered, or one MOG2 learned with a person in
        it) does not, and is released to MOG2's learning."""
        c = self.config
        mask = (self._mog.apply(small) == 255).astype(np.uint8)
        held = np.zeros(mask.shape, dtype=np.uint8)
        for walker in self._walkers:
            if not walker.moved:
                continue
            x0, y0, x1, y1 = (int(v) for v in walker.box)
            if self._previous is not None and x1 > x0 and y1 > y0:
                moving = colour_difference(small[y0:y1, x0:x1], self._previous[y0:y1, x0:x1]) > c.motion_threshold
                if moving.mean() >= c.min_motion:
                    walker.stirred_t = t
            if t - walker.stirred_t > c.hold_still_s:
                walker.moved, walker.origin = False, walker.xy
                continue
            dx = (x1 - x0) // 2 + 1
            held[max(0, y0 - 2):y1 + 3, max(0, x0 - dx):x1 + dx] = 1
        self._previous = small
        # the held copy follows MOG2's background except where people are held (refreshed every few frames:
        # rendering MOG2's background image costs as much as its update)
        if self._held is None or self._frames % self.config.refresh_frames == 0:
            learned = self._mog.getBackgroundImage()
            if self._held is None:
                self._held = learned
            else:
                np.copyto(self._held, learned, where=(held == 0)[..., None])
        self._frames += 1
        if held.any():
            x, y, w, h = cv2.boundingRect(held)
            diff = colour_difference(small[y:y + h, x:x + w], self._held[y:y + h, x:x + w])
            sub = mask[y:y + h, x:x + w]
            sub |= (diff > c.hold_threshold).astype(np.uint8) & held[y:y + h, x:x + w]
        return mask

    def detect(self, image: np.ndarray, t: float) -> Detections:
        """The people of one (H, W, 3) BGR uint8 frame taken at time t (s), ground frame."""
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ConfigError(f"silhouette detector: expected an (H, W, 3) uint8 BGR image, got "
                              f"{image.shape} {image.dtype}")
        c = self.config
        grid = self._grid_for(image)
        small = cv2.resize(image, (grid.shape[1], grid.shape[0]), interpolation=cv2.INTER_AREA)
        mask = cv2.morphologyEx(self.foreground(small, t), cv2.MORPH_CLOSE, self._kernel)
        self._last_mask = mask
        feet, fills, ks = [], [], []
        for k, fill in fit_people(mask, grid, c.min_fill, c.max_people):
            if not grid.usable[k]:
                continue
            foot = foot_in_box(mask, grid.boxes[k], grid.scale)
            feet.append(grid.foot_px[k] if foot is None else foot)
            fills.append(fill)
            ks.append(k)
        anchors = np.array(feet, dtype=np.float64).reshape(-1, 2)
        xy = apply_homography(self.h_uv, anchors) if len(anchors) else np.zeros((0, 2))
        self._remember(xy, grid.boxes[ks] if ks else np.zeros((0, 4), dtype=np.int64), t)
        inv = 1.0 / grid.scale
        boxes = grid.boxes[ks].reshape(-1, 4)
        looks = appearance(small, mask, boxes) if ks else np.zeros((0, 6))
        b = boxes.astype(np.float64) * inv
        return Detections(positions=np.c_[xy, np.zeros(len(xy))], confidence=np.clip(np.array(fills), 1e-3, 1.0),
                          frame="ground", boxes_px=np.c_[b[:, :2], b[:, 2:] - b[:, :2]], anchors_px=anchors,
                          height_m=np.full(len(xy), c.person_height_m), width_m=np.full(len(xy), c.person_width_m),
                          appearance=looks)

    def _remember(self, xy: np.ndarray, boxes: np.ndarray, t: float) -> None:
        """Link this frame's people to the previous frame's (nearest within link_m, one each): a person who
        has walked moved_m from where first seen has their box's background held from now on."""
        walkers: list[_Walker] = []
        taken: set[int] = set()
        for p, box in zip(xy, boxes, strict=True):
            origin, moved, stirred = p, False, t
            if self._walkers:
                d = np.array([float(np.linalg.norm(w.xy - p)) for w in self._walkers])
                d[list(taken)] = np.inf
                j = int(np.argmin(d))
                if d[j] < self.config.link_m:
                    taken.add(j)
                    prev = self._walkers[j]
                    origin, moved, stirred = prev.origin, prev.moved, prev.stirred_t
            walkers.append(_Walker(p, origin, moved or float(np.linalg.norm(p - origin)) > self.config.moved_m, box,
                                   stirred))
        self._walkers = walkers


def _blob_bottoms(mask01: np.ndarray, scale: float, min_px: int = 20) -> np.ndarray:
    """(M, 2) bottom-centre pixels (full resolution) of the mask's blobs of at least min_px pixels."""
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask01, connectivity=8)
    s = stats[1:][stats[1:, cv2.CC_STAT_AREA] >= min_px]
    bottom = np.c_[s[:, 0] + s[:, 2] / 2.0, s[:, 1] + s[:, 3]].astype(np.float64)
    return bottom / scale - 0.5 if len(bottom) else np.zeros((0, 2))


# ----------------------------------------------------------------------------------------------------------
# Settings in the agent's config, and the factory


@dataclass(frozen=True)
class SilhouetteSettings(DetectorSettings):
    """`source.detector` with `kind: silhouette`: MOG2 foreground explained by standing-person boxes, for a
    colour camera with a ground `homography` (see the module docstring; what is not here keeps
    `SilhouetteConfig`'s defaults). The person size limits every detector's settings carry are not used:
    the person is the nominal box of person_height_m x person_width_m."""

    kind: Literal["silhouette"] = "silhouette"
    scale: float = bounded(0.5, 0.1, 1.0)  # masks computed at this image scale
    person_height_m: float = bounded(1.75, 0.5, 3.0)  # the nominal person whose box is fitted
    person_width_m: float = bounded(0.45, 0.1, 2.0)
    min_fill: float = bounded(0.4, 0.05, 1.0)  # share of a box that must be foreground
    max_m_per_px: float = bounded(0.2, 0.001, 100.0)  # coarser ground resolution than this is not reported
    hold_threshold: float = bounded(40.0, 1.0, 255.0)  # grey-level difference to a held background
    moved_m: float = bounded(1.0, 0.0, 100.0)  # walked this far: the person's background is held

    path_fields: ClassVar[tuple[str, ...]] = ()


def build(settings: SilhouetteSettings, ctx: DetectorContext) -> SilhouetteDetector:
    """The silhouette detector on the context's homography (only a homography places it)."""
    mapping = ctx.mapping
    inner = getattr(mapping, "inner", mapping)
    if not isinstance(inner, HomographyMapping):
        raise ConfigError("source.detector.kind silhouette: needs a ground `homography` (frame: ground)")
    if ctx.anchor != "foot":
        raise ConfigError("source.detector.kind silhouette: places feet; anchor must be 'foot'")
    cfg = SilhouetteConfig(scale=settings.scale, person_height_m=settings.person_height_m,
                           person_width_m=settings.person_width_m, min_fill=settings.min_fill,
                           max_m_per_px=settings.max_m_per_px, hold_threshold=settings.hold_threshold,
                           moved_m=settings.moved_m)
    return SilhouetteDetector(cfg, inner.h_uv)
