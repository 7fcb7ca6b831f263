"""Datasets in the ``robot-dataset/1`` format: the reader every trainer uses, and the writer
behind ``robot dataset`` (``docs/datasets.md``).

```
DATA/
  dataset.json              format, nominal camera, labels, classes, places, splits, generator, hash
  <split>/<world>-s<seed>/  one episode: a randomised variant of a world for one seed
      index.jsonl           one JSON record per frame
      rgb/<frame>.png       RGB at the camera's resolution
      labels/<frame>.png    uint8 label ids (drivers.sim.mjcf.LABELS)
```

The reader needs numpy and OpenCV only (no MuJoCo); the writer renders with
:mod:`robot.learn.render`.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robot.errors import UsageError

FORMAT = "robot-dataset/1"
SPLITS: tuple[str, ...] = ("train", "val", "test")
#: the keys dataset.json must hold
META_KEYS: tuple[str, ...] = ("format", "camera", "labels", "obstacle_classes", "places", "splits", "generator", "hash")
#: the keys every index record holds
RECORD_KEYS: tuple[str, ...] = ("frame", "t", "world", "room", "place", "pose", "camera", "lighting", "augment", "objects")
#: held out by default: never trained on (test) and used for model selection (val); every
#: room kind appears in the training worlds and in the test worlds
DEFAULT_TEST_WORLDS: tuple[str, ...] = ("office_c", "atrium")
DEFAULT_VAL_WORLDS: tuple[str, ...] = ("lab_b",)
#: ``robot dataset --looks``: rooms drawn from their kinds' palettes per episode, or the world file's looks
LOOKS: tuple[str, ...] = ("kind", "fixed")


# ---------------------------------------------------------------------------------------
# reading


def _read_png(path: Path, flags: int) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), flags)
    if image is None:
        raise UsageError(f"{path}: cannot be read as a PNG image (missing or corrupt)")
    return image


@dataclass(frozen=True)
class FrameRecord:
    """One frame of a dataset: the fields of its index record, and loaders for its images."""

    split: str
    episode: Path
    frame: str
    t: float
    world: str
    room: str
    place: str
    pose: tuple[float, float, float]
    camera: dict[str, Any]
    lighting: dict[str, Any]
    augment: dict[str, Any]
    objects: list[dict[str, Any]]
    #: the whole index record (with any keys beyond the ones above, e.g. ``sensor``)
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @property
    def rgb_path(self) -> Path:
        return self.episode / "rgb" / f"{self.frame}.png"

    @property
    def labels_path(self) -> Path:
        return self.episode / "labels" / f"{self.frame}.png"

    @property
    def geometric(self) -> bool:
        """True if a rotation or translation moved the image: its camera geometry no longer
        holds (position training leaves such frames out)."""
        return bool(self.augment.get("geometric", False))

    def bgr(self) -> np.ndarray:
        """(H, W, 3) uint8 in OpenCV's B, G, R order, as the camera gives frames."""
        import cv2

        return _read_png(self.rgb_path, cv2.IMREAD_COLOR)

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        import cv2

        return cv2.cvtColor(self.bgr(), cv2.COLOR_BGR2RGB)

    def labels(self) -> np.ndarray:
        """(H, W) uint8 label ids."""
        import cv2

        return _read_png(self.labels_path, cv2.IMREAD_UNCHANGED)


class Dataset:
    """An opened dataset: :attr:`meta` (dataset.json), :meth:`frames`, :meth:`episodes`."""

    def __init__(self, root: Path, meta: dict[str, Any]) -> None:
        self.root = root
        self.meta = meta

    @property
    def splits(self) -> dict[str, list[str]]:
        return self.meta["splits"]

    @property
    def places(self) -> list[str]:
        return self.meta["places"]

    @property
    def obstacle_classes(self) -> list[str]:
        return self.meta["obstacle_classes"]

    @property
    def labels(self) -> dict[str, int]:
        return self.meta["labels"]

    def _check_split(self, split: str) -> None:
        if split not in SPLITS:
            raise UsageError(f"split {split!r} is not one of {', '.join(SPLITS)} (dataset {self.root})")

    def episodes(self, split: str) -> list[Path]:
        """The episode folders of ``split``, sorted."""
        self._check_split(split)
        folder = self.root / split
        return sorted(p for p in folder.iterdir() if (p / "index.jsonl").is_file()) if folder.is_dir() else []

    def frames(self, split: str | None = None) -> Iterator[FrameRecord]:
        """The frames of ``split`` (every split when ``None``), in episode and frame order."""
        for name in SPLITS if split is None else (split,):
            for episode in self.episodes(name):
                index = episode / "index.jsonl"
                with index.open(encoding="utf-8") as f:
                    for line_no, line in enumerate(f, start=1):
                        if line.strip():
                            yield _record(name, episode, index, line_no, line)

    def count(self, split: str | None = None) -> int:
        return sum(1 for _ in self.frames(split))


def _record(split: str, episode: Path, index: Path, line_no: int, line: str) -> FrameRecord:
    try:
        raw = json.loads(line)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{index}:{line_no}: not a JSON record ({exc.msg})") from None
    missing = [k for k in RECORD_KEYS if not isinstance(raw, dict) or k not in raw]
    if missing:
        raise UsageError(f"{index}:{line_no}: record lacks {', '.join(missing)} (a {FORMAT} record has {', '.join(RECORD_KEYS)})")
    return FrameRecord(
        split=split, episode=episode, frame=str(raw["frame"]), t=float(raw["t"]), world=raw["world"], room=raw["room"],
        place=raw["place"], pose=tuple(raw["pose"]), camera=raw["camera"], lighting=raw["lighting"],  # type: ignore[arg-type]
        augment=raw["augment"], objects=raw["objects"], raw=raw,
    )


def open_dataset(path: str | Path) -> Dataset:
    """Open a dataset folder; a folder that is not one raises a one-line :class:`UsageError`."""
    root = Path(path)
    if not root.is_dir():
        raise UsageError(f"{root}: no such dataset folder (a {FORMAT} dataset is a folder written by `robot dataset`)")
    meta_path = root / "dataset.json"
    if not meta_path.is_file():
        raise UsageError(f"{root}: not a dataset: it has no dataset.json (write one with `robot dataset --out {root}`)")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{meta_path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise UsageError(f"{meta_path}: `format` must be {FORMAT!r}; got {found!r}")
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise UsageError(f"{meta_path}: missing {', '.join(missing)} (a {FORMAT} dataset.json has {', '.join(META_KEYS)})")
    return Dataset(root, meta)


def index_hash(root: Path) -> str:
    """SHA-256 over every index.jsonl (relative path and content, in sorted path order)."""
    digest = hashlib.sha256()
    for path in sorted(root.glob("*/*/index.jsonl")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _runs(values: Sequence[int]) -> list[str]:
    """``[0, 1, 2, 5]`` -> ``["0-2", "5"]``: runs of consecutive integers, in the given order."""
    runs: list[list[int]] = []
    for v in values:
        if runs and v == runs[-1][-1] + 1:
            runs[-1].append(v)
        else:
            runs.append([v])
    return [str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs]


def _ranges(values: Sequence[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2,5"`` (the form ``--seeds`` reads)."""
    return ",".join(_runs(values))


def _world_list(sources: Sequence[str]) -> str:
    """World sources for ``--worlds``, consecutive ``generated:N`` folded into ``generated:A-B``."""
    out: list[str] = []
    numbers: list[int] = []
    for source in sources:
        n = source.removeprefix("generated:")
        if source.startswith("generated:") and n.isdigit():
            numbers.append(int(n))
            continue
        out += [f"generated:{r}" for r in _runs(numbers)] + [source]
        numbers = []
    return ",".join(out + [f"generated:{r}" for r in _runs(numbers)])


def render_command(meta: dict[str, Any]) -> list[str] | None:
    """The ``robot dataset`` arguments (without ``--out``) that render the dataset whose
    dataset.json is ``meta`` again, frame for frame: every episode is seeded, so the same
    worlds, seeds, splits and jitter give the same records, the same :func:`index_hash` and
    (with the same renderer) the same PNGs. None when ``meta`` was not written by
    ``robot dataset`` (no ``generator`` with its plan)."""
    g, splits = meta.get("generator"), meta.get("splits")
    keys = ("worlds", "seeds", "frames_per_world", "augment", "height_jitter_m", "pitch_jitter_deg")
    if not (isinstance(g, dict) and g.get("command") == "robot dataset" and isinstance(splits, dict)
            and all(k in g for k in keys)):
        return None
    command = ["dataset", "--worlds", _world_list(g["worlds"]), "--seeds", _ranges(g["seeds"]),
               "--frames-per-world", str(g["frames_per_world"]),
               "--split-test", ",".join(splits.get("test", [])), "--split-val", ",".join(splits.get("val", []))]
    for flag, key in (("--val-seeds", "val_seeds"), ("--test-seeds", "test_seeds")):
        if g.get(key):
            command += [flag, _ranges(g[key])]
    command += ["--looks", str(g.get("looks", "kind")), "--augment", repr(float(g["augment"])),
                "--height-jitter-m", repr(float(g["height_jitter_m"])),
                "--pitch-jitter-deg", repr(float(g["pitch_jitter_deg"]))]
    return command


def dataset_hash(path: Path) -> str | None:
    """The ``hash`` of the robot-dataset/1 folder at ``path`` (its dataset.json's), or None
    when ``path`` holds no dataset.json (a folder of real images, a CSV, nothing)."""
    from robot.learn.folders import is_rendered_dataset

    return str(open_dataset(path).meta["hash"]) if is_rendered_dataset(path) else None


# ---------------------------------------------------------------------------------------
# writing


@dataclass(frozen=True)
class Plan:
    """What ``robot dataset`` renders: worlds (name -> bundled name or .toml path), seeds,
    frames per world, the world splits and the augmented fraction."""

    worlds: dict[str, str]
    seeds: tuple[int, ...]
    frames_per_world: int
    splits: dict[str, list[str]]
    augment: float = 0.4
    #: the camera's random height and pitch offsets per frame, at most (uniform)
    height_jitter_m: float = 0.01
    pitch_jitter_deg: float = 2.0
    #: seeds whose episodes of the training worlds go to ``val`` instead (held-out
    #: randomisations of the trained layouts, beside or instead of validation worlds)
    val_seeds: tuple[int, ...] = ()
    #: seeds whose episodes of the training worlds go to ``test`` (later visits of the trained
    #: buildings: the per-building protocol of paper 000's room classifier)
    test_seeds: tuple[int, ...] = ()
    #: ``kind``: every episode draws its rooms' looks from their kinds' palettes; ``fixed``:
    #: the rooms keep the world file's looks (one building visited again and again)
    looks: str = "kind"

    def split_of(self, world: str, seed: int) -> str:
        """The split the episode of ``world`` with ``seed`` belongs to."""
        for split, worlds in self.splits.items():
            if world in worlds:
                if split == "train" and seed in self.val_seeds:
                    return "val"
                if split == "train" and seed in self.test_seeds:
                    return "test"
                return split
        raise KeyError(world)

    def frames_per_episode(self) -> int:
        return max(1, math.ceil(self.frames_per_world / len(self.seeds)))


def make_plan(worlds: Sequence[str], seeds: Sequence[int], frames_per_world: int,
              test: Sequence[str] | None, val: Sequence[str] | None, augment: float = 0.4,
              *, height_jitter_m: float = 0.01, pitch_jitter_deg: float = 2.0,
              val_seeds: Sequence[int] = (), test_seeds: Sequence[int] = (), looks: str = "kind") -> Plan:
    """Check the arguments, load the worlds (each room needs a ``kind``) and split them by
    name; :class:`UsageError` names the flag or world file at fault."""
    from drivers.sim.world import WorldError, load_world
    from robot.learn.render import room_kinds

    if not worlds:
        raise UsageError("`--worlds` must name at least one world")
    if not seeds:
        raise UsageError("`--seeds` must hold at least one integer seed")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"`--seeds` holds a seed twice: {','.join(map(str, seeds))}")
    if not 1 <= frames_per_world <= 1_000_000:
        raise UsageError(f"`--frames-per-world` must be in [1, 1000000]; got {frames_per_world}")
    if not 0.0 <= augment <= 1.0:
        raise UsageError(f"`--augment` must be a fraction in [0, 1]; got {augment}")
    if not 0.0 <= height_jitter_m <= 0.05:
        raise UsageError(f"`--height-jitter-m` must be in [0, 0.05] m; got {height_jitter_m}")
    if not 0.0 <= pitch_jitter_deg <= 5.0:
        raise UsageError(f"`--pitch-jitter-deg` must be in [0, 5] degrees; got {pitch_jitter_deg}")
    sources: dict[str, str] = {}
    for w in worlds:
        try:
            spec = load_world(w)
        except WorldError as exc:
            raise UsageError(f"`--worlds`: {exc}") from None
        if spec.name in sources:
            raise UsageError(f"`--worlds` names a world twice: {spec.name!r} ({sources[spec.name]} and {w})")
        room_kinds(spec)
        sources[spec.name] = w
    names = list(sources)
    if test is None:
        test = [w for w in DEFAULT_TEST_WORLDS if w in names]
    if val is None:
        val = [w for w in DEFAULT_VAL_WORLDS if w in names and w not in test]
    for flag, chosen in (("--split-test", test), ("--split-val", val)):
        for w in chosen:
            if w not in names:
                raise UsageError(f"`{flag}`: {w!r} is not one of the --worlds ({', '.join(names)})")
    both = sorted(set(test) & set(val))
    if both:
        raise UsageError(f"`--split-test` and `--split-val` share {', '.join(both)}; a world belongs to one split")
    train = [w for w in names if w not in test and w not in val]
    if not train:
        raise UsageError("`--split-test`/`--split-val` leave no world to train on; keep at least one world out of them")
    for flag, chosen_seeds in (("--val-seeds", val_seeds), ("--test-seeds", test_seeds)):
        for s in chosen_seeds:
            if s not in seeds:
                raise UsageError(f"`{flag}`: {s} is not one of the --seeds ({','.join(map(str, seeds))})")
    shared = sorted(set(val_seeds) & set(test_seeds))
    if shared:
        raise UsageError(f"`--val-seeds` and `--test-seeds` share {','.join(map(str, shared))}; a seed goes to one split")
    if (val_seeds or test_seeds) and set(seeds) <= set(val_seeds) | set(test_seeds):
        raise UsageError("`--val-seeds`/`--test-seeds` take every seed; keep at least one seed of the training worlds for training")
    if looks not in LOOKS:
        raise UsageError(f"`--looks` must be one of {', '.join(LOOKS)}; got {looks!r}")
    return Plan(
        sources, tuple(seeds), frames_per_world, {"train": train, "val": list(val), "test": list(test)}, augment,
        height_jitter_m, pitch_jitter_deg, tuple(sorted(set(val_seeds))), tuple(sorted(set(test_seeds))), looks,
    )


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise OSError(f"{path}: OpenCV could not write the PNG")


def write_dataset(out: Path, plan: Plan, *, generator: dict[str, Any] | None = None,
                  progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Render ``plan`` into ``out`` (an empty or missing folder) and return a summary.

    dataset.json is written last, so a folder without it is an unfinished dataset.
    """
    from drivers.sim.engine import open_gl_surface
    from drivers.sim.mjcf import LABELS
    from drivers.sim.world import ROOM_KINDS, load_world
    from robot.config import Config
    from robot.learn.render import OBSTACLE_CLASSES, EpisodeRenderer
    from robot.sim import body_from_config

    cfg = Config()
    body = body_from_config(cfg)
    specs = {name: load_world(source) for name, source in plan.worlds.items()}
    out.mkdir(parents=True, exist_ok=True)
    per_episode = plan.frames_per_episode()
    total = per_episode * len(plan.seeds) * len(specs)
    done = 0
    counts = {s: 0 for s in SPLITS}
    objects = 0
    t0 = time.perf_counter()
    render_s = 0.0
    # one GL context for every episode: a fresh one costs each episode's first model ~0.18 s
    with open_gl_surface(body.camera_width_px, body.camera_height_px) as surface:
        for name, spec in specs.items():
            for seed in plan.seeds:
                split = plan.split_of(name, seed)
                episode = out / split / f"{name}-s{seed}"
                (episode / "rgb").mkdir(parents=True, exist_ok=True)
                (episode / "labels").mkdir(parents=True, exist_ok=True)
                lines = []
                with EpisodeRenderer(
                    spec, body, seed, augment_fraction=plan.augment, keep_looks=plan.looks == "fixed",
                    height_jitter_m=plan.height_jitter_m, pitch_jitter_deg=plan.pitch_jitter_deg, surface=surface,
                ) as renderer:
                    for _ in range(per_episode):
                        r0 = time.perf_counter()
                        frame = renderer.render()
                        render_s += time.perf_counter() - r0
                        _write_png(episode / "rgb" / f"{frame.record['frame']}.png", frame.rgb)
                        _write_png(episode / "labels" / f"{frame.record['frame']}.png", frame.labels)
                        lines.append(json.dumps(frame.record, separators=(",", ":")))
                        objects += len(frame.record["objects"])
                        done += 1
                        if progress is not None:
                            progress(f"{split}/{name}-s{seed}", done, total)
                (episode / "index.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
                counts[split] += per_episode
    elapsed = time.perf_counter() - t0
    cam = renderer.nominal
    meta = {
        "format": FORMAT,
        "camera": {"width": cam.width, "height": cam.height, "fx": round(cam.fx, 6), "fy": round(cam.fy, 6),
                   "cx": cam.cx, "cy": cam.cy, "height_m": cam.height_m, "pitch_deg": cam.pitch_deg, "x_m": cam.x_m,
                   "hfov_deg": body.camera_hfov_deg, "vfov_deg": body.camera_vfov_deg},
        "labels": dict(LABELS),
        "obstacle_classes": list(OBSTACLE_CLASSES),
        "places": list(ROOM_KINDS),
        "splits": plan.splits,
        "generator": {"command": "robot dataset", "worlds": list(plan.worlds.values()), "seeds": list(plan.seeds),
                      "val_seeds": list(plan.val_seeds), "test_seeds": list(plan.test_seeds), "looks": plan.looks,
                      "frames_per_world": plan.frames_per_world, "frames_per_episode": per_episode,
                      "augment": plan.augment, "height_jitter_m": plan.height_jitter_m,
                      "pitch_jitter_deg": plan.pitch_jitter_deg, **(generator or {})},
        "counts": counts,
        "hash": index_hash(out),
    }
    (out / "dataset.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"out": str(out), "frames": done, "objects": objects, "counts": counts, "splits": plan.splits,
            "seconds": round(elapsed, 2), "frames_per_s": round(done / elapsed, 2) if elapsed > 0 else None,
            "render_frames_per_s": round(done / render_s, 2) if render_s > 0 else None,
            "bytes": size, "hash": meta["hash"]}


def prepare_out(out: Path, overwrite: bool) -> None:
    """``out`` must be missing or empty; with ``overwrite`` an existing dataset there is removed
    (a non-empty folder that is not a dataset never is)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise UsageError(f"`--out` {out} is a file; give a folder")
    if not any(out.iterdir()):
        return
    if not overwrite:
        raise UsageError(f"`--out` {out} is not empty; choose a new folder or pass --overwrite to replace a dataset there")
    if not (out / "dataset.json").is_file() and not any((out / s).is_dir() for s in SPLITS):
        raise UsageError(f"`--out` {out} holds files that are not a dataset; --overwrite replaces datasets only")
    shutil.rmtree(out)
