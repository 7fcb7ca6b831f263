"""Calibration of the camera, the sonar and the motors (``robot calibrate``; docs/calibration.md).

Three procedures, each with a guided path (an operator at the robot) and a non-interactive one
(images or a readings file), each ending in ``[robot]`` keys written to the calibration TOML
(:func:`update_calibration_file`) that the firmware layers over its config:

camera
    OpenCV chessboard calibration (``findChessboardCorners`` + ``cornerSubPix`` per image,
    ``calibrateCamera``) of a folder of images; writes the intrinsics JSON that
    :meth:`robot.geometry.PinholeCamera.from_file` reads and sets ``intrinsics_file``.
sonar
    ``distance = scale * raw + offset`` by least squares from raw readings at known
    distances; sets ``sonar_scale`` and ``sonar_offset_m``.
motors
    the dead band (the smallest duty at which a wheel starts turning) from duty steps, and
    the left/right trims from a straight drive's lateral drift (or the two wheels' distances);
    sets ``motor_dead_band``, ``trim_left`` and ``trim_right``.

The guided procedures talk to an :class:`Operator` and run the drivers' coroutines on an
``asyncio.Runner`` between questions, so a question never waits inside the event loop and
Ctrl-C works at any point. Motors are commanded only inside :func:`hold_wheels`, which stops
them on every way out.
"""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import datetime
import json
import math
import os
import re
import stat
import statistics
import sys
import tomllib
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

import tomlkit

from robot.config import RobotConfig, load_config
from robot.errors import ConfigError, RobotError, UsageError

# -- the calibration file ---------------------------------------------------------------------

CALIBRATION_HEADER = (
    "# Calibration written by `robot calibrate`; load it after the robot's config\n"
    "# (later files override earlier ones). Rewritten by each calibration: comments are not kept.\n"
)


def robot_key_bounds(key: str) -> tuple[float, float]:
    """The allowed range of a numeric ``[robot]`` key, from :class:`robot.config.RobotConfig`."""
    for f in dataclasses.fields(RobotConfig):
        if f.name == key:
            return f.metadata["bounds"]
    raise KeyError(key)


def _check_finite(value: Any, where: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{where}: {value!r} is not a finite number")
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(value, list | tuple):
        for v in value:
            _check_finite(v, where)


def dump_toml(data: dict[str, Any]) -> str:
    """TOML text for tables of scalars and lists (what the config and the readings files hold),
    written by tomlkit; a non-finite number is refused with its key."""
    _check_finite(data, "")
    return tomlkit.dumps(data)


def update_calibration_file(path: str | Path, robot_keys: dict[str, Any]) -> Path:
    """Set ``robot_keys`` in the ``[robot]`` table of the TOML at ``path``, keeping every other
    key the file holds (creating it if needed), and check that the result loads with
    :func:`robot.config.load_config` before it replaces the file (atomically)."""
    path = Path(path)
    data: dict[str, Any] = {}
    if path.exists():
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read the calibration file to update it: {exc}") from None
    robot = data.setdefault("robot", {})
    if not isinstance(robot, dict):
        raise ConfigError(f"{path}: `robot` must be a table; got {robot!r}")
    robot.update(robot_keys)
    text = CALIBRATION_HEADER + "\n" + dump_toml(data)
    if not path.parent.is_dir():
        raise UsageError(f"`--out` {path}: the folder {path.parent} does not exist")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        _keep_owner_and_mode(path, tmp)
        try:
            load_config(tmp)
        except ConfigError as exc:
            raise ConfigError(f"{path}: the updated calibration would not load: {exc}") from None
        os.replace(tmp, path)
    except OSError as exc:
        raise UsageError(f"`--out` {path}: cannot write the calibration file: {exc.strerror or exc}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _keep_owner_and_mode(original: Path, replacement: Path) -> None:
    """Give ``replacement`` the mode and (where allowed) the owner of ``original``, so that a
    calibration run as root or as an operator leaves the service's file readable and writable
    by the service user as before."""
    try:
        st = original.stat()
    except FileNotFoundError:
        return
    os.chmod(replacement, stat.S_IMODE(st.st_mode))
    try:
        os.chown(replacement, st.st_uid, st.st_gid)
    except PermissionError:
        pass  # not root: the file becomes the caller's, with the original mode


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        raise UsageError(f"{path}: cannot write: {exc.strerror or exc}") from None
    finally:
        tmp.unlink(missing_ok=True)


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


# -- the operator -----------------------------------------------------------------------------


class Operator(Protocol):
    """The person at the robot during a guided calibration."""

    def say(self, message: str) -> None:
        """Tell the operator something."""

    def wait(self, message: str) -> None:
        """Ask the operator to do something and to confirm when done."""

    def confirm(self, question: str) -> bool:
        """A yes/no question."""

    def number(self, question: str, lo: float, hi: float) -> float:
        """A number in ``[lo, hi]``."""


class ConsoleOperator:
    """An :class:`Operator` on a terminal: questions on ``out`` (stderr by default, so that
    ``--json`` output stays clean), answers from ``stdin``. A closed stdin is a usage error."""

    def __init__(self, stdin: TextIO | None = None, out: TextIO | None = None) -> None:
        self.stdin = stdin or sys.stdin
        self.out = out or sys.stderr

    def _ask(self, prompt: str) -> str:
        self.out.write(prompt)
        self.out.flush()
        line = self.stdin.readline()
        if not line:
            raise UsageError(
                "standard input closed: a guided calibration needs an operator at the keyboard; "
                "use `--readings FILE` for a scripted one"
            )
        return line.strip()

    def say(self, message: str) -> None:
        print(message, file=self.out, flush=True)

    def wait(self, message: str) -> None:
        self._ask(f"{message}\n  press Enter when ready (Ctrl-C aborts) ")

    def confirm(self, question: str) -> bool:
        while True:
            answer = self._ask(f"{question} [y/n] ").lower()
            if answer in ("y", "yes"):
                return True
            if answer in ("n", "no"):
                return False
            self.say("  answer y or n")

    def number(self, question: str, lo: float, hi: float) -> float:
        while True:
            answer = self._ask(f"{question} [{lo:g} .. {hi:g}] ")
            try:
                value = float(answer)
            except ValueError:
                self.say(f"  {answer!r} is not a number")
                continue
            if math.isfinite(value) and lo <= value <= hi:
                return value
            self.say(f"  {value:g} is outside [{lo:g}, {hi:g}]")


# -- camera -----------------------------------------------------------------------------------

#: files ``--images`` picks up without ``--glob`` (case-insensitive)
IMAGE_SUFFIXES = (".bmp", ".jpeg", ".jpg", ".pgm", ".png", ".ppm", ".tif", ".tiff", ".webp")
#: fewest views with the board that a calibration accepts (OpenCV advises 10 to 20)
MIN_VIEWS = 3
#: cornerSubPix stops after this many iterations or when a corner moves less than this many
#: pixels (OpenCV's calibration tutorial)
SUBPIX_ITERATIONS = 30
SUBPIX_EPS_PX = 0.001
#: largest cornerSubPix half-window (OpenCV's tutorial uses 11, a 23x23 window)
SUBPIX_MAX_HALF = 11


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6): inner corners per row and per column."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match or int(match[1]) < 3 or int(match[2]) < 3:
        raise UsageError(
            f"`--board` must be COLSxROWS inner corners, each 3 or more, e.g. 9x6 for a board of 10x7 squares; got {text!r}"
        )
    return int(match[1]), int(match[2])


@dataclass(frozen=True)
class View:
    """One image of the folder: used (with its reprojection error) or rejected (with why)."""

    file: str
    used: bool
    reason: str = ""
    rms_px: float | None = None
    size: tuple[int, int] | None = None


@dataclass(frozen=True)
class CameraCalibration:
    """OpenCV intrinsics at ``image_size`` (pixel centres at integer coordinates)."""

    image_size: tuple[int, int]
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...]
    rms: float
    board: tuple[int, int]
    square_mm: float
    views: tuple[View, ...]
    #: one-sigma uncertainties of fx, fy, cx, cy from calibrateCameraExtended
    sigma: dict[str, float]
    created: str

    @property
    def views_used(self) -> int:
        return sum(v.used for v in self.views)

    @property
    def rejected(self) -> list[View]:
        return [v for v in self.views if not v.used]

    def to_json(self) -> dict[str, Any]:
        """The intrinsics file's content."""
        return {
            "image_size": list(self.image_size),
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "dist": list(self.dist),
            "rms": self.rms,
            "views_used": self.views_used,
            "views": [{"file": v.file, "rms_px": v.rms_px} for v in self.views if v.used],
            "rejected": [{"file": v.file, "reason": v.reason} for v in self.rejected],
            "sigma": self.sigma,
            "board": list(self.board),
            "square_mm": self.square_mm,
            "convention": "OpenCV: pixel centres at integer coordinates; fx fy cx cy in pixels of image_size",
            "created": self.created,
        }


def list_images(folder: Path, pattern: str | None = None) -> list[Path]:
    """The images of ``folder`` a calibration reads: those matching ``pattern`` (a glob relative
    to the folder), or every file with an image suffix (:data:`IMAGE_SUFFIXES`); sorted."""
    if not folder.is_dir():
        raise UsageError(f"`--images` {folder}: not a folder")
    if pattern:
        files = [p for p in folder.glob(pattern) if p.is_file()]
    else:
        files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files)


def subpix_half_window(spacing_px: float) -> int:
    """cornerSubPix's half window for corners ``spacing_px`` apart: 0.4 of the spacing, at
    least 2 and at most :data:`SUBPIX_MAX_HALF` (OpenCV's tutorial uses 11 whatever the
    spacing, which on boards imaged small takes in the neighbouring squares and pulls the
    corners off: see docs/calibration.md)."""
    return int(max(2, min(SUBPIX_MAX_HALF, math.floor(0.4 * spacing_px))))


def find_board(gray: Any, board: tuple[int, int], *, half_window: int | None = None) -> Any | None:
    """Sub-pixel inner corners of the chessboard in a grey image, or ``None``.

    ``findChessboardCorners`` with adaptive threshold, normalisation and the fast check (which
    rejects images without a board quickly), then ``cornerSubPix`` with ``half_window`` or,
    by default, :func:`subpix_half_window` of the smallest corner spacing in the image."""
    import cv2
    import numpy as np

    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(gray, board, None, flags)
    if not found:
        return None
    grid = corners.reshape(board[1], board[0], 2)
    spacing = min(
        float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
        float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()),
    )
    half = subpix_half_window(spacing) if half_window is None else half_window
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, SUBPIX_ITERATIONS, SUBPIX_EPS_PX)
    return cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)


def calibrate_camera(
    folder: str | Path,
    *,
    pattern: str | None = None,
    board: tuple[int, int] = (9, 6),
    square_mm: float = 25.0,
    half_window: int | None = None,
) -> CameraCalibration:
    """Calibrate from the chessboard images of ``folder`` (:func:`list_images`).

    Images that cannot be read, show no board, or differ in size from the size most boards
    were found at are rejected and listed. ``half_window`` fixes cornerSubPix's half window
    (default: :func:`subpix_half_window` per image). No readable image, no board in any, or fewer than
    :data:`MIN_VIEWS` views is a :class:`UsageError` naming the folder and the board."""
    import cv2
    import numpy as np

    folder = Path(folder)
    if not (math.isfinite(square_mm) and 0 < square_mm <= 1000):
        raise UsageError(f"`--square-mm` must be a number in (0, 1000] (the side of one square); got {square_mm!r}")
    if half_window is not None and not 1 <= half_window <= 50:
        raise UsageError(f"`--subpix-half` must be an integer in [1, 50] pixels; got {half_window!r}")
    files = list_images(folder, pattern)
    what = f"matching {pattern!r}" if pattern else f"with suffix {', '.join(IMAGE_SUFFIXES)}"
    if not files:
        raise UsageError(f"`--images` {folder}: no image files {what}")
    board_text = f"{board[0]}x{board[1]}"
    views: dict[Path, View] = {}
    found: dict[tuple[int, int], list[tuple[Path, Any]]] = {}
    readable = 0
    for path in files:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            views[path] = View(path.name, False, "unreadable")
            continue
        readable += 1
        size = (gray.shape[1], gray.shape[0])
        corners = find_board(gray, board, half_window=half_window)
        if corners is None:
            views[path] = View(path.name, False, f"no {board_text} board found", size=size)
            continue
        found.setdefault(size, []).append((path, corners))
    if not readable:
        raise UsageError(f"`--images` {folder}: none of the {len(files)} image files {what} could be read")
    if not found:
        raise UsageError(
            f"`--images` {folder}: no chessboard with {board_text} inner corners found in any of the "
            f"{readable} images (`--board` counts inner corners per row x per column, e.g. 9x6 for 10x7 squares)"
        )
    # one camera at one resolution: the size most boards were found at (ties: the larger)
    size = max(found, key=lambda s: (len(found[s]), s[0] * s[1]))
    for other, hits in found.items():
        if other != size:
            for path, _ in hits:
                views[path] = View(
                    path.name, False, f"size {other[0]}x{other[1]}, not the {size[0]}x{size[1]} of the other views",
                    size=other,
                )
    hits = found[size]
    if len(hits) < MIN_VIEWS:
        names = ", ".join(p.name for p, _ in hits)
        raise UsageError(
            f"`--images` {folder}: the {board_text} board was found in only {len(hits)} image(s) ({names}); "
            f"at least {MIN_VIEWS} views are needed, 10 to 20 at varied angles and distances are advised"
        )
    obj = np.zeros((board[0] * board[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : board[0], 0 : board[1]].T.reshape(-1, 2) * float(square_mm)
    rms, k, dist, _r, _t, sigma_int, _sigma_ext, per_view = cv2.calibrateCameraExtended(
        [obj] * len(hits), [c for _, c in hits], size, None, None
    )
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    if not all(math.isfinite(x) for x in (fx, fy, cx, cy, rms)) or fx <= 0 or fy <= 0 or not (
        0 <= cx < size[0] and 0 <= cy < size[1]
    ):
        raise UsageError(
            f"`--images` {folder}: the calibration did not converge (fx={fx:.4g}, fy={fy:.4g}, cx={cx:.4g}, "
            f"cy={cy:.4g}): the {len(hits)} views are too alike; tilt the board and vary its distance"
        )
    for (path, _), err in zip(hits, per_view.ravel(), strict=True):
        views[path] = View(path.name, True, rms_px=round(float(err), 4), size=size)
    s = sigma_int.ravel()
    return CameraCalibration(
        image_size=size,
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        dist=tuple(float(x) for x in dist.ravel()),
        rms=float(rms),
        board=board,
        square_mm=float(square_mm),
        views=tuple(views[p] for p in files),
        sigma={"fx": float(s[0]), "fy": float(s[1]), "cx": float(s[2]), "cy": float(s[3])},
        created=_utc_now(),
    )


# -- sonar ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SonarFit:
    """``true = scale * raw + offset_m`` over ``points`` (true_m, raw_m)."""

    scale: float
    offset_m: float
    points: tuple[tuple[float, float], ...]
    #: true minus fitted, per point, metres
    residuals_m: tuple[float, ...]

    @property
    def rms_m(self) -> float:
        return math.sqrt(sum(r * r for r in self.residuals_m) / len(self.residuals_m))

    def to_json(self) -> dict[str, Any]:
        return {
            "sonar_scale": self.scale,
            "sonar_offset_m": self.offset_m,
            "rms_m": self.rms_m,
            "max_residual_m": max(abs(r) for r in self.residuals_m),
            "points": [
                {"true_m": t, "raw_m": raw, "residual_m": r}
                for (t, raw), r in zip(self.points, self.residuals_m, strict=True)
            ],
        }


def fit_sonar(points: Iterable[tuple[float, float]], *, source: str = "readings") -> SonarFit:
    """Least-squares fit of ``true = scale * raw + offset`` (numpy's ``lstsq``).

    Needs readings at two or more distinct distances (1 mm apart); a scale or offset outside
    the bounds of ``[robot] sonar_scale`` / ``sonar_offset_m`` is refused: it means a wrong
    distance, a target the sonar did not see, or another sensor's figures."""
    import numpy as np

    pts = tuple((float(t), float(r)) for t, r in points)
    distinct = sorted({round(t, 3) for t, _ in pts})
    if len(distinct) < 2:
        raise UsageError(
            f"{source}: a sonar fit needs readings at 2 or more distinct distances; got "
            f"{len(pts)} reading(s) at {', '.join(f'{d:g} m' for d in distinct) or 'none'}"
        )
    raw = np.array([r for _, r in pts])
    true = np.array([t for t, _ in pts])
    a = np.column_stack([raw, np.ones_like(raw)])
    (scale, offset), *_ = np.linalg.lstsq(a, true, rcond=None)
    scale, offset = float(scale), float(offset)
    for key, value in (("sonar_scale", scale), ("sonar_offset_m", offset)):
        lo, hi = robot_key_bounds(key)
        if not (math.isfinite(value) and lo <= value <= hi):
            raise UsageError(
                f"{source}: the fitted {key.removeprefix('sonar_')} {value:.4g} is outside [{lo:g}, {hi:g}] "
                f"(`[robot] {key}`): check the distances, and that the target is flat, square to the sensor "
                "and the nearest thing in its 15-degree cone"
            )
    residuals = tuple(float(x) for x in true - (scale * raw + offset))
    return SonarFit(scale, offset, pts, residuals)


def read_sonar_readings(path: str | Path) -> list[tuple[float, float]]:
    """A CSV of ``true_m,raw_m`` rows (an optional header row of those names, ``#`` comments
    and blank lines allowed): the true distance from the sensor's face and the raw reading."""
    from drivers.types import SONAR_MAX_RANGE_M, SONAR_MIN_RANGE_M

    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UsageError(f"`--readings` {path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"`--readings` {path}: cannot read: {exc}") from None
    points = []
    for number, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not cells or not any(cells) or cells[0].startswith("#"):
            continue
        if [c.lower() for c in cells] == ["true_m", "raw_m"]:
            continue
        where = f"`--readings` {path}:{number}"
        if len(cells) != 2:
            raise UsageError(f"{where}: a row is true_m,raw_m (two numbers); got {','.join(cells)!r}")
        try:
            true_m, raw_m = float(cells[0]), float(cells[1])
        except ValueError:
            raise UsageError(f"{where}: a row is true_m,raw_m (two numbers); got {','.join(cells)!r}") from None
        for name, value in (("true_m", true_m), ("raw_m", raw_m)):
            if not (math.isfinite(value) and SONAR_MIN_RANGE_M <= value <= SONAR_MAX_RANGE_M):
                raise UsageError(
                    f"{where}: `{name}` must be in [{SONAR_MIN_RANGE_M:g}, {SONAR_MAX_RANGE_M:g}] m (the HC-SR04's range); got {value:g}"
                )
        points.append((true_m, raw_m))
    if not points:
        raise UsageError(f"`--readings` {path}: no true_m,raw_m rows")
    return points


def write_sonar_readings(path: str | Path, points: Sequence[tuple[float, float]]) -> None:
    lines = ["true_m,raw_m"] + [f"{t!r},{r!r}" for t, r in points]
    Path(path).write_text("\n".join(lines) + "\n")


@dataclass(frozen=True)
class SonarSample:
    """The pings at one distance: the median of the valid ones and how many were valid."""

    median_m: float | None
    valid: int
    pings: int


async def sample_sonar(sensor: Any, pings: int) -> SonarSample:
    """Ping ``sensor`` (a :class:`drivers.base.RangeSensor`) ``pings`` times at its own rate."""
    from drivers.types import RangeState

    ranges = []
    with warnings.catch_warnings():
        # lost echoes are counted here; the driver's MissedEcho warnings would only repeat it
        warnings.simplefilter("ignore")
        for _ in range(pings):
            reading = await sensor.measure()
            if reading.state is RangeState.VALID and reading.range_m is not None:
                ranges.append(reading.range_m)
    return SonarSample(statistics.median(ranges) if ranges else None, len(ranges), pings)


def guided_sonar_readings(
    sensor: Any, distances: Sequence[float], pings: int, operator: Operator, runner: asyncio.Runner
) -> list[tuple[float, float]]:
    """For each distance: the operator places a flat target there, the sensor is pinged
    ``pings`` times and the median raw range kept. Fewer than half the pings with an echo is
    an error naming the distance. ``sensor`` must read raw ranges (scale 1, offset 0)."""
    points = []
    for d in distances:
        operator.wait(f"Place a flat target (a board at least 20 cm wide) square to the sonar, {d:.3f} m from its face.")
        sample = runner.run(sample_sonar(sensor, pings))
        if sample.median_m is None or sample.valid < (pings + 1) // 2:
            raise UsageError(
                f"`--at {d:g}`: only {sample.valid} of {pings} pings returned an echo; the target must be flat, "
                "square to the sensor, and the nearest thing in its cone"
            )
        operator.say(f"  {d:.3f} m: raw median {sample.median_m:.4f} m ({sample.valid}/{pings} echoes)")
        points.append((float(d), sample.median_m))
    return points


# -- motors -----------------------------------------------------------------------------------

#: how often a held command is re-sent: the control loop's 20 Hz (a serial controller stops
#: by itself 0.25 s after the last frame)
COMMAND_PERIOD_S = 0.05
#: bounds of the guided drive's parameters
PULSE_S_RANGE = (0.1, 2.0)
STEP_RANGE = (0.005, 0.1)
SPEED_M_S_RANGE = (0.05, 0.5)
DRIVE_S_RANGE = (0.5, 10.0)
#: the most a straight drive may curve and still be a trim error: wheel speeds within 1:2
MAX_SPEED_RATIO = 2.0


@dataclass(frozen=True)
class MotorDrive:
    """The guided drive: dead-band steps from ``start`` by ``step`` up to ``max_duty``, each
    held ``pulse_s``; then a straight drive at ``speed_m_s`` for ``drive_s``; ``settle_s``
    of standing still after every motion, before a question."""

    pulse_s: float = 0.6
    start: float = 0.02
    step: float = 0.02
    max_duty: float = 0.5
    speed_m_s: float = 0.2
    drive_s: float = 4.0
    settle_s: float = 0.4

    def __post_init__(self) -> None:
        db_lo, db_hi = robot_key_bounds("motor_dead_band")
        for name, flag, (lo, hi) in (
            ("pulse_s", "--pulse-s", PULSE_S_RANGE),
            ("step", "--step", STEP_RANGE),
            ("start", "--start", (0.0, db_hi)),
            ("max_duty", "--max-duty", (db_lo, db_hi)),
            ("speed_m_s", "--speed", SPEED_M_S_RANGE),
            ("drive_s", "--drive-s", DRIVE_S_RANGE),
            ("settle_s", "settle_s", (0.0, 2.0)),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not (lo <= value <= hi):
                raise UsageError(f"`{flag}` must be a number in [{lo:g}, {hi:g}]; got {value!r}")
        if self.max_duty < self.start:
            raise UsageError(f"`--max-duty` ({self.max_duty:g}) must not be below `--start` ({self.start:g})")

    def duties(self) -> list[float]:
        n = int(math.floor((self.max_duty - self.start) / self.step + 1e-9))
        return [round(self.start + i * self.step, 6) for i in range(n + 1)]


class MotorsStoppedUnexpectedly(RobotError):
    """The motor link was lost during a calibration drive (the motors were commanded to stop)."""


async def hold_wheels(motors: Any, left: float, right: float, duration_s: float, *, settle_s: float = 0.0) -> None:
    """Drive ``left``/``right`` duties for ``duration_s`` (re-sent every
    :data:`COMMAND_PERIOD_S`), then stop and stand ``settle_s``. The motors are stopped on
    every way out, cancellation (Ctrl-C) and driver errors included."""
    from drivers.types import WheelCommand

    loop = asyncio.get_running_loop()
    end = loop.time() + duration_s
    try:
        while (now := loop.time()) < end:
            motors.drive(WheelCommand(now, left, right))
            await asyncio.sleep(min(COMMAND_PERIOD_S, end - now))
    finally:
        motors.stop()
    if settle_s > 0:
        await asyncio.sleep(settle_s)
    if not motors.link_ok:
        raise MotorsStoppedUnexpectedly("the motor link was lost during the calibration drive; the motors were stopped")


@dataclass(frozen=True)
class DeadBandSteps:
    """Duties tried per wheel and whether the wheel turned at each."""

    left: tuple[tuple[float, bool], ...]
    right: tuple[tuple[float, bool], ...]


@dataclass(frozen=True)
class DeadBand:
    left: float
    right: float

    @property
    def dead_band(self) -> float:
        """The one dead band the wheel mapping uses: the larger, so both wheels turn at any
        non-zero command."""
        return max(self.left, self.right)


def dead_band_from_steps(steps: DeadBandSteps, *, source: str = "readings") -> DeadBand:
    """Per wheel, the smallest duty at which it turned; every larger duty tried must have
    turned it too (else the readings contradict each other)."""
    found = {}
    lo, hi = robot_key_bounds("motor_dead_band")
    for side in ("left", "right"):
        tried = sorted(getattr(steps, side))
        turned = [d for d, moved in tried if moved]
        if not turned:
            top = f"up to duty {tried[-1][0]:g}" if tried else "(no steps)"
            raise UsageError(
                f"{source}: the {side} wheel never turned {top}: check its wiring, the battery and that nothing blocks it"
            )
        first = turned[0]
        stalled = [d for d, moved in tried if d > first and not moved]
        if stalled:
            raise UsageError(
                f"{source}: the {side} wheel turned at duty {first:g} but not at {stalled[0]:g}; repeat the steps"
            )
        if not lo <= first <= hi:
            raise UsageError(f"{source}: the {side} wheel's dead band {first:g} is outside [{lo:g}, {hi:g}] (`[robot] motor_dead_band`)")
        found[side] = first
    return DeadBand(found["left"], found["right"])


@dataclass(frozen=True)
class StraightDrive:
    """A drive at equal commanded wheel speeds with the trims ``trim_left``/``trim_right``:
    either the end point in the start frame (``distance_m`` ahead, ``drift_m`` to the left) or
    the distance each wheel travelled (``left_m``, ``right_m``)."""

    trim_left: float
    trim_right: float
    distance_m: float | None = None
    drift_m: float | None = None
    left_m: float | None = None
    right_m: float | None = None


def speed_ratio(drive: StraightDrive, wheel_base_m: float, *, source: str = "readings") -> float:
    """Right over left wheel speed during ``drive``.

    From the end point: a drive at constant curvature ends on the circle through the start,
    tangent to the start heading: ``k = 2 y / (x^2 + y^2)``, and the wheels' speeds are
    ``v (1 -/+ k B / 2)``. From the wheels' distances: their ratio."""
    if drive.left_m is not None or drive.right_m is not None:
        if drive.left_m is None or drive.right_m is None or drive.left_m <= 0 or drive.right_m <= 0:
            raise UsageError(f"{source}: `left_m` and `right_m` must both be positive distances; got {drive.left_m!r}, {drive.right_m!r}")
        ratio = drive.right_m / drive.left_m
    else:
        x, y = drive.distance_m, drive.drift_m
        if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)) or x <= 0:
            raise UsageError(f"{source}: a straight drive needs `distance_m` > 0 and `drift_m` (or `left_m` and `right_m`); got {x!r}, {y!r}")
        k = 2.0 * y / (x * x + y * y)
        half = k * wheel_base_m / 2.0
        ratio = (1.0 + half) / (1.0 - half) if abs(half) < 1.0 else math.inf
    if not (1.0 / MAX_SPEED_RATIO <= ratio <= MAX_SPEED_RATIO):
        raise UsageError(
            f"{source}: the wheels' speeds differ by more than 1:{MAX_SPEED_RATIO:g} (right/left {ratio:.3g}); "
            "that is a fault (a wheel slipping or dragging, a motor wired weak), not a trim error"
        )
    return ratio


def trims_for_ratio(ratio: float, trim_left: float, trim_right: float, *, source: str = "readings") -> tuple[float, float]:
    """New trims that make the wheels equally fast, given the right/left speed ``ratio`` measured
    with ``trim_left``/``trim_right``: the faster wheel is slowed to the slower one, so the
    larger trim is 1 and the full-duty speed stays one the slower wheel can reach."""
    left, right = trim_left, trim_right / ratio
    top = max(left, right)
    left, right = left / top, right / top
    lo, hi = robot_key_bounds("trim_left")
    for side, value in (("left", left), ("right", right)):
        if not lo <= value <= hi:
            raise UsageError(f"{source}: the {side} trim {value:.3f} is outside [{lo:g}, {hi:g}] (`[robot] trim_{side}`)")
    return round(left, 4), round(right, 4)


@dataclass(frozen=True)
class MotorReadings:
    steps: DeadBandSteps | None = None
    straight: StraightDrive | None = None

    def to_toml(self) -> str:
        data: dict[str, Any] = {}
        if self.steps is not None:
            data["dead_band"] = {
                "left_duty": [d for d, _ in self.steps.left],
                "left_turned": [m for _, m in self.steps.left],
                "right_duty": [d for d, _ in self.steps.right],
                "right_turned": [m for _, m in self.steps.right],
            }
        if self.straight is not None:
            data["straight"] = {k: v for k, v in dataclasses.asdict(self.straight).items() if v is not None}
        return "# motor calibration readings (robot calibrate motors --readings FILE)\n\n" + dump_toml(data)


def read_motor_readings(path: str | Path, *, trim_left: float, trim_right: float) -> MotorReadings:
    """The motors' readings TOML (docs/calibration.md): ``[dead_band]`` with ``left_duty``,
    ``left_turned``, ``right_duty``, ``right_turned``, and/or ``[straight]`` with ``distance_m``
    and ``drift_m`` (or ``left_m`` and ``right_m``) and optionally the ``trim_left`` /
    ``trim_right`` the drive was made with (default: the given ones, the configuration's)."""
    path = Path(path)
    where = f"`--readings` {path}"
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{where}: file not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise UsageError(f"{where}: cannot read: {exc}") from None
    unknown = sorted(set(data) - {"dead_band", "straight"})
    if unknown or not data:
        raise UsageError(f"{where}: expected the tables [dead_band] and/or [straight]; got {sorted(data) or 'none'}")

    def table(name: str, allowed: set[str]) -> dict[str, Any]:
        t = data[name]
        if not isinstance(t, dict):
            raise UsageError(f"{where}: `{name}` must be a table")
        extra = sorted(set(t) - allowed)
        if extra:
            raise UsageError(f"{where}: unknown key(s) {', '.join(f'{name}.{k}' for k in extra)}; allowed: {', '.join(sorted(allowed))}")
        return t

    steps = None
    if "dead_band" in data:
        t = table("dead_band", {"left_duty", "left_turned", "right_duty", "right_turned"})
        sides = {}
        for side in ("left", "right"):
            duty, turned = t.get(f"{side}_duty"), t.get(f"{side}_turned")
            if (
                not isinstance(duty, list)
                or not isinstance(turned, list)
                or len(duty) != len(turned)
                or not duty
                or not all(isinstance(d, int | float) and not isinstance(d, bool) and 0 <= d <= 1 for d in duty)
                or not all(isinstance(m, bool) for m in turned)
            ):
                raise UsageError(
                    f"{where}: `dead_band.{side}_duty` (duties in [0, 1]) and `dead_band.{side}_turned` "
                    f"(true/false) must be lists of the same length; got {duty!r} and {turned!r}"
                )
            sides[side] = tuple((float(d), bool(m)) for d, m in zip(duty, turned, strict=True))
        steps = DeadBandSteps(sides["left"], sides["right"])
    straight = None
    if "straight" in data:
        t = table("straight", {"distance_m", "drift_m", "left_m", "right_m", "trim_left", "trim_right"})
        for key, value in t.items():
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise UsageError(f"{where}: `straight.{key}` must be a number; got {value!r}")
        lo, hi = robot_key_bounds("trim_left")
        for key in ("trim_left", "trim_right"):
            if key in t and not lo <= t[key] <= hi:
                raise UsageError(f"{where}: `straight.{key}` must be in [{lo:g}, {hi:g}]; got {t[key]!r}")
        straight = StraightDrive(
            trim_left=float(t.get("trim_left", trim_left)),
            trim_right=float(t.get("trim_right", trim_right)),
            **{k: float(t[k]) for k in ("distance_m", "drift_m", "left_m", "right_m") if k in t},
        )
    return MotorReadings(steps, straight)


def guided_dead_band(motors: Any, runner: asyncio.Runner, operator: Operator, drive: MotorDrive) -> DeadBandSteps:
    """Each wheel alone, forward, at rising duties (``drive.duties()``), ``pulse_s`` each; after
    each pulse the operator says whether the wheel turned. A wheel's steps end at the first
    that turned it."""
    sides: dict[str, list[tuple[float, bool]]] = {"left": [], "right": []}
    for side in ("left", "right"):
        operator.wait(
            f"Dead band, {side} wheel: the robot on the floor with 30 cm free around it; "
            f"the {side} wheel will be pulsed forward at rising duty, {drive.pulse_s:g} s each."
        )
        for duty in drive.duties():
            left, right = (duty, 0.0) if side == "left" else (0.0, duty)
            runner.run(hold_wheels(motors, left, right, drive.pulse_s, settle_s=drive.settle_s))
            moved = operator.confirm(f"  duty {duty:.3f}: did the {side} wheel turn?")
            sides[side].append((duty, moved))
            if moved:
                break
    return DeadBandSteps(tuple(sides["left"]), tuple(sides["right"]))


def guided_straight(
    motors: Any, runner: asyncio.Runner, operator: Operator, robot: RobotConfig, drive: MotorDrive
) -> StraightDrive:
    """A straight drive at ``speed_m_s`` for ``drive_s`` through the firmware's own wheel
    mapping (its trims and dead band); the operator measures where the robot ended."""
    from robot.control import wheel_duties

    left, right = wheel_duties(drive.speed_m_s, 0.0, robot)
    nominal = drive.speed_m_s * drive.drive_s
    operator.wait(
        f"Trim: mark the robot's start position and heading (e.g. tape along its side), with "
        f"{nominal + 0.5:.1f} m free ahead; it will drive straight for {drive.drive_s:g} s at "
        f"{drive.speed_m_s:g} m/s (about {nominal:.2f} m)."
    )
    runner.run(hold_wheels(motors, left, right, drive.drive_s, settle_s=drive.settle_s))
    distance = operator.number("  distance travelled along the start heading, m", 0.01, 2.0 * nominal + 0.5)
    drift = operator.number("  sideways drift from the start line, m (+ left, - right)", -distance, distance)
    return StraightDrive(robot.trim_left, robot.trim_right, distance_m=distance, drift_m=drift)


@dataclass(frozen=True)
class MotorCalibration:
    readings: MotorReadings
    dead_band: DeadBand | None
    ratio: float | None
    trims: tuple[float, float] | None

    def robot_keys(self) -> dict[str, float]:
        keys: dict[str, float] = {}
        if self.dead_band is not None:
            keys["motor_dead_band"] = self.dead_band.dead_band
        if self.trims is not None:
            keys["trim_left"], keys["trim_right"] = self.trims
        return keys

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"keys": self.robot_keys()}
        if self.dead_band is not None:
            out["dead_band"] = {"left": self.dead_band.left, "right": self.dead_band.right}
        if self.ratio is not None:
            out["speed_ratio_right_left"] = self.ratio
        return out


def motor_calibration(readings: MotorReadings, wheel_base_m: float, *, source: str = "readings") -> MotorCalibration:
    """Dead band and trims from the readings (either may be absent)."""
    dead_band = dead_band_from_steps(readings.steps, source=source) if readings.steps is not None else None
    ratio = trims = None
    if readings.straight is not None:
        s = readings.straight
        ratio = speed_ratio(s, wheel_base_m, source=source)
        trims = trims_for_ratio(ratio, s.trim_left, s.trim_right, source=source)
    return MotorCalibration(readings, dead_band, ratio, trims)


def guided_motor_calibration(
    motors: Any,
    runner: asyncio.Runner,
    operator: Operator,
    robot: RobotConfig,
    drive: MotorDrive,
    *,
    dead_band: bool = True,
    trim: bool = True,
) -> MotorCalibration:
    """The dead band first, then the straight drive with the new dead band (the trims are
    exact only when the dead band compensation is right). The motors are stopped on every
    way out; the caller holds the hardware lock and closes the motors."""
    try:
        steps = guided_dead_band(motors, runner, operator, drive) if dead_band else None
        found = dead_band_from_steps(steps, source="dead band steps") if steps is not None else None
        straight = None
        if trim:
            mapping = robot if found is None else dataclasses.replace(robot, motor_dead_band=found.dead_band)
            straight = guided_straight(motors, runner, operator, mapping, drive)
    finally:
        motors.stop()
    return motor_calibration(MotorReadings(steps, straight), robot.wheel_base_m, source="guided drive")

