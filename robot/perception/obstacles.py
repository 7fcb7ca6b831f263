"""Obstacle detection of paper 000 (section II.A): blockwise DCT/DWT change detection.

One :class:`ObstacleDetector` per camera. Each frame (grey, float32) goes through:

1. **The reference.** A robot standing still compares against the background model B, the
   mean of its first N frames (eq 1), updated slowly where nothing changed. A moving robot
   compares against the previous frame aligned to the current one by the floor-plane
   homography of the motion between them (:mod:`robot.perception.motion`): without the
   alignment a one-pixel shift floods the map with changed blocks.
2. **Changed blocks** (``kernels.detect_changed_blocks``): per 8x8 block the DCT and Haar
   features, the signed mean difference against the reference and the adaptive thresholds
   lambda1..3 and T1 (eqs 4-13), in the mode the config names ("robust" or "literal").
3. **The appearance cue** (optional): the U-Net's obstacle class. Against an aligned
   reference only what stands up from the floor and moves in the image can differ, which on a
   moving robot is an obstacle's outline, near; the network sees the whole of it. Blocks with
   ``appearance_fraction`` of their pixels of the obstacle class join the changed blocks, and
   those pixels join the mask (docs/detection.md).
4. **Obstacles.** Changed blocks below the horizon are grouped (8-connected); a group is an
   obstacle only if it holds at least ``min_blocks`` blocks and persists: some of its blocks
   were changed in the previous frame too. Inside its blocks the pixel refinement
   (``kernels.refine_mask``) gives a mask, whose lowest row is the ground contact point,
   which the ground-plane geometry turns into the obstacle's distance and width
   (:mod:`robot.perception.ranging`, eqs 14-20).

The detector is stateful (its reference and the previous block map) and runs on one compute
thread at a time: the loop's ``detect`` task awaits each frame before the next.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

import kernels
from robot.config import DetectConfig
from robot.geometry import GroundPlane
from robot.perception.motion import PlanarMotion, floor_homography
from robot.perception.ranging import FloorObstacle, obstacle_on_floor

_OPEN = np.ones((3, 3), np.uint8)
_RING = np.ones((5, 5), np.uint8)
#: a group must have been still this many frames before the ghost test looks at it
GHOST_STILL_FRAMES = 1
#: ... and hold at least this many blocks
GHOST_MIN_BLOCKS = 6


@dataclass(frozen=True, slots=True, eq=False)
class Obstacle:
    """One detected obstacle in one frame.

    ``bbox`` is (u0, v0, u1, v1) in pixels (exclusive ends); ``contact`` the ground contact
    point (u, v); ``floor`` its position on the floor, or ``None`` when the contact point is
    not below the horizon; ``blocks`` how many changed blocks make it; ``by_change`` whether
    change detection found part of it (this frame or the one before), not the appearance cue
    alone.
    """

    bbox: tuple[int, int, int, int]
    contact: tuple[float, float]
    blocks: int
    floor: FloorObstacle | None
    by_change: bool = True


@dataclass(frozen=True, slots=True, eq=False)
class Obstacles:
    """What the detector found in the frame taken at ``t``.

    ``mode`` is "warming" (background model not ready yet), "static" or "moving";
    ``changed`` the (BH, BW) block map (change and appearance cues); ``mask`` the (H, W) uint8
    pixel mask of all obstacles, and ``change_mask`` the part of it the change detection found;
    ``ahead_m`` / ``ahead_sigma_m`` the distance from the sonar's face to the nearest obstacle
    inside the robot's corridor (``None`` if none).
    """

    t: float
    mode: str
    items: tuple[Obstacle, ...]
    changed: np.ndarray
    mask: np.ndarray
    ahead_m: float | None = None
    ahead_sigma_m: float = 0.0
    #: consecutive frames (this one included) with an obstacle ahead
    ahead_frames: int = 0
    change_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.change_mask is None:
            object.__setattr__(self, "change_mask", self.mask)
        self.changed.flags.writeable = False
        self.mask.flags.writeable = False
        self.change_mask.flags.writeable = False


class ChangeDetector:
    """Steps 1 and 2 and the pixel mask: the part shared with background subtraction.

    :meth:`static` compares against the background model (eq 1) and updates it; :meth:`moving`
    against the previous frame aligned by a homography. Both return ``(changed, mask)``: the
    (BH, BW) bool block map and the (H, W) uint8 pixel mask, or ``None`` while warming up.
    """

    def __init__(self, cfg: DetectConfig, shape: tuple[int, int], *, ops: Any = kernels) -> None:
        """``ops`` is the module with the kernels: :mod:`kernels`, or :mod:`kernels.reference`
        for the same stage done the slow way (the bench compares the two)."""
        if shape[0] % 8 or shape[1] % 8:
            raise ValueError(f"change detection needs an image size that is a multiple of 8; got {shape[1]}x{shape[0]}")
        self.cfg = cfg
        self.ops = ops
        self.shape = shape
        self.grid = (shape[0] // 8, shape[1] // 8)
        self.background: np.ndarray | None = None
        self.reference: Any = None
        self.previous: np.ndarray | None = None
        self._warmup: list[np.ndarray] = []
        self._previous_static: np.ndarray | None = None
        #: consecutive frames each block has been still (see :meth:`_absorb`)
        self._still = np.zeros(self.grid, np.int32)
        self._refresh_row = 0
        #: frames compared against this background (the ghost test runs on some of them)
        self._static_frames = 0
        self._sigma_n = 0.0
        self._frames = 0

    def reset(self) -> None:
        """Forget the background and the previous frame (e.g. after the camera was moved)."""
        self.background = None
        self.reference = None
        self.previous = None
        self._previous_static = None
        self._still[:] = 0
        self._warmup = []

    def _noise(self, gray: np.ndarray) -> float:
        if self._frames % self.cfg.noise_every == 0 or self._sigma_n == 0.0:
            self._sigma_n = self.ops.noise_sigma(gray)
        self._frames += 1
        return self._sigma_n

    def _detect(self, gray: np.ndarray, reference: Any, against: np.ndarray,
                first_row: int) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.cfg
        _mean, changed = self.ops.detect_changed_blocks(
            gray, reference, sigma_n=self._noise(gray), n_frames=cfg.background_frames, k_noise=cfg.k_noise
        )
        changed[:first_row] = False
        mask = self.ops.refine_mask(gray, against, changed, threshold=cfg.pixel_threshold, grow=1)
        rows, cols = np.flatnonzero(changed.any(axis=1)), np.flatnonzero(changed.any(axis=0))
        if rows.size:
            # a 5x5 majority (binary median) filter: fills pinholes and drops specks in one pass;
            # the mask is zero beyond the changed blocks grown by one, so only their box is filtered
            h, w = mask.shape
            v0, v1 = max(0, (int(rows[0]) - 2) * 8), min(h, (int(rows[-1]) + 3) * 8)
            u0, u1 = max(0, (int(cols[0]) - 2) * 8), min(w, (int(cols[-1]) + 3) * 8)
            box = mask[v0:v1, u0:u1]
            blurred = cv2.blur(box, (5, 5), borderType=cv2.BORDER_REPLICATE)
            mask[v0:v1, u0:u1] = cv2.threshold(blurred, 127, 255, cv2.THRESH_BINARY)[1]
        return changed, mask

    def static(self, gray: np.ndarray, *, first_row: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
        """Against the background model: the mean (literal) or median (robust) of the first N
        frames (eq 1), then updated with rate ``alpha`` where the mask is clear and
        ``alpha_masked`` where it is not. The warm-up keeps the frames as 8-bit grey levels
        (what the camera gives: the float copies of camera frames are whole numbers)."""
        self.previous = gray
        if self.background is None:
            self._warmup.append(np.clip(np.rint(gray), 0, 255).astype(np.uint8))
            if len(self._warmup) < self.cfg.background_frames:
                return None
            stack = np.stack(self._warmup)
            if self.cfg.mode == "robust":
                # eq 1 reads B = mean of N frames; the robust reading takes the per-pixel median,
                # so someone walking through during the warm-up leaves no ghost behind
                self.background = np.ascontiguousarray(np.median(stack, axis=0).astype(np.float32))
            else:
                self.background = self.ops.background_init(stack)
            self._warmup = []
            self._static_frames = 0
            self.reference = self.ops.ReferenceState(self.background, self.cfg.mode)
        else:
            assert self.reference is not None
            # the background drifts slowly: refresh a band of block rows per frame
            rows = max(1, self.grid[0] // self.cfg.refresh_fraction)
            n = min(rows, self.grid[0] - self._refresh_row)
            self.reference.refresh_rows(self.background, self._refresh_row, n)
            self._refresh_row = (self._refresh_row + n) % self.grid[0]
        previous = self._previous_static
        self._previous_static = gray
        if previous is not None:
            still = self.ops.block_abs_diff(gray, previous) < self.cfg.still_threshold
            self._still = np.where(still, self._still + 1, 0).astype(np.int32)
        changed, mask = self._detect(gray, self.reference, self.background, first_row)
        self._static_frames += 1
        if self.cfg.ghost_ratio > 0 and self._static_frames % self.cfg.ghost_every == 1 % self.cfg.ghost_every and changed.any():
            self._drop_ghosts(gray, changed, mask)
        self.ops.background_update(self.background, gray, mask, self.cfg.alpha, self.cfg.alpha_masked)
        if previous is not None and self.cfg.absorb_frames > 0:
            self._absorb(gray, changed)
        return changed, mask

    def _drop_ghosts(self, gray: np.ndarray, changed: np.ndarray, mask: np.ndarray) -> None:
        """Absorb at once the groups of changed blocks that are *ghosts*: something that stood
        there while the background was built has left. What a ghost uncovers looks like the
        floor around it, what an object that arrived covers does not: a group whose blocks
        now look like the unchanged blocks around it (block mean and the DCT/DWT features),
        much more than the background there did (``ghost_ratio``), joins the background."""
        assert self.background is not None and self.reference is not None
        n, labels, stats, _c = cv2.connectedComponentsWithStats(changed.astype(np.uint8), connectivity=8)
        if n <= 1:
            return
        for g in range(1, n):
            # what something standing in front of the camera leaves behind is large
            if stats[g, cv2.CC_STAT_AREA] < GHOST_MIN_BLOCKS:
                continue
            blocks = labels == g
            # a ghost does not move: only groups that have been still a few frames are checked
            if np.count_nonzero(self._still[blocks] >= GHOST_STILL_FRAMES) * 2 < np.count_nonzero(blocks):
                continue
            ring = (cv2.dilate(blocks.astype(np.uint8), _RING) > 0) & ~changed
            if np.count_nonzero(ring) < 3:
                continue
            # the signatures of the group and its ring only: the blocks' bounding box
            rows, cols = np.flatnonzero((blocks | ring).any(axis=1)), np.flatnonzero((blocks | ring).any(axis=0))
            window = np.s_[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
            pixels = np.s_[rows[0] * 8 : (rows[-1] + 1) * 8, cols[0] * 8 : (cols[-1] + 1) * 8]
            cur = _block_signature(self.ops, np.ascontiguousarray(gray[pixels]))
            bg = _block_signature(self.ops, np.ascontiguousarray(self.background[pixels]))
            inside, around_blocks = blocks[window], ring[window]
            around = cur[around_blocks].mean(axis=0)
            now = np.linalg.norm(cur[inside].mean(axis=0) - around)
            before = np.linalg.norm(bg[inside].mean(axis=0) - around)
            if now < self.cfg.ghost_ratio * before:
                cover = _pixels_of(blocks)
                self.background[cover] = gray[cover]
                changed[blocks] = False
                mask[cover] = 0
                rows = np.flatnonzero(blocks.any(axis=1))
                self.reference.refresh_rows(self.background, int(rows[0]), int(rows[-1] - rows[0] + 1))

    def _absorb(self, gray: np.ndarray, changed: np.ndarray) -> None:
        """A block that differs from the background but has not changed between frames for
        ``absorb_frames`` frames joins the background: an object that stopped, or a ghost the
        outline test missed."""
        ripe = changed & (self._still >= self.cfg.absorb_frames)
        if ripe.any():
            assert self.background is not None and self.reference is not None
            block = _pixels_of(ripe)
            self.background[block] = gray[block]
            self._still[ripe] = 0
            rows = np.flatnonzero(ripe.any(axis=1))
            self.reference.refresh_rows(self.background, int(rows[0]), int(rows[-1] - rows[0] + 1))

    def moving(self, gray: np.ndarray, homography: np.ndarray, *, first_row: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
        """Against the previous frame warped by ``homography`` (current pixel -> previous pixel)."""
        previous, self.previous = self.previous, gray
        self.background, self.reference, self._warmup = None, None, []
        self._previous_static = None
        self._still[:] = 0
        if previous is None:
            return None
        aligned = cv2.warpPerspective(
            previous, homography, (self.shape[1], self.shape[0]),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE,
        )
        return self._detect(gray, self.ops.ReferenceState(aligned, self.cfg.mode), aligned, first_row)


class ObstacleDetector:
    """Blockwise DCT/DWT obstacle detection with a background model or an aligned reference."""

    def __init__(self, cfg: DetectConfig, ground: GroundPlane, *, sonar_x_m: float, half_width_m: float) -> None:
        cam = ground.camera
        self.cfg = cfg
        self.ground = ground
        self.sonar_x_m = sonar_x_m
        self.corridor_m = half_width_m + cfg.corridor_margin_m
        self.shape = (cam.height_px, cam.width_px)
        self.change = ChangeDetector(cfg, self.shape)
        self.grid = self.change.grid
        #: first block row wholly below the horizon
        self.first_row = max(0, int(math.ceil((ground.horizon_v() + 1) / 8)))
        self._previous_changed: np.ndarray | None = None
        #: the change detection's own blocks in the previous frame (with the appearance cue)
        self._previous_by_change: np.ndarray | None = None
        self._ahead_frames = 0
        #: the last obstacle ahead, held while a new background warms up
        self._held: tuple[float, float, float, int] | None = None

    def reset(self) -> None:
        self.change.reset()
        self._previous_changed = None
        self._previous_by_change = None
        self._ahead_frames = 0

    def process(
        self, t: float, gray: np.ndarray, motion: PlanarMotion | None, appearance: np.ndarray | None = None
    ) -> Obstacles:
        """Detect in ``gray`` ((H, W) float32) taken at ``t``; ``motion`` is the robot's motion
        on the floor since the previous frame, or ``None`` when it stood still; ``appearance``
        the (H, W) bool obstacle-class mask of the same frame, or ``None`` (change only)."""
        if gray.shape != self.shape or gray.dtype != np.float32:
            raise ValueError(f"frame must be {self.shape} float32; got {gray.shape} {gray.dtype}")
        if appearance is not None and (appearance.shape != self.shape or appearance.dtype != np.bool_):
            raise ValueError(
                f"appearance mask must be {self.shape} bool; got {appearance.shape} {appearance.dtype}"
            )
        if motion is None:
            result = self.change.static(gray, first_row=self.first_row)
            mode = "static"
        else:
            result = self.change.moving(gray, floor_homography(self.ground, motion), first_row=self.first_row)
            mode = "moving"
        held = self._held
        warm = held is not None and t - held[0] <= self.cfg.hold_s
        if result is None:
            mode = "warming"
            if appearance is None:
                self._previous_changed = None
                if warm:
                    assert held is not None
                    # a new reference is warming up: what was ahead a moment ago is still there
                    return Obstacles(t, mode, (), np.zeros(self.grid, bool), np.zeros(self.shape, np.uint8),
                                     held[1], held[2], held[3])
                self._ahead_frames = 0
                return self._empty(t, mode)
            # no reference yet, but the appearance cue still sees
            result = (np.zeros(self.grid, bool), np.zeros(self.shape, np.uint8))
        changed, change_pixels = result
        mask = change_pixels
        by_change = None
        if appearance is not None:
            by_change = changed if self._previous_by_change is None else changed | self._previous_by_change
            self._previous_by_change = changed
            changed, mask = self._with_appearance(changed, change_pixels, appearance)
        items, obstacle_mask = self._obstacles(changed, mask, by_change)
        self._previous_changed = changed
        ahead, sigma = self._nearest_ahead(items, corroborated=mode == "moving" and self.cfg.corroborate_moving)
        # without the cue the output is change detection's alone
        change_mask = obstacle_mask & change_pixels if appearance is not None else obstacle_mask
        if ahead is None and mode == "warming" and warm:
            assert held is not None
            return Obstacles(t, mode, items, changed, obstacle_mask, held[1], held[2], held[3],
                             change_mask=change_mask)
        self._ahead_frames = self._ahead_frames + 1 if ahead is not None else 0
        if ahead is not None:
            self._held = (t, ahead, sigma, self._ahead_frames)
        return Obstacles(t, mode, items, changed, obstacle_mask, ahead, sigma, self._ahead_frames,
                         change_mask=change_mask)

    def _with_appearance(
        self, changed: np.ndarray, mask: np.ndarray, appearance: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The changed blocks and pixel mask with the obstacle-class pixels below the horizon
        added: a block joins when ``appearance_fraction`` of its pixels are of the class."""
        below = appearance.copy()
        below[: self.first_row * 8] = False
        h, w = self.shape
        # each block's share of obstacle pixels (area averaging over 8x8 is the block mean)
        share = cv2.resize(below.astype(np.float32), (w // 8, h // 8), interpolation=cv2.INTER_AREA)
        blocks = share >= self.cfg.appearance_fraction - 1e-6
        pixels = below & _pixels_of(blocks)
        return changed | blocks, np.where(pixels, np.uint8(255), mask)

    def _empty(self, t: float, mode: str) -> Obstacles:
        return Obstacles(t, mode, (), np.zeros(self.grid, bool), np.zeros(self.shape, np.uint8))

    def _obstacles(
        self, changed: np.ndarray, mask: np.ndarray, by_change: np.ndarray | None = None
    ) -> tuple[tuple[Obstacle, ...], np.ndarray]:
        """Connected groups of changed blocks that persist, with their masks and floor points;
        ``by_change`` the blocks change detection found (``None``: all of them)."""
        previous = self._previous_changed
        near_change = None if by_change is None else cv2.dilate(by_change.astype(np.uint8), _OPEN) > 0
        persistent = np.zeros_like(changed)
        if previous is not None:
            persistent = changed & (cv2.dilate(previous.astype(np.uint8), _OPEN) > 0)
        n, labels, stats, _centroids = cv2.connectedComponentsWithStats(changed.astype(np.uint8), connectivity=8)
        out_mask = np.zeros(self.shape, np.uint8)
        items = []
        for g in range(1, n):
            if stats[g, cv2.CC_STAT_AREA] < self.cfg.min_blocks:
                continue
            group = labels == g
            if not (group & persistent).any():
                continue
            bx, by = stats[g, cv2.CC_STAT_LEFT], stats[g, cv2.CC_STAT_TOP]
            bw, bh = stats[g, cv2.CC_STAT_WIDTH], stats[g, cv2.CC_STAT_HEIGHT]
            u0, v0, u1, v1 = bx * 8, by * 8, (bx + bw) * 8, (by + bh) * 8
            local = group[by : by + bh, bx : bx + bw]
            pixels = _pixels_of(local) & (mask[v0:v1, u0:u1] > 0)
            rows = np.flatnonzero(pixels.any(axis=1))
            # an obstacle stands up from the floor: a sliver (a misaligned tape edge) is not one
            if rows.size < self.cfg.min_height_px or np.count_nonzero(pixels) < self.cfg.min_pixels:
                continue
            bottom = int(rows[-1])
            cols = np.flatnonzero(pixels[bottom])
            contact_u = u0 + float(cols.mean()) + 0.5
            contact_v = v0 + bottom + 1.0
            floor = obstacle_on_floor(
                self.ground, contact_u, contact_v, u0 + float(cols[0]), u0 + float(cols[-1]) + 1.0,
                sonar_x_m=self.sonar_x_m,
            )
            if floor is not None and not self._tall_enough(floor, contact_v, bottom - int(rows[0]) + 1):
                continue
            if floor is not None and not self._wide_enough(floor, int(pixels.sum(axis=1).max())):
                continue
            out_mask[v0:v1, u0:u1][pixels] = 255
            items.append(Obstacle(
                (u0, v0 + int(rows[0]), u1, v0 + bottom + 1), (contact_u, contact_v), int(stats[g, cv2.CC_STAT_AREA]),
                floor, by_change=near_change is None or bool((group & near_change).any()),
            ))
        return tuple(items), out_mask

    def _tall_enough(self, floor: FloorObstacle, contact_v: float, span_rows: int) -> bool:
        """The mask spans the rows an object ``min_height_m`` tall standing at ``floor`` would,
        or every row from its contact point up to the first block row below the horizon."""
        if self.cfg.min_height_m <= 0:
            return True
        top = self.ground.point_to_pixel(floor.x_m, floor.y_m, self.cfg.min_height_m)
        if top is None:
            return True
        need = min(contact_v - top[1], contact_v - self.first_row * 8)
        return span_rows >= need - 1.0

    def _wide_enough(self, floor: FloorObstacle, widest_px: int) -> bool:
        """The mask's widest row spans ``min_width_m`` at the contact point's distance."""
        forward = floor.x_m - self.ground.x_offset_m
        if self.cfg.min_width_m <= 0 or forward <= 0:
            return True
        return widest_px * forward / self.ground.camera.fx >= self.cfg.min_width_m

    def _nearest_ahead(self, items: tuple[Obstacle, ...], *, corroborated: bool = False) -> tuple[float | None, float]:
        """The nearest obstacle in the corridor; with ``corroborated``, of those change
        detection found part of."""
        best: FloorObstacle | None = None
        for item in items:
            if corroborated and not item.by_change:
                continue
            f = item.floor
            if f is None or f.distance_m > self.cfg.max_range_m:
                continue
            # inside the corridor the robot sweeps, counting the obstacle's own half width
            if abs(f.y_m) - f.width_m / 2 > self.corridor_m:
                continue
            if best is None or f.distance_m < best.distance_m:
                best = f
        return (best.distance_m, best.sigma_m) if best is not None else (None, 0.0)




def _pixels_of(blocks: np.ndarray) -> np.ndarray:
    """A (BH, BW) block map as the (8 BH, 8 BW) pixel map of the same blocks."""
    bh, bw = blocks.shape
    return np.broadcast_to(blocks[:, None, :, None], (bh, 8, bw, 8)).reshape(bh * 8, bw * 8)


def _block_signature(ops: Any, x: np.ndarray) -> np.ndarray:
    """Per block of ``x`` ((H, W), multiples of 8): its mean grey level and its seven DCT/DWT
    band features, (H/8, W/8, 8)."""
    means = cv2.resize(x, (x.shape[1] // 8, x.shape[0] // 8), interpolation=cv2.INTER_AREA)
    return np.concatenate([means[..., None], ops.block_features(x, "robust").ev], axis=-1)
