"""Change detection scored the CDnet way, on any folder in the CDnet layout.

A dataset folder holds ``input/in%06d.jpg`` (or .png), ``groundtruth/gt%06d.png``, ``ROI.bmp``
and ``temporalROI.txt`` ("first last": the frames that are scored). Ground-truth labels: 0
static, 50 shadow (counted as background), 85 outside the region of interest and 170 unknown
(both ignored), 255 motion. Pixels outside ``ROI.bmp`` are ignored too. Every method sees
every frame from the first (so it can learn its background) and is scored on the temporal ROI;
precision, recall and F-measure are over all scored pixels of all scored frames (the CDnet
protocol); ms per frame is the method's own time, decoding excluded.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from robot.config import DetectConfig
from robot.errors import UsageError
from robot.perception.obstacles import ChangeDetector

#: labels of CDnet's ground truth
GT_STATIC, GT_SHADOW, GT_OUTSIDE, GT_UNKNOWN, GT_MOTION = 0, 50, 85, 170, 255


class DatasetError(UsageError):
    """A dataset folder is missing a part, or its parts do not match."""


@dataclass(frozen=True)
class CDnetDataset:
    root: Path
    frames: tuple[Path, ...]
    first: int
    last: int
    roi: np.ndarray
    shape: tuple[int, int]

    def groundtruth(self, index: int) -> np.ndarray:
        path = self.root / "groundtruth" / f"gt{index:06d}.png"
        gt = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gt is None:
            raise DatasetError(f"{path}: missing or unreadable ground truth for frame {index}")
        if gt.shape != self.shape:
            raise DatasetError(f"{path}: ground truth is {gt.shape[1]}x{gt.shape[0]}; the frames are {self.shape[1]}x{self.shape[0]}")
        return gt

    def images(self) -> Iterator[tuple[int, np.ndarray]]:
        for path in self.frames:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise DatasetError(f"{path}: not an image OpenCV can read")
            if image.shape[:2] != self.shape:
                raise DatasetError(f"{path}: frame is {image.shape[1]}x{image.shape[0]}; expected {self.shape[1]}x{self.shape[0]} like the first frame")
            yield _frame_index(path), image


def _frame_index(path: Path) -> int:
    match = re.fullmatch(r"in(\d+)\.(jpg|jpeg|png)", path.name)
    assert match is not None
    return int(match.group(1))


def load_cdnet(root: str | Path) -> CDnetDataset:
    """Check the folder's layout and read its ROI; every problem names the file."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder (expected a CDnet folder with input/, groundtruth/, ROI.bmp, temporalROI.txt)")
    for part in ("input", "groundtruth"):
        if not (root / part).is_dir():
            raise DatasetError(f"{root / part}: missing (a CDnet folder has input/, groundtruth/, ROI.bmp, temporalROI.txt)")
    frames = tuple(sorted(p for p in (root / "input").iterdir() if re.fullmatch(r"in\d+\.(jpg|jpeg|png)", p.name)))
    if not frames:
        raise DatasetError(f"{root / 'input'}: no frames named in000001.jpg, in000002.jpg, ...")
    temporal = root / "temporalROI.txt"
    try:
        fields = temporal.read_text().split()
        first, last = int(fields[0]), int(fields[1])
    except FileNotFoundError:
        raise DatasetError(f"{temporal}: missing (two frame numbers: the first and last scored)") from None
    except (ValueError, IndexError):
        raise DatasetError(f"{temporal}: expected two frame numbers 'first last'; got {temporal.read_text()[:40]!r}") from None
    indices = {_frame_index(p) for p in frames}
    if not (1 <= first <= last) or last > max(indices):
        raise DatasetError(f"{temporal}: scored frames {first}..{last} must lie within the {len(frames)} frames of input/")
    image = cv2.imread(str(frames[0]), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DatasetError(f"{frames[0]}: not an image OpenCV can read")
    roi_path = root / "ROI.bmp"
    roi = cv2.imread(str(roi_path), cv2.IMREAD_GRAYSCALE)
    if roi is None:
        raise DatasetError(f"{roi_path}: missing or unreadable (white = scored region)")
    if roi.shape != image.shape:
        raise DatasetError(f"{roi_path}: ROI is {roi.shape[1]}x{roi.shape[0]}; the frames are {image.shape[1]}x{image.shape[0]}")
    return CDnetDataset(root, frames, first, last, roi > 0, image.shape)


@dataclass
class Score:
    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0

    def add(self, mask: np.ndarray, gt: np.ndarray, roi: np.ndarray) -> None:
        scored = roi & (gt != GT_OUTSIDE) & (gt != GT_UNKNOWN)
        positive = gt == GT_MOTION
        predicted = mask.astype(bool)
        self.tp += int(np.count_nonzero(predicted & positive & scored))
        self.fp += int(np.count_nonzero(predicted & ~positive & scored))
        self.fn += int(np.count_nonzero(~predicted & positive & scored))
        self.tn += int(np.count_nonzero(~predicted & ~positive & scored))

    def figures(self) -> dict[str, float]:
        precision = self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0
        recall = self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0
        f = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        return {"precision": round(precision, 4), "recall": round(recall, 4), "f": round(f, 4)}


Method = Callable[[np.ndarray], np.ndarray]


def dctdwt_method(mode: str, shape: tuple[int, int], cfg: DetectConfig | None = None) -> Method:
    """The paper's detector with a background model (the robot standing still)."""
    cfg = cfg or DetectConfig()
    import dataclasses

    cfg = dataclasses.replace(cfg, mode=mode)
    height, width = shape
    padded = (height + (-height) % 8, width + (-width) % 8)
    detector = ChangeDetector(cfg, padded)
    empty = np.zeros(shape, np.uint8)

    def run(bgr: np.ndarray) -> np.ndarray:
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
        if padded != shape:
            gray = cv2.copyMakeBorder(gray, 0, padded[0] - height, 0, padded[1] - width, cv2.BORDER_REPLICATE)
        result = detector.static(gray)
        if result is None:
            return empty
        return result[1][:height, :width]

    return run


def opencv_method(name: str) -> Method:
    """OpenCV's MOG2 or KNN with their default settings and shadow detection off."""
    if name == "mog2":
        subtractor = cv2.createBackgroundSubtractorMOG2(detectShadows=False)
    elif name == "knn":
        subtractor = cv2.createBackgroundSubtractorKNN(detectShadows=False)
    else:
        raise ValueError(f"`name` must be 'knn' or 'mog2'; got {name!r}")

    def run(bgr: np.ndarray) -> np.ndarray:
        return subtractor.apply(bgr)

    return run


METHODS = ("dctdwt", "dctdwt-literal", "mog2", "knn")


def _runners(methods: tuple[str, ...], shape: tuple[int, int], cfg: DetectConfig | None) -> dict[str, Method]:
    """Each named method, ready for frames of ``shape`` (the kernels compiled or loaded first)."""
    if any(name.startswith("dctdwt") for name in methods):
        import kernels

        kernels.warm_up()  # compile (or load from Numba's cache) before anything is timed
    runners: dict[str, Method] = {}
    for name in methods:
        if name == "dctdwt":
            runners[name] = dctdwt_method("robust", shape, cfg)
        elif name == "dctdwt-literal":
            runners[name] = dctdwt_method("literal", shape, cfg)
        elif name in ("mog2", "knn"):
            runners[name] = opencv_method(name)
        else:
            raise UsageError(f"`--method` must be one of {', '.join(METHODS)}; got {name!r}")
    return runners


def evaluate_cdnet(root: str | Path, *, methods: tuple[str, ...] = METHODS, cfg: DetectConfig | None = None) -> dict:
    dataset = load_cdnet(root)
    runners = _runners(methods, dataset.shape, cfg)
    scores = {name: Score() for name in runners}
    elapsed = {name: 0.0 for name in runners}
    frames = 0
    for index, image in dataset.images():
        gt = dataset.groundtruth(index) if dataset.first <= index <= dataset.last else None
        frames += 1
        for name, run in runners.items():
            t0 = time.perf_counter()
            mask = run(image)
            elapsed[name] += time.perf_counter() - t0
            if gt is not None:
                scores[name].add(mask > 127, gt, dataset.roi)
    return {
        "dataset": str(dataset.root),
        "frames": frames,
        "scored_frames": f"{dataset.first}..{dataset.last}",
        "methods": {
            name: {**scores[name].figures(), "ms_per_frame": round(elapsed[name] / frames * 1e3, 3)}
            for name in runners
        },
    }


def evaluate_video(path: str | Path, *, methods: tuple[str, ...] = METHODS, cfg: DetectConfig | None = None) -> dict:
    """Any video OpenCV reads, without ground truth (a static camera): per method the fraction
    of frames with a detection (a mask of at least ``min_pixels`` pixels, once the method's
    background is built) and its ms per frame."""
    cfg = cfg or DetectConfig()
    path = Path(path)
    capture = cv2.VideoCapture(str(path))
    ok, image = capture.read()
    if not ok:
        raise DatasetError(f"{path}: not a video OpenCV can read")
    shape = image.shape[:2]
    runners = _runners(methods, shape, cfg)
    hits = {name: 0 for name in runners}
    elapsed = {name: 0.0 for name in runners}
    frames = 0
    while ok:
        frames += 1
        for name, run in runners.items():
            t0 = time.perf_counter()
            mask = run(image)
            elapsed[name] += time.perf_counter() - t0
            # the first background_frames frames build every method's background
            if frames > cfg.background_frames and np.count_nonzero(mask > 127) >= cfg.min_pixels:
                hits[name] += 1
        ok, image = capture.read()
    scored = max(frames - cfg.background_frames, 0)
    return {
        "video": str(path),
        "frames": frames,
        "scored_frames": scored,
        "size": [shape[1], shape[0]],
        "methods": {
            name: {
                "detection_fraction": round(hits[name] / scored, 4) if scored else 0.0,
                "ms_per_frame": round(elapsed[name] / frames * 1e3, 3),
            }
            for name in runners
        },
    }
