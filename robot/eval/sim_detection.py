"""Obstacle detection measured on simulated drives (``robot eval detection --world NAME``).

The firmware drives the world as in ``robot sim``; its ``detect`` task runs the detector on
every frame with its own motion estimate (dead reckoning from its commands). For each frame
the simulator renders the segmentation labels at the same instant, which gives:

* **Block precision and recall**: the 8x8 blocks below the horizon. A block is an obstacle
  block when at least half its pixels are labelled as an obstacle (any obstacle class);
  detected when at least half its pixels are in the detector's obstacle mask. Blocks that are
  mostly wall are not scored either way (a wall is no obstacle class, but the robot cannot
  drive through it either); floor and tape blocks are negatives. ``blocks`` scores the
  detector's output (change detection with the appearance cue when ``[detect] appearance``
  is on), ``blocks_change`` the part of it the change detection found.
* **Paper 000, Table II**: the detector against OpenCV's KAZE, Harris and Shi-Tomasi
  (good-features-to-track) feature detectors on the same frames and region. Each method's
  points per frame (ours: the centres of its detected obstacle blocks); *accuracy* is the
  fraction of points that lie on obstacles (points on walls not counted), pooled over the
  drive; the *ratio sequence* is eq 30, rs = np / np_i, the points in a frame over the points
  in the frame before, averaged over the frames where both have points; *tracked* is the
  fraction of the previous frame's points that pyramidal Lucas-Kanade flow carries onto a
  point detected in the current frame (within 3 px), the stability the paper's "tracking"
  refers to. ``dctdwt`` is the change detection's blocks, ``dctdwt+segment`` the detector's
  output with the appearance cue.
* **Camera stops**: the obstacle stops of the drive (``safety:obstacle``) for which the
  sonar's newest reading was clear (a valid echo beyond the stop distance): the camera saw
  what the sonar did not, below or beside its cone. Collisions are counted beside them.
"""

from __future__ import annotations

import bisect
import io
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from robot.sim import SimOptions, run_sim

#: segmentation labels (drivers.sim.mjcf.LABELS): obstacles are 5 and above
_WALL = 3
_FIRST_OBSTACLE = 5
BASELINES = ("kaze", "harris", "shi-tomasi")


@dataclass
class _Points:
    on_obstacle: int = 0
    scored: int = 0
    ratios: list[float] = field(default_factory=list)
    tracked: list[float] = field(default_factory=list)
    previous: np.ndarray | None = None

    def add(self, points: np.ndarray, labels: np.ndarray, prev_gray: np.ndarray | None, gray: np.ndarray) -> None:
        if points.size:
            u = np.clip(points[:, 0].astype(int), 0, labels.shape[1] - 1)
            v = np.clip(points[:, 1].astype(int), 0, labels.shape[0] - 1)
            label = labels[v, u]
            scored = label != _WALL
            self.scored += int(np.count_nonzero(scored))
            self.on_obstacle += int(np.count_nonzero(scored & (label >= _FIRST_OBSTACLE)))
        previous = self.previous
        if previous is not None and previous.size and points.size:
            self.ratios.append(points.shape[0] / previous.shape[0])
            if prev_gray is not None:
                moved, status, _err = cv2.calcOpticalFlowPyrLK(
                    prev_gray, gray, previous.astype(np.float32).reshape(-1, 1, 2), None, winSize=(15, 15), maxLevel=2
                )
                ok = status.reshape(-1) == 1
                if ok.any():
                    landed = moved.reshape(-1, 2)[ok]
                    d = np.linalg.norm(landed[:, None, :] - points[None, :, :].astype(np.float32), axis=2)
                    self.tracked.append(float(np.count_nonzero(d.min(axis=1) <= 3.0)) / previous.shape[0])
                else:
                    self.tracked.append(0.0)
        self.previous = points

    def figures(self) -> dict[str, float | None]:
        return {
            "accuracy": round(self.on_obstacle / self.scored, 4) if self.scored else None,
            "ratio_sequence": round(float(np.mean(self.ratios)), 4) if self.ratios else None,
            "tracked": round(float(np.mean(self.tracked)), 4) if self.tracked else None,
            "points": self.scored,
        }


def _baseline_points(name: str, gray: np.ndarray, roi: np.ndarray) -> np.ndarray:
    if name == "kaze":
        keypoints = _KAZE.detect(gray, roi)
        return np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
    corners = cv2.goodFeaturesToTrack(
        gray, maxCorners=200, qualityLevel=0.01, minDistance=5, mask=roi, useHarrisDetector=(name == "harris")
    )
    return corners.reshape(-1, 2) if corners is not None else np.zeros((0, 2), np.float32)


_KAZE = cv2.KAZE_create()


def _block_fraction(mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    return mask.reshape(h // 8, 8, w // 8, 8).mean(axis=(1, 3))


def evaluate_world(world: str, *, duration_s: float = 40.0, seed: int = 0) -> dict[str, Any]:
    frames: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def on_frame(frame: Any, sim_world: Any) -> None:
        frames[round(frame.t, 6)] = (frame.gray.copy(), sim_world.render_labels())

    run = run_sim(
        SimOptions(world=world, duration_s=duration_s, seed=seed, progress=False, plots=False),
        stream=io.StringIO(), on_frame=on_frame,
    )
    detector = run.firmware.detector
    first_row = detector.first_row
    roi = np.zeros(detector.shape, np.uint8)
    roi[first_row * 8 :] = 255
    totals = {"blocks": _Counts(), "blocks_change": _Counts()}
    by_mode: dict[str, _Counts] = {}
    modes: dict[str, int] = {}
    table = {name: _Points() for name in ("dctdwt", "dctdwt+segment", *BASELINES)}
    prev_gray: np.ndarray | None = None
    # while a background warms up only the appearance cue sees: those frames count when it is on
    sees_warming = run.firmware.cfg.detect.appearance != "off"
    for t, obstacles in run.recorder.get("obstacles"):
        entry = frames.get(round(t, 6))
        if entry is None:
            continue
        gray, labels = entry
        modes[obstacles.mode] = modes.get(obstacles.mode, 0) + 1
        if obstacles.mode == "warming" and not sees_warming:
            prev_gray = gray
            continue
        truth = _block_fraction(labels >= _FIRST_OBSTACLE) >= 0.5
        scored = _block_fraction(labels == _WALL) < 0.5
        scored[:first_row] = False
        for key, mask in (("blocks", obstacles.mask), ("blocks_change", obstacles.change_mask)):
            detected = _block_fraction(mask > 0) >= 0.5
            totals[key].add(detected, truth, scored)
            if key == "blocks":
                by_mode.setdefault(obstacles.mode, _Counts()).add(detected, truth, scored)
            name = "dctdwt+segment" if key == "blocks" else "dctdwt"
            rows, cols = np.nonzero(detected & scored)
            table[name].add(np.stack([cols * 8 + 4, rows * 8 + 4], axis=1).astype(np.float32), labels, prev_gray, gray)
        for name in BASELINES:
            table[name].add(_baseline_points(name, gray, roi), labels, prev_gray, gray)
        prev_gray = gray
    return {
        "world": run.spec.name,
        "duration_s": duration_s,
        "seed": seed,
        "appearance": run.firmware.cfg.detect.appearance,
        "distance_m": round(run.world.distance_m, 3),
        "frames": sum(modes.values()),
        "modes": modes,
        **{key: counts.figures() for key, counts in totals.items()},
        "blocks_by_mode": {mode: counts.figures() for mode, counts in by_mode.items()},
        "table2": {name: points.figures() for name, points in table.items()},
        "stops": _stops(run),
    }


def _stops(run: Any) -> dict[str, Any]:
    """The drive's obstacle stops, and those the sonar's newest reading did not call for."""
    from robot.state import RangeState

    threshold = run.firmware.cfg.safety.stop_distance_m
    readings = run.recorder.get("range")
    times = [t for t, _r in readings]
    stops = [t for t, reason in run.firmware.stop_events if reason == "safety:obstacle"]
    camera = 0
    for t in stops:
        i = bisect.bisect_right(times, t) - 1
        if i >= 0:
            reading = readings[i][1]
            if reading.state is RangeState.VALID and reading.range_m is not None and reading.range_m >= threshold:
                camera += 1
    return {"obstacle": len(stops), "camera_only": camera, "collisions": len(run.world.collisions)}


@dataclass
class _Counts:
    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, detected: np.ndarray, truth: np.ndarray, scored: np.ndarray) -> None:
        self.tp += int(np.count_nonzero(detected & truth & scored))
        self.fp += int(np.count_nonzero(detected & ~truth & scored))
        self.fn += int(np.count_nonzero(~detected & truth & scored))

    def figures(self) -> dict[str, Any]:
        p = self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0
        r = self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0
        return {
            "precision": round(p, 4), "recall": round(r, 4),
            "f": round(2 * p * r / (p + r), 4) if p + r else 0.0,
            "tp": self.tp, "fp": self.fp, "fn": self.fn,
        }


def format_world_result(result: dict[str, Any]) -> str:
    lines = [
        f"{result['world']}: {result['frames']} frames ({result['modes']}), {result['distance_m']} m driven, "
        f"appearance cue {result['appearance']}",
    ]
    for key, what in (("blocks", "blocks"), ("blocks_change", "  change only")):
        b = result[key]
        lines.append(
            f"  {what}: precision {b['precision']:.4f}  recall {b['recall']:.4f}  F {b['f']:.4f}"
            f"  (tp {b['tp']}, fp {b['fp']}, fn {b['fn']})"
        )
    stops = result["stops"]
    lines += [
        f"  obstacle stops: {stops['obstacle']}, of them for what the sonar did not see: {stops['camera_only']};"
        f" collisions: {stops['collisions']}",
        "  Table II       accuracy  ratio sequence  tracked  points",
    ]
    for name, row in result["table2"].items():
        def fmt(v: Any) -> str:
            return "-" if v is None else f"{v:.4f}"

        lines.append(f"  {name:<14} {fmt(row['accuracy']):>8}  {fmt(row['ratio_sequence']):>14}  {fmt(row['tracked']):>7}  {row['points']:>6}")
    return "\n".join(lines)
