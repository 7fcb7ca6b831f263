"""``robot replay``: the perception run offline on a recording or a video, into a new recording.

The frames come from an MCAP recording's ``/camera/image`` (read up to its last complete
chunk if it was cut short) or from any video ``cv2.VideoCapture`` reads. Each frame goes
through the same conversion as the Pi's lores stream (resized to the configured camera size,
BGR -> I420 -> :class:`drivers.types.Frame`) and then through the path follower and the
obstacle detector exactly as the firmware's ``path`` and ``detect`` tasks run them, dead
reckoning included: a recording's ``/command`` messages drive the same odometry, so a moving
robot's frames are compared against the previous frame aligned by the floor homography. A
video has no commands: its frames count as taken by a robot standing still.

The outputs (``/camera/image``, ``/path``, ``/detections``, ``/detections/mask``) go to a new
recording with the input's timestamps, so the two open side by side in Foxglove.
"""

from __future__ import annotations

import base64
import dataclasses
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.camera import i420_from_bgr
from drivers.types import Frame
from drivers.yuv import frame_from_yuv420
from robot.app import ground_plane
from robot.config import Config
from robot.errors import UsageError
from robot.perception.motion import Odometry
from robot.perception.obstacles import ObstacleDetector, Obstacles
from robot.perception.path import ColourPathFollower, frame_is_dark
from robot.recording import TOPICS, EncodedImage, McapRecorder, Recording, decode_image, is_mcap
from robot.state import PathEstimate

#: a video whose container reports no usable frame rate is taken at this rate
DEFAULT_VIDEO_FPS = 30.0


def default_out_dir(source: str | Path) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"replay-{stamp}-{Path(source).stem}"


class OfflinePerception:
    """The firmware's ``path`` and ``detect`` steps on frames handed in one by one.

    Mirrors ``Firmware._path_step`` / ``Firmware._detect_step``: a dark frame resets the
    detector; while the odometry says the robot moved, the detector gets the motion since the
    previous frame; a motion the odometry cannot give resets it."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        ground = ground_plane(cfg)
        self.follower = ColourPathFollower(
            cfg.path, ground, lookahead_m=cfg.control.lookahead_m, black_luma=cfg.safety.black_frame_luma
        )
        try:
            self.detector = ObstacleDetector(
                cfg.detect, ground, sonar_x_m=cfg.robot.sonar_x_m, half_width_m=cfg.robot.half_width_m
            )
        except ValueError as exc:
            raise UsageError(
                f"`robot.camera_width_px` x `robot.camera_height_px` = {cfg.robot.camera_width_px}x"
                f"{cfg.robot.camera_height_px}: {exc}"
            ) from None
        self.odometry = Odometry(lag_s=cfg.robot.motor_lag_s)
        self._previous_t: float | None = None

    def command(self, t: float, linear_m_s: float, angular_rad_s: float) -> None:
        self.odometry.advance(t, linear_m_s, angular_rad_s)

    def process(self, frame: Frame) -> tuple[PathEstimate, Obstacles | None]:
        path = self.follower.estimate(frame)
        previous, self._previous_t = self._previous_t, frame.t
        if frame_is_dark(frame, self.cfg.safety.black_frame_luma):
            self.detector.reset()
            return path, None
        motion = None
        if previous is not None and self.odometry.moving_between(
            frame.t - 0.5, frame.t, speed_m_s=self.cfg.detect.still_speed_m_s
        ):
            motion = self.odometry.motion_between(previous, frame.t)
            if motion is None:
                self.detector.reset()
                return path, None
        return path, self.detector.process(frame.t, frame.gray.astype(np.float32), motion)


@dataclass
class ReplayResult:
    source: Path
    kind: str
    out_dir: Path
    frames: int = 0
    #: loop time of each frame replayed, in order
    frame_times: list[float] = field(default_factory=list)
    #: (width, height) of the input frames when they had to be resized, else ``None``
    resized_from: tuple[int, int] | None = None
    dark_frames: int = 0
    frames_with_obstacles: int = 0
    detections: int = 0
    nearest_ahead_m: float | None = None
    path_found: int = 0
    commands: int = 0
    #: what the reader recovered from a recording that was cut short, else ``None``
    recovery: str | None = None
    recording_stopped: str | None = None
    files: list[Path] = field(default_factory=list)
    wall_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("frame_times")
        d["source"], d["out_dir"] = str(self.source), str(self.out_dir)
        d["files"] = [str(f) for f in self.files]
        return d

    def format(self) -> str:
        size = f", resized from {self.resized_from[0]}x{self.resized_from[1]}" if self.resized_from else ""
        lines = [f"replayed {self.frames} frames from {self.source} ({self.kind}{size}) in {self.wall_s:.1f} s"]
        if self.recovery:
            lines.append(f"  cut short: {self.recovery}")
        ahead = f", nearest ahead {self.nearest_ahead_m:.2f} m" if self.nearest_ahead_m is not None else ""
        lines.append(
            f"  obstacles: {self.detections} detections in {self.frames_with_obstacles} frames{ahead}; "
            f"{self.dark_frames} dark frames"
        )
        lines.append(f"  tape found in {self.path_found} of {self.frames} frames; {self.commands} commands fed the odometry")
        total = sum(f.stat().st_size for f in self.files if f.exists())
        lines.append(f"  output: {self.out_dir} ({len(self.files)} file(s), {total / 1e6:.2f} MB)")
        if self.recording_stopped:
            lines.append(f"  recording stopped: {self.recording_stopped}")
        return "\n".join(lines)


# -- frame sources ----------------------------------------------------------------------------

#: ("frame", t, bgr, jpeg bytes or None) or ("command", t, linear, angular)
Event = tuple[Any, ...]


def _mcap_events(recording: Recording) -> Iterator[Event]:
    offset: float | None = None
    for message in recording:
        if offset is None:
            offset = float(recording.metadata.get("time_offset_s", 0.0))
        t = message.unix_s - offset
        value = message.value
        if not isinstance(value, dict):
            raise UsageError(
                f"{recording.path}: {message.topic} is not JSON-encoded ({message.schema or 'no schema'}); "
                "replay reads the JSON channels this firmware records"
            )
        if message.topic == TOPICS["frame"]:
            raw = None
            if value.get("format") == "jpeg":
                raw = base64.b64decode(value["data"])
            yield ("frame", t, decode_image(value), raw)
        else:
            yield ("command", t, float(value["linear_m_s"]), float(value["angular_rad_s"]))


def _video_events(capture: cv2.VideoCapture, first: np.ndarray, fps: float) -> Iterator[Event]:
    index = 0
    image: np.ndarray | None = first
    try:
        while image is not None:
            yield ("frame", index / fps, image, None)
            index += 1
            ok, image = capture.read()
            if not ok:
                image = None
    finally:
        capture.release()


def _open_source(source: Path) -> tuple[str, Iterator[Event], Recording | None, float]:
    """(kind, events, recording or None, time offset) for ``source``."""
    if not source.exists():
        raise UsageError(f"{source}: no such file (an MCAP recording, a run folder or a video OpenCV reads)")
    if source.is_dir() or is_mcap(source) or source.suffix.lower() == ".mcap":
        recording = Recording(source, topics=(TOPICS["frame"], TOPICS["command"]))
        return "mcap", _mcap_events(recording), recording, 0.0
    capture = cv2.VideoCapture(str(source))
    ok, first = capture.read() if capture.isOpened() else (False, None)
    if not ok or first is None:
        capture.release()
        raise UsageError(f"{source}: not an MCAP recording, and cv2.VideoCapture cannot read it as a video")
    fps = capture.get(cv2.CAP_PROP_FPS)
    if not (np.isfinite(fps) and 0 < fps <= 240):
        fps = DEFAULT_VIDEO_FPS
    return "video", _video_events(capture, first, float(fps)), None, time.time()


# -- the replay -------------------------------------------------------------------------------


def replay(
    source: str | Path,
    out_dir: str | Path,
    cfg: Config | None = None,
    *,
    progress: Callable[[int], None] | None = None,
) -> ReplayResult:
    """Run the perception on every frame of ``source`` and record its outputs in ``out_dir``.

    Frames of another size than ``[robot] camera_width_px x camera_height_px`` are resized to
    it (the geometry and the detector are built for that size); the result says so."""
    cfg = cfg or Config()
    source = Path(source)
    started = time.perf_counter()
    kind, events, recording, offset = _open_source(source)
    perception = OfflinePerception(cfg)
    size = (cfg.robot.camera_width_px, cfg.robot.camera_height_px)
    result = ReplayResult(source=source, kind=kind, out_dir=Path(out_dir))
    recorder: McapRecorder | None = None
    try:
        for event in events:
            if event[0] == "command":
                _kind, t, linear, angular = event
                perception.command(t, linear, angular)
                result.commands += 1
                continue
            if recorder is None:
                if recording is not None:
                    offset = float(recording.metadata.get("time_offset_s", 0.0))
                recorder = McapRecorder(
                    out_dir, frame_every=1, jpeg_quality=cfg.service.jpeg_quality, flush_s=cfg.service.flush_s,
                    max_file_mb=cfg.service.max_file_mb, min_free_mb=cfg.service.min_free_mb,
                    time_offset_s=offset, blocking=True, metadata={"replay_of": str(source)},
                )
            _kind, t, bgr, raw = event
            same_size = (bgr.shape[1], bgr.shape[0]) == size
            if not same_size and result.resized_from is None:
                result.resized_from = (bgr.shape[1], bgr.shape[0])
            frame = frame_from_yuv420(t, result.frames, i420_from_bgr(bgr, size), size)
            path, obstacles = perception.process(frame)
            # the recording's own JPEG when it is the picture perception saw, else a new one
            recorder.write("frame", t, EncodedImage(t, raw) if raw is not None and same_size else frame)
            recorder.write("path", path.t, path)
            result.frames += 1
            result.frame_times.append(t)
            result.path_found += int(path.found)
            if obstacles is None:
                result.dark_frames += 1
            else:
                recorder.write("obstacles", obstacles.t, obstacles)
                if obstacles.items:
                    result.frames_with_obstacles += 1
                    result.detections += len(obstacles.items)
                if obstacles.ahead_m is not None and (
                    result.nearest_ahead_m is None or obstacles.ahead_m < result.nearest_ahead_m
                ):
                    result.nearest_ahead_m = obstacles.ahead_m
            if progress is not None:
                progress(result.frames)
    finally:
        if recorder is not None:
            recorder.close()
            result.files = list(recorder.files)
            result.recording_stopped = recorder.recording_stopped
    if recording is not None and recording.truncated:
        result.recovery = recording.describe()
    if result.frames == 0:
        what = f" ({recording.describe()})" if recording is not None else ""
        raise UsageError(f"{source}: no camera frames on {TOPICS['frame']} to replay{what}")
    result.wall_s = time.perf_counter() - started
    return result
