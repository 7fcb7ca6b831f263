"""``robot train detector``: a compact one-stage obstacle detector for the Pi.

In the spirit of paper 002's GhostNet-YOLOv5s, scaled down to the Pi 4's budget: the input
is the camera frame resized to ``--size`` (240 x 176 by default, the shipped model's; RGB, [0, 1]); a GhostNet backbone (a stride-2 stem,
five Ghost bottlenecks with depthwise stride-2 convolutions and squeeze-excitation) reaches
stride 16, a global-context term is added there, and a one-step FPN brings it back to
stride 8, where one anchor-free head (FCOS-style) predicts per cell the class logits, the
centre-ness and the distances to the box's four sides. ``--strides 8,4`` adds a second FPN step
onto the backbone's stride-4 features with its own head for the small boxes (longer side under
``SMALL_BOX_PX`` input pixels; the larger ones stay at stride 8, FCOS's assignment by size).
The graph itself decodes them to boxes in input pixels (``boxes``: batch x cells x 4, 432
cells at 192x144 and stride 8, the stride-4 cells after the stride-8 ones) and scores
(``scores``: batch x cells x classes, sqrt(sigmoid(class) * sigmoid(centre-ness))); the
runtime (:mod:`robot.perception.detector`) thresholds and runs NMS.

Targets: a cell is positive for a box when its centre lies inside the box and within 1.5
cells of the box's centre (the cell holding the centre always is); a cell claimed by two boxes
takes the smaller. Losses: sigmoid focal loss on the classes (alpha 0.25, gamma 2), GIoU on
the positive cells' boxes weighted by their centre-ness target, BCE on the centre-ness.
AdamW, one-cycle schedule, horizontal flips. ``--progressive 192x144:4,256x192:2`` trains the
first epochs at smaller inputs (progressive resizing: the network is fully convolutional, so
only the grid of cell centres changes), which buys a larger final input for the same time. Objects with a side under ``MIN_SIDE_PX`` pixels
are not taught (nor counted as misses by ``robot eval detector``).
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from robot.errors import UsageError
from robot.perception.detector import IOU_THRESHOLD, SCORE_THRESHOLD, preprocess

if TYPE_CHECKING:
    from robot.learn.dataset import Dataset

#: the network's input (width, height) where a function is not given one
INPUT_SIZE = (192, 144)
STRIDE = 8
#: ``robot train detector``'s defaults: the shipped model's recipe (models/detector.json,
#: ``training.command``), so a retraining on one's own data starts from what was measured
DEFAULT_EPOCHS = 5
DEFAULT_SIZE = "240x176"
DEFAULT_STRIDES = "8,4"
#: ``--progressive`` when not given, (input size, epochs): the first epoch at 192x144, if that
#: is smaller than ``--size`` and leaves epochs at ``--size``; ``--progressive none`` trains
#: every epoch at ``--size``
DEFAULT_PROGRESSIVE: tuple[tuple[int, int], int] = ((192, 144), 1)
#: ``--strides``: the head's scales, the stride-8 one always; 4 adds the small-box branch
STRIDE_CHOICES: tuple[tuple[int, ...], ...] = ((8,), (8, 4))
#: with the stride-4 branch, a box whose longer side is under this (input pixels) is taught
#: there, the others at stride 8
SMALL_BOX_PX = 32.0
#: an object box with a side below this (camera pixels) is neither taught nor scored (an
#: "ignore" region in the COCO sense); the renderer already drops objects under 20 pixels
MIN_SIDE_PX = 6.0
CENTRE_RADIUS = 1.5


# -- data ---------------------------------------------------------------------------------------


def parse_size(text: str) -> tuple[int, int]:
    """``--size WxH``: multiples of 16 (the backbone's deepest stride) in [64, 640]."""
    from robot.learn.common import parse_input_size

    return parse_input_size(text, multiple=16, lo=64, hi=640, example="192x144")


def default_progressive(size: tuple[int, int], epochs: int) -> str:
    """What ``--progressive`` means when it is not given (:data:`DEFAULT_PROGRESSIVE`, or none)."""
    (w, h), count = DEFAULT_PROGRESSIVE
    smaller = w <= size[0] and h <= size[1] and (w, h) != size
    return f"{w}x{h}:{count}" if smaller and epochs > count else "none"


def parse_progressive(text: str | None, size: tuple[int, int], epochs: int) -> list[tuple[int, int]]:
    """``--progressive WxH:N[,WxH:N...]``: the input size of each epoch, the listed sizes for
    their epochs first, ``size`` for the rest (at least one epoch). ``none`` (or nothing) is
    every epoch at ``size``; None is :func:`default_progressive`."""
    if text is None:
        text = default_progressive(size, epochs)
    if text.strip().lower() == "none":
        return [size] * epochs
    plan: list[tuple[int, int]] = []
    for part in text.split(","):
        if not part.strip():
            continue
        spec, sep, count = part.strip().rpartition(":")
        if not sep or not count.isdigit() or int(count) < 1:
            raise UsageError(f"`--progressive`: expected WxH:EPOCHS[,WxH:EPOCHS], e.g. 192x144:4; got {part!r}")
        w, h = parse_size(spec)
        if w > size[0] or h > size[1]:
            raise UsageError(f"`--progressive`: {spec} is larger than --size {size[0]}x{size[1]}; "
                             "the early sizes must not exceed the final one")
        plan += [(w, h)] * int(count)
    if len(plan) >= epochs:
        raise UsageError(f"`--progressive`: {len(plan)} epochs at smaller sizes leave none of the {epochs} "
                         f"(--epochs) at --size {size[0]}x{size[1]}")
    return plan + [size] * (epochs - len(plan))


def parse_strides(text: str) -> tuple[int, ...]:
    """``--strides 8`` (one head) or ``8,4`` (plus the stride-4 branch for small boxes)."""
    try:
        strides = tuple(int(v) for v in text.split(","))
    except ValueError:
        strides = ()
    if strides not in STRIDE_CHOICES:
        allowed = " or ".join(",".join(map(str, c)) for c in STRIDE_CHOICES)
        raise UsageError(f"`--strides` must be {allowed}; got {text!r}")
    return strides


def grid_centres(size: tuple[int, int], strides: tuple[int, ...] = (STRIDE,)) -> np.ndarray:
    """The head's cell centres (cells, 2) x y in input pixels, row by row, one level after
    the other in the order of ``strides``."""
    levels = []
    for s in strides:
        w, h = size[0] // s, size[1] // s
        ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        levels.append(np.stack([xs, ys], -1).reshape(-1, 2) * s + s / 2)
    return np.concatenate(levels).astype(np.float32)


def cell_strides(size: tuple[int, int], strides: tuple[int, ...] = (STRIDE,)) -> np.ndarray:
    """Per cell of :func:`grid_centres` its level's stride (cells,)."""
    return np.concatenate([np.full((size[0] // s) * (size[1] // s), s, np.float32) for s in strides])


def gt_objects(record: dict[str, Any], classes: list[str], source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frame's boxes (M, 4) in camera pixels, class indices (M,) and ignore flags (M,)."""
    boxes, cls, ignore = [], [], []
    for obj in record.get("objects", []):
        name = obj.get("class")
        if name not in classes:
            raise UsageError(f"{source}: frame {record.get('frame')!r}: object class {name!r} is not one of the "
                             f"dataset's obstacle_classes {classes}")
        x0, y0, x1, y1 = (float(v) for v in obj["bbox"])
        boxes.append([x0, y0, x1, y1])
        cls.append(classes.index(name))
        ignore.append(min(x1 - x0, y1 - y0) < MIN_SIDE_PX)
    return (np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(cls, np.int64), np.asarray(ignore, bool))


def load_split(dataset: Dataset, split: str, classes: list[str], limit: int | None = None,
               size: tuple[int, int] = INPUT_SIZE) -> dict[str, Any]:
    """Every frame of ``split`` as preprocessed uint8 images (N, H, W, 3 RGB at ``size``) with
    its boxes scaled to the input. The images go straight into one preallocated array (a list
    of frames stacked at the end would hold them twice: 18 GB for sim-v6's 59500 at 256x192)."""
    records = list(itertools.islice(dataset.frames(split), limit))
    images = np.empty((len(records), size[1], size[0], 3), np.uint8)
    boxes, cls, ignore, paths = [], [], [], []
    for i, rec in enumerate(records):
        path = rec.rgb_path
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UsageError(f"{path}: cannot read the frame's image")
        b, c, ig = gt_objects(rec.raw, classes, str(rec.episode / "index.jsonl"))
        scale = np.array([size[0] / bgr.shape[1], size[1] / bgr.shape[0]] * 2, np.float32)
        tensor = preprocess(bgr, size)[0]
        images[i] = np.round(tensor.transpose(1, 2, 0) * 255).astype(np.uint8)
        boxes.append(b * scale)
        cls.append(c)
        ignore.append(ig)
        paths.append(path)
    return {"images": images, "boxes": boxes, "classes": cls, "ignore": ignore, "paths": paths}


# -- the network --------------------------------------------------------------------------------


def build_detector(num_classes: int, size: tuple[int, int] = INPUT_SIZE, strides: tuple[int, ...] = (STRIDE,)) -> Any:
    import torch
    from torch import nn
    from torch.nn import functional as F

    def conv_bn(cin: int, cout: int, k: int = 1, s: int = 1, groups: int = 1, act: bool = True) -> nn.Sequential:
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout)]
        if act:
            layers.append(nn.ReLU(inplace=True))
        return nn.Sequential(*layers)

    class Ghost(nn.Module):
        """GhostNet's module: half the channels from a 1x1 conv, the other half cheap depthwise 3x3."""

        def __init__(self, cin: int, cout: int, act: bool = True) -> None:
            super().__init__()
            half = math.ceil(cout / 2)
            self.primary = conv_bn(cin, half, 1, act=act)
            self.cheap = conv_bn(half, half, 3, groups=half, act=act)
            self.cout = cout

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = self.primary(x)
            return torch.cat([y, self.cheap(y)], 1)[:, : self.cout]

    class SqueezeExcite(nn.Module):
        def __init__(self, ch: int) -> None:
            super().__init__()
            self.reduce = nn.Conv2d(ch, max(8, ch // 4), 1)
            self.expand = nn.Conv2d(max(8, ch // 4), ch, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            w = F.adaptive_avg_pool2d(x, 1)
            return x * F.hardsigmoid(self.expand(F.relu(self.reduce(w))))

    class GhostBottleneck(nn.Module):
        def __init__(self, cin: int, mid: int, cout: int, k: int = 3, s: int = 1, se: bool = False) -> None:
            super().__init__()
            layers: list[nn.Module] = [Ghost(cin, mid)]
            if s > 1:
                layers.append(conv_bn(mid, mid, k, s, groups=mid, act=False))
            if se:
                layers.append(SqueezeExcite(mid))
            layers.append(Ghost(mid, cout, act=False))
            self.body = nn.Sequential(*layers)
            self.short = (nn.Identity() if s == 1 and cin == cout else
                          nn.Sequential(conv_bn(cin, cin, k, s, groups=cin, act=False), conv_bn(cin, cout, 1, act=False)))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.body(x) + self.short(x)

    class Head(nn.Module):
        """One level of the FPN: two depthwise-separable 3x3 blocks, then per cell the class
        logits, the distances to the box's four sides and the centre-ness (before their
        activations); returns the fused features too (the next, finer level builds on them)."""

        def __init__(self, ch: int, stride: int) -> None:
            super().__init__()
            self.fuse = nn.Sequential(conv_bn(ch, ch, 3, groups=ch), conv_bn(ch, ch, 1),
                                      conv_bn(ch, ch, 3, groups=ch), conv_bn(ch, ch, 1))
            # per cell: the class logits, the distances to the four sides, the centre-ness (one
            # convolution: one kernel and one layout change at run time instead of three)
            self.pred = nn.Conv2d(ch, num_classes + 5, 1)
            with torch.no_grad():
                self.pred.bias[:num_classes] = -math.log(99.0)  # prior 0.01 (focal loss)
            self.stride = stride

        def forward(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """The fused features and (N, classes + 5, H x W) before the activations."""
            f = self.fuse(p)
            return f, self.pred(f).flatten(2)

    class GhostDetector(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.stem = conv_bn(3, 16, 3, 2)                                   # /2
            self.c3 = nn.Sequential(GhostBottleneck(16, 32, 24, 3, 2),          # /4
                                    GhostBottleneck(24, 64, 32, 3, 1),
                                    GhostBottleneck(32, 96, 48, 5, 2, se=True))  # /8
            self.c4 = nn.Sequential(GhostBottleneck(48, 144, 64, 5, 2, se=True),  # /16
                                    GhostBottleneck(64, 192, 96, 5, 1, se=True))
            self.context = conv_bn(96, 96, 1)
            self.lat4 = conv_bn(96, 64, 1)
            self.lat3 = conv_bn(48, 64, 1)
            self.head8 = Head(64, STRIDE)
            # the stride-4 branch: the stride-8 features brought onto c3's first stage
            self.lat2 = conv_bn(32, 32, 1) if 4 in strides else None
            self.down = conv_bn(64, 32, 1) if 4 in strides else None
            self.head4 = Head(32, 4) if 4 in strides else None
            # not in the state dict: the same weights serve any input size (--export-size)
            self.register_buffer("centres", torch.from_numpy(grid_centres(size, strides)), persistent=False)

        def raw(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            """Per cell (stride-8 cells, then stride-4 ones) the class logits (N, A, classes),
            the distances to the box's sides in input pixels (N, A, 4, softplus x the level's
            stride) and the centre-ness logit (N, A)."""
            c2 = self.c3[1](self.c3[0](self.stem(x)))  # stride 4, 32 channels
            c3 = self.c3[2](c2)
            c4 = self.c4(c3)
            c4 = c4 + self.context(F.adaptive_avg_pool2d(c4, 1))
            p3 = self.lat3(c3) + F.interpolate(self.lat4(c4), size=c3.shape[-2:], mode="nearest")
            f, out = self.head8(p3)
            levels = [(out, self.head8.stride)]
            if self.head4 is not None:
                _, fine = self.head4(self.lat2(c2) + F.interpolate(self.down(f), size=c2.shape[-2:], mode="nearest"))
                levels.append((fine, self.head4.stride))
            cells = torch.cat([o for o, _ in levels], 2).transpose(1, 2)  # (N, A, classes + 5)
            stride = torch.cat([torch.full((o.shape[2], 1), float(s), dtype=cells.dtype) for o, s in levels])
            nc = num_classes
            return cells[..., :nc], F.softplus(cells[..., nc:nc + 4]) * stride, cells[..., nc + 4]

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            cls, ltrb, ctr = self.raw(x)
            c = self.centres
            # x0 y0 x1 y1 = (cx, cy, cx, cy) + (-l, -t, r, b): one multiply-add, not four gathers
            sides = torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=ltrb.dtype)
            boxes = torch.cat([c, c], 1) + ltrb * sides
            scores = torch.sqrt(torch.sigmoid(cls) * torch.sigmoid(ctr)[..., None])
            return boxes, scores

    return GhostDetector()


def joined_heads(stored: dict[str, np.ndarray]) -> None:
    """A detector file of the older graph (three 1x1 convolutions per head, ``cls``, ``reg`` and
    ``ctr``) as the current one (``pred``: their outputs in that order), in place, for
    :func:`robot.learn.common.load_onnx_weights`."""
    for head in ("head8", "head4"):
        parts = [f"{head}.{name}" for name in ("cls", "reg", "ctr")]
        if all(f"{p}.weight" in stored and f"{p}.bias" in stored for p in parts):
            for end in ("weight", "bias"):
                stored[f"{head}.pred.{end}"] = np.concatenate([stored.pop(f"{p}.{end}") for p in parts])


def assign(centres: np.ndarray, boxes: np.ndarray, classes: np.ndarray,
           size: tuple[int, int], strides: tuple[int, ...] = (STRIDE,)) -> tuple[np.ndarray, np.ndarray]:
    """Per cell (``centres`` of the ``size`` input's grid, :func:`grid_centres`) the index of
    the box it learns (-1: background) and its class (-1). With two levels each box is taught
    at one: stride 4 if its longer side is under ``SMALL_BOX_PX``, else stride 8."""
    n = len(centres)
    if not len(boxes):
        return np.full(n, -1), np.full(n, -1)
    longest = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    box_stride = np.where(longest < SMALL_BOX_PX, min(strides), max(strides)).astype(np.float32)
    per_cell = cell_strides(size, strides)[:, None]
    cx, cy = centres[:, 0:1], centres[:, 1:2]
    bx, by = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    inside = (cx > boxes[:, 0]) & (cx < boxes[:, 2]) & (cy > boxes[:, 1]) & (cy < boxes[:, 3])
    r = CENTRE_RADIUS * per_cell
    near = (np.abs(cx - bx) < r) & (np.abs(cy - by) < r)
    positive = inside & near & (per_cell == box_stride[None, :])
    # the cell holding the box's centre, at the box's level, always learns it (tiny boxes)
    offset = 0
    for s in strides:
        w, h = size[0] // s, size[1] // s
        mine = np.flatnonzero(box_stride == s)
        col = np.clip((bx[mine] // s).astype(int), 0, w - 1)
        row = np.clip((by[mine] // s).astype(int), 0, h - 1)
        positive[offset + row * w + col, mine] = True
        offset += w * h
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    cost = np.where(positive, area[None, :], np.inf)
    best = np.argmin(cost, axis=1)
    index = np.where(np.isfinite(cost[np.arange(n), best]), best, -1)
    return index, np.where(index >= 0, classes[np.maximum(index, 0)], -1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    (early_w, early_h), early_epochs = DEFAULT_PROGRESSIVE
    parser.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS, help=f"training epochs (default {DEFAULT_EPOCHS})")
    parser.add_argument("--batch", type=int, default=32, help="batch size (default 32)")
    parser.add_argument("--lr", type=float, default=0.003, help="AdamW peak learning rate (default 0.003)")
    parser.add_argument("--limit", type=int, default=None, help="use at most this many frames per split (quick runs)")
    parser.add_argument("--size", default=DEFAULT_SIZE,
                        help=f"network input WxH, multiples of 16 (default {DEFAULT_SIZE})")
    parser.add_argument("--export-size", default=None, metavar="WxH",
                        help="export the trained network at this input (multiples of 16; the network is fully "
                             "convolutional; default --size)")
    parser.add_argument("--from-onnx", type=Path, default=None, metavar="FILE",
                        help="do not train: export again the weights of FILE (a model this command wrote; its card "
                             "gives the training record) in the current graph and at --export-size, and score it")
    parser.add_argument("--strides", default=DEFAULT_STRIDES, help=f"the head's scales: 8 or 8,4 (default {DEFAULT_STRIDES}: "
                        f"a stride-4 branch for boxes under {SMALL_BOX_PX:g} px on their longer side)")
    parser.add_argument("--progressive", default=None, metavar="WxH:N[,WxH:N]",
                        help="progressive resizing: the first N epochs at the smaller input WxH, then --size "
                             f"(e.g. 192x144:4,256x192:2; default {early_w}x{early_h}:{early_epochs} when that is "
                             "smaller than --size, `none`: every epoch at --size)")


def _batch_targets(torch: Any, centres: np.ndarray, boxes: list[np.ndarray], classes: list[np.ndarray],
                   ignore: list[np.ndarray], flips: np.ndarray, num_classes: int,
                   size: tuple[int, int], strides: tuple[int, ...] = (STRIDE,)) -> tuple[Any, Any, Any]:
    """Class targets (B, A, C), box targets (B, A, 4) and the positive mask (B, A)."""
    cls_t = np.zeros((len(boxes), len(centres), num_classes), np.float32)
    box_t = np.zeros((len(boxes), len(centres), 4), np.float32)
    pos = np.zeros((len(boxes), len(centres)), bool)
    for i, (b, c, ig) in enumerate(zip(boxes, classes, ignore, strict=True)):
        b, c = b[~ig], c[~ig]
        if flips[i]:
            b = np.column_stack([size[0] - b[:, 2], b[:, 1], size[0] - b[:, 0], b[:, 3]])
        index, label = assign(centres, b, c, size, strides)
        mask = index >= 0
        pos[i] = mask
        cls_t[i, mask, label[mask]] = 1.0
        box_t[i, mask] = b[index[mask]]
    return torch.from_numpy(cls_t), torch.from_numpy(box_t), torch.from_numpy(pos)


def focal_loss(torch: Any, logits: Any, targets: Any, alpha: float = 0.25, gamma: float = 2.0) -> Any:
    """Sigmoid focal loss (Lin et al. 2017), summed."""
    p = torch.sigmoid(logits)
    ce = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    weight = (alpha * targets + (1 - alpha) * (1 - targets)) * (1 - p_t) ** gamma
    return (weight * ce).sum()


def giou(torch: Any, a: Any, b: Any) -> Any:
    """Generalised IoU of paired boxes (N, 4) x0 y0 x1 y1."""
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt, rb = torch.maximum(a[:, :2], b[:, :2]), torch.minimum(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    union = area_a + area_b - inter
    iou = inter / union.clamp(min=1e-6)
    hull = (torch.maximum(a[:, 2:], b[:, 2:]) - torch.minimum(a[:, :2], b[:, :2])).clamp(min=0).prod(1)
    return iou - (hull - union) / hull.clamp(min=1e-6)


def centreness(torch: Any, centres: Any, boxes: Any) -> Any:
    """FCOS's centre-ness of cell centres (N, 2) in their boxes (N, 4)."""
    left, t = centres[:, 0] - boxes[:, 0], centres[:, 1] - boxes[:, 1]
    r, b = boxes[:, 2] - centres[:, 0], boxes[:, 3] - centres[:, 1]
    lr = torch.stack([left, r], 1).clamp(min=1e-3)
    tb = torch.stack([t, b], 1).clamp(min=1e-3)
    return torch.sqrt((lr.min(1).values / lr.max(1).values) * (tb.min(1).values / tb.max(1).values))


def train(args: argparse.Namespace) -> dict[str, Any]:
    from robot.learn.common import (
        require_torch,
        seed_everything,
    )

    torch = require_torch()
    for flag, value in (("--epochs", args.epochs), ("--batch", args.batch)):
        if value < 1:
            raise UsageError(f"{flag} must be at least 1; got {value}")
    size = parse_size(args.size)
    export_size = parse_size(args.export_size) if args.export_size else size
    plan = parse_progressive(args.progressive, size, args.epochs)
    strides = parse_strides(args.strides)
    from robot.learn.dataset import index_hash, open_dataset

    if args.from_onnx is not None:
        return _export_again(args, export_size)

    dataset = open_dataset(args.data)
    meta = dataset.meta
    classes = list(meta.get("obstacle_classes") or [])
    if not classes:
        raise UsageError(f"{args.data}/dataset.json: `obstacle_classes` must list the detector's classes; got {classes!r}")
    train_set = load_split(dataset, "train", classes, args.limit, size)
    val_frames = dataset.count("val")  # scored from disk at the end, not loaded
    if args.limit is not None:
        val_frames = min(val_frames, args.limit)
    if len(train_set["images"]) < 2:
        raise UsageError(f"{args.data}: the train split has {len(train_set['images'])} frames; the detector needs at least 2")
    seed_everything(args.seed, args.threads)
    model = build_detector(len(classes), size, strides)
    # NHWC halves the time of PyTorch's CPU depthwise convolutions (measured: 1.45 -> 0.74 s per
    # batch of 32 at 256x192 on one thread); the export goes back to the default layout
    model = model.to(memory_format=torch.channels_last)
    optimiser = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=5e-4)
    steps = args.epochs * math.ceil(len(train_set["images"]) / args.batch)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=args.lr, total_steps=steps, pct_start=0.1)
    rng = np.random.default_rng(args.seed)
    history = []
    for _epoch, epoch_size in enumerate(plan):
        model.train()
        centres_np = grid_centres(epoch_size, strides)
        centres_t = torch.from_numpy(centres_np)
        box_scale = np.array([epoch_size[0] / size[0], epoch_size[1] / size[1]] * 2, np.float32)
        order = rng.permutation(len(train_set["images"]))
        total = 0.0
        for start in range(0, len(order), args.batch):
            idx = order[start : start + args.batch]
            flips = rng.random(len(idx)) < 0.5
            images = train_set["images"][idx]
            images = np.where(flips[:, None, None, None], images[:, :, ::-1], images)
            if epoch_size != size:  # as the runtime's preprocess would resize the frame
                images = np.stack([cv2.resize(im, epoch_size, interpolation=cv2.INTER_AREA) for im in images])
            x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0  # NHWC in memory
            cls_t, box_t, pos = _batch_targets(
                torch, centres_np, [train_set["boxes"][i] * box_scale for i in idx], [train_set["classes"][i] for i in idx],
                [train_set["ignore"][i] for i in idx], flips, len(classes), epoch_size, strides)
            cls, ltrb, ctr = model.raw(x)
            n_pos = max(1.0, float(pos.sum()))
            loss = focal_loss(torch, cls, cls_t) / n_pos
            if pos.any():
                c = centres_t[None].expand(len(idx), -1, -1)[pos]
                pred = torch.stack([c[:, 0] - ltrb[pos][:, 0], c[:, 1] - ltrb[pos][:, 1],
                                    c[:, 0] + ltrb[pos][:, 2], c[:, 1] + ltrb[pos][:, 3]], -1)
                target_ctr = centreness(torch, c, box_t[pos])
                loss = loss + ((1 - giou(torch, pred, box_t[pos])) * target_ctr).sum() / target_ctr.sum().clamp(min=1e-6)
                loss = loss + torch.nn.functional.binary_cross_entropy_with_logits(ctr[pos], target_ctr)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item() * len(idx)
        history.append(round(total / len(order), 4))
        print(f"detector epoch {_epoch + 1}/{args.epochs} at {epoch_size[0]}x{epoch_size[1]}: loss {history[-1]}",
              file=sys.stderr, flush=True)
    model = model.to(memory_format=torch.contiguous_format).eval()
    training = {"epochs": args.epochs, "batch": args.batch, "optimiser": "AdamW (weight decay 5e-4)", "lr": args.lr,
                "schedule": "one-cycle", "loss": "focal (classes) + centre-ness-weighted GIoU (boxes) + BCE (centre-ness)",
                "augment": "horizontal flip", "input_sizes": [f"{w}x{h}" for w, h in plan], "seed": args.seed,
                "loss_history": history,
                "architecture": "GhostNet backbone to stride 16 + global context, FPN to stride 8"
                                + (f" and 4 (boxes under {SMALL_BOX_PX:g} px there)" if 4 in strides else "")
                                + ", FCOS-style head per stride"}
    dataset_card = {"path": str(args.data), "format": meta.get("format"),
                    "hash": meta.get("hash") or index_hash(Path(args.data)), "splits": meta.get("splits", {}),
                    "frames": {"train": len(train_set["images"]), "val": val_frames},
                    "ignored": f"boxes with a side < {MIN_SIDE_PX} px", "limit": args.limit}
    return _export_and_score(args, dataset, model, classes, strides, export_size, training, dataset_card, val_frames)


def _export_again(args: argparse.Namespace, export_size: tuple[int, int]) -> dict[str, Any]:
    """``--from-onnx FILE``: FILE's weights in a network built from its card, exported again."""
    from robot.learn.common import load_onnx_weights, reexport_record
    from robot.learn.dataset import open_dataset

    card, training = reexport_record(args.from_onnx, "detector", args.data)
    strides = tuple(int(s) for s in card.preprocess.get("strides", [STRIDE]))
    classes = list(card.classes)
    model = build_detector(len(classes), export_size, strides)
    load_onnx_weights(model, args.from_onnx, convert=joined_heads)
    dataset = open_dataset(args.data)
    if list(dataset.meta.get("obstacle_classes") or []) != classes:
        raise UsageError(f"--data {args.data}: obstacle_classes {dataset.meta.get('obstacle_classes')} differ from "
                         f"{args.from_onnx}'s classes {classes}")
    # the validation figures stay those of the training's own val split
    return _export_and_score(args, dataset, model, classes, strides, export_size, training, dict(card.dataset), 0,
                             val_metrics=card.metrics.get("val"))


def _export_and_score(args: argparse.Namespace, dataset: Any, model: Any, classes: list[str], strides: tuple[int, ...],
                      size: tuple[int, int], training: dict[str, Any], dataset_card: dict[str, Any],
                      val_frames: int, val_metrics: dict[str, Any] | None = None) -> dict[str, Any]:
    """Export ``model``'s weights at input ``size`` to ``args.out``, score it on the val and
    test splits of ``dataset`` (``args.data`` opened), and write the card."""
    from robot.eval.detector import score_split
    from robot.inference import ModelCard, OnnxModel
    from robot.learn.common import (
        count_parameters,
        export_onnx,
        finish_card,
        onnx_specs,
        require_torch,
    )
    from robot.perception.detector import Detector

    torch = require_torch()
    exported = build_detector(len(classes), size, strides)
    exported.load_state_dict(model.state_dict())
    first = next(iter(dataset.frames("test")), None) or next(iter(dataset.frames("train")))
    image = cv2.imread(str(first.rgb_path))
    if image is None:
        raise UsageError(f"{first.rgb_path}: cannot read the frame's image")
    example = torch.from_numpy(preprocess(image, size).repeat(2, axis=0))
    box_units = max(size)  # boxes are input pixels: compared as fractions of the input's larger side (common.py)
    worst = export_onnx(exported.eval(), (example,), args.out, input_names=["image"], output_names=["boxes", "scores"],
                        scales=(float(box_units), 1.0))

    preprocess_card = {"size": list(size), "channels": "rgb", "scale": 1 / 255, "mean": [0, 0, 0], "std": [1, 1, 1],
                       "layout": "NCHW", "resize": "cv2.INTER_AREA from the BGR frame", "strides": list(strides),
                       "boxes": "x0 y0 x1 y1 in input pixels", "scores": "sqrt(sigmoid(class) * sigmoid(centre-ness))",
                       "score_threshold": SCORE_THRESHOLD, "nms_iou": IOU_THRESHOLD}
    inputs, outputs = onnx_specs(args.out)
    card = ModelCard("detector", "detect", inputs, outputs, preprocess=preprocess_card, classes=tuple(classes))
    metrics: dict[str, Any] = {"train_loss_last": training["loss_history"][-1]}
    if val_frames:
        val = score_split(Detector(OnnxModel(args.out, threads=1, card=card)), args.data, "val", classes, limit=args.limit)
        metrics["val"] = {k: val[k] for k in ("map50", "map50_95", "precision", "recall")}
    elif val_metrics is not None:
        metrics["val"] = val_metrics
    test = score_split(Detector(OnnxModel(args.out, threads=1, card=card)), args.data, "test", classes, limit=args.limit)
    if test["frames"]:
        metrics.update({k: test[k] for k in ("map50", "map50_95", "precision", "recall", "per_class", "fps", "fps_pi4_estimate")})
    finish_card(
        args.out,
        name="detector",
        task="detect obstacles (one-stage, anchor-free)",
        preprocess=preprocess_card,
        classes=classes,
        dataset=dataset_card,
        training={**training, "export_size": f"{size[0]}x{size[1]}", "onnx_parity_units": f"boxes / {box_units} px, scores"},
        parameters=count_parameters(model),
        metrics=metrics,
        parity_max_abs=worst,
    )
    return metrics
