"""Cameras: the Pi camera through picamera2, and replay of a video file.

Both implement :class:`drivers.base.Camera` and build every frame with
:func:`drivers.yuv.frame_from_yuv420` from an I420 array, so perception sees the same
conversion whether the pixels came from the Pi's ``lores`` stream or from a file.

:class:`Picamera2Camera` (the robot)
    Asks picamera2 for a full-field sensor mode (1640x1232 binned on the IMX219; the small
    640x480 mode crops the sensor and silently changes the field of view), a small ``main``
    stream and a YUV420 ``lores`` stream of the frame size (on a Pi 4 lores must be YUV).
    Frames come through a chain of non-blocking ``capture_request(wait=False,
    signal_function=...)`` calls: the signal function runs on picamera2's own thread and only
    hands the finished job to the event loop with ``loop.call_soon_threadsafe``; everything
    else (``wait(job)``, ``make_array``, ``get_metadata``, ``release``) happens on the loop
    thread, and the loop thread never blocks on the camera. ``Frame.t`` is the request's
    ``SensorTimestamp`` (ns on CLOCK_MONOTONIC on the Pi, the clock of ``loop.time()``).

:class:`VideoFileCamera` (replay)
    Frames from anything ``cv2.VideoCapture`` opens, or from a folder of numbered images,
    resized, converted BGR -> I420 -> Frame, and delivered by ``loop.call_at`` timers on the
    loop's own clock (never a thread), so it runs unchanged on a virtual clock.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import re
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.errors import (
    CameraError,
    CameraUnavailable,
    DriverClosed,
    DriverConfigError,
    DroppedFrame,
)
from drivers.types import Frame
from drivers.yuv import frame_from_yuv420

_log = logging.getLogger(__name__)

#: bit depth of the sensor mode asked for (the IMX219's binned full-field mode is 10-bit)
SENSOR_BIT_DEPTH = 10
#: frame buffers per stream: one filling, one queued by picamera2 (``queue=True`` keeps the
#: newest completed request), one in the driver's hands, one spare for jitter
BUFFER_COUNT = 4
#: a mode is full-field when its crop covers at least this fraction of the active pixel
#: array in both directions
FULL_FIELD_MIN_FRACTION = 0.99
#: a gap between sensor timestamps above this many frame periods means frames were dropped
DROP_GAP_PERIODS = 1.5
#: after this many failed requests in a row the camera is declared faulty and stops
MAX_CONSECUTIVE_ERRORS = 5
#: highest frame rate any driver here accepts, Hz
MAX_FPS = 240.0
#: file name endings read from a folder of numbered images
IMAGE_SUFFIXES = (".bmp", ".jpeg", ".jpg", ".pgm", ".png", ".ppm", ".tif", ".tiff", ".webp")
#: frame rate of a folder of images when ``fps`` is not given, Hz (the robot's camera rate)
DEFAULT_IMAGE_FOLDER_FPS = 30.0

_PICAMERA2_INSTALL_HINT = (
    "install python3-picamera2 from apt (sudo apt install python3-picamera2) and run from a "
    "venv made with --system-site-packages; `pip install picamera2` does not import off the "
    "Pi because it has no libcamera bindings"
)


# --------------------------------------------------------------------------------------------
# parameter checks and small pure functions


def check_frame_size(parameter: str, value: object) -> tuple[int, int]:
    """``value`` as a (width, height) pair of even positive ints (I420 needs even sizes)."""
    if (
        isinstance(value, tuple | list)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 and v % 2 == 0 for v in value)
    ):
        return int(value[0]), int(value[1])
    raise DriverConfigError(parameter, value, "a (width, height) pair of even ints > 0")


def check_fps(parameter: str, value: object, max_fps: float = MAX_FPS) -> float:
    """``value`` as a frame rate in Hz, a finite number in (0, ``max_fps``]."""
    if (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and 0.0 < value <= max_fps
    ):
        return float(value)
    raise DriverConfigError(parameter, value, f"a number in (0, {max_fps:g}]")


def check_timeout(parameter: str, value: object) -> float:
    """``value`` as a finite, non-negative number of seconds."""
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value >= 0:
        return float(value)
    raise DriverConfigError(parameter, value, "a finite number of seconds >= 0")


def frame_duration_us(fps: float) -> int:
    """The frame duration libcamera's ``FrameDurationLimits`` control takes, microseconds."""
    return round(1e6 / fps)


def describe_mode(mode: dict[str, Any]) -> str:
    """A sensor mode from picamera2's ``sensor_modes`` as text, e.g. ``1640x1232 10-bit SRGGB10_CSI2P``."""
    width, height = mode.get("size", ("?", "?"))
    return f"{width}x{height} {mode.get('bit_depth', '?')}-bit {mode.get('format', '?')}"


def find_sensor_mode(
    sensor_modes: list[dict[str, Any]], output_size: tuple[int, int], bit_depth: int
) -> dict[str, Any] | None:
    """The entry of picamera2's ``sensor_modes`` with this output size and bit depth, if any."""
    for mode in sensor_modes:
        if tuple(mode.get("size", ())) == tuple(output_size) and mode.get("bit_depth") == bit_depth:
            return mode
    return None


def active_array_size(camera_properties: dict[str, Any], sensor_modes: list[dict[str, Any]]) -> tuple[int, int]:
    """Width and height of the sensor's active pixel array, the reference for "full field".

    Taken from ``PixelArrayActiveAreas`` (libcamera's active area; ``ScalerCrop`` and so the
    modes' ``crop_limits`` are in its coordinates), else ``PixelArraySize``, and never less
    than the largest ``crop_limits`` of any mode. ``PixelArraySize`` alone can be larger than
    every possible crop (the IMX219 reports 3296x2480 around a 3280x2464 active area).
    """
    width = height = 0
    areas = camera_properties.get("PixelArrayActiveAreas")
    if areas:
        width, height = int(areas[0][2]), int(areas[0][3])
    elif camera_properties.get("PixelArraySize"):
        width, height = (int(v) for v in camera_properties["PixelArraySize"])
    for mode in sensor_modes:
        crop = mode.get("crop_limits")
        if crop:
            width, height = max(width, int(crop[2])), max(height, int(crop[3]))
    if width <= 0 or height <= 0:
        raise CameraError(
            "cannot tell the sensor's full field: camera_properties has no PixelArrayActiveAreas "
            "or PixelArraySize and no sensor mode has crop_limits"
        )
    return width, height


def check_full_field(mode: dict[str, Any], array_size: tuple[int, int], what: str) -> None:
    """Raise :class:`CameraError` unless ``mode`` reads (nearly) the whole active pixel array."""
    crop = mode.get("crop_limits")
    if not crop:
        raise CameraError(f"{what} sensor mode {describe_mode(mode)} has no crop_limits; cannot check its field of view")
    crop_w, crop_h = int(crop[2]), int(crop[3])
    full_w, full_h = array_size
    if crop_w < FULL_FIELD_MIN_FRACTION * full_w or crop_h < FULL_FIELD_MIN_FRACTION * full_h:
        raise CameraError(
            f"{what} sensor mode {describe_mode(mode)} crops the sensor to "
            f"{crop_w}x{crop_h} at ({crop[0]}, {crop[1]}) of the full {full_w}x{full_h}: the field of "
            "view would shrink; ask for a full-field (binned) mode, 1640x1232 on the IMX219"
        )


def yuv420_without_padding(yuv: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The packed (H * 3 / 2, W) I420 array from picamera2's ``make_array`` of a YUV420 stream.

    picamera2 returns YUV420 as (H * 3 / 2, stride): the Y plane is H rows of ``stride``
    bytes, then the U and V planes of H / 2 rows of ``stride / 2`` bytes each, folded into
    rows of ``stride``. When the stride is wider than the image, the padding is cut from each
    plane's rows. An array that is already packed is returned as it is.
    """
    width, height = size
    if yuv.ndim != 2 or yuv.shape[0] != height * 3 // 2 or yuv.shape[1] < width or yuv.dtype != np.uint8:
        return yuv  # frame_from_yuv420 reports the bad shape with the expected one
    stride = yuv.shape[1]
    if stride == width:
        return yuv
    if stride % 2:
        raise CameraError(f"YUV420 stride must be even; got {stride} for width {width}")
    flat = yuv.reshape(-1)
    y_plane = yuv[:height, :width]
    chroma_len = (height // 2) * (stride // 2)
    u_plane = flat[height * stride : height * stride + chroma_len].reshape(height // 2, stride // 2)
    v_plane = flat[height * stride + chroma_len : height * stride + 2 * chroma_len].reshape(height // 2, stride // 2)
    packed = np.concatenate(
        (y_plane.reshape(-1), u_plane[:, : width // 2].reshape(-1), v_plane[:, : width // 2].reshape(-1))
    )
    return packed.reshape(height * 3 // 2, width)


def frames_dropped_between(previous_t: float, t: float, period_s: float) -> int:
    """Frames missing between two sensor timestamps ``period_s`` apart nominally.

    A gap above :data:`DROP_GAP_PERIODS` periods counts ``round(gap / period) - 1`` frames
    (at least one). picamera2's per-request metadata carries no frame counter (libcamera's
    buffer sequence number is not in ``get_metadata()``), so timestamps are the evidence.
    """
    gap_s = t - previous_t
    if gap_s <= DROP_GAP_PERIODS * period_s:
        return 0
    return max(1, round(gap_s / period_s) - 1)


def i420_from_bgr(bgr: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``bgr`` (H, W, 3) uint8 resized to ``size`` (w, h) and converted to I420, like the Pi's lores stream."""
    if bgr.ndim == 2:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    elif bgr.shape[2] == 4:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_BGRA2BGR)
    if (bgr.shape[1], bgr.shape[0]) != size:
        shrinking = bgr.shape[1] > size[0] or bgr.shape[0] > size[1]
        bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)


# --------------------------------------------------------------------------------------------
# the latest-frame store every camera shares (the simulator's too)


class FrameFeed:
    """Keeps the latest frame and wakes the coroutines waiting in :meth:`wait_frame`.

    Only ever touched from the event loop's thread.
    """

    size: tuple[int, int]
    frame_period_s: float

    def _init_feed(self) -> None:
        self._latest: Frame | None = None
        self._seq = 0
        self._waiters: list[tuple[int, asyncio.Future[Frame | None]]] = []
        self._closed = False
        self._fault: CameraError | None = None
        #: frames handed to consumers so far
        self.frames_delivered = 0
        #: frames the source produced that never reached a consumer
        self.frames_dropped = 0

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def fault(self) -> CameraError | None:
        """The error that stopped the camera for good, or ``None`` while it is healthy."""
        return self._fault

    def latest(self) -> Frame | None:
        """The newest frame delivered so far (``None`` before the first). Never blocks."""
        return self._latest

    async def wait_frame(self, after_seq: int, timeout_s: float) -> Frame | None:
        """The newest frame once its ``seq > after_seq``, or ``None`` after ``timeout_s``.

        Returns at once when the latest frame is already newer. ``close()`` wakes every
        waiter with ``None``. Raises :class:`DriverClosed` when called after ``close()``, and
        the camera's :attr:`fault` (a :class:`CameraError`) once it has stopped delivering
        for good, so that the task reading frames fails loudly instead of waiting forever.
        """
        timeout_s = check_timeout("timeout_s", timeout_s)
        if isinstance(after_seq, bool) or not isinstance(after_seq, int):
            raise DriverConfigError("after_seq", after_seq, "an int")
        self._check_usable()
        frame = self._latest
        if frame is not None and frame.seq > after_seq:
            return frame
        future: asyncio.Future[Frame | None] = asyncio.get_running_loop().create_future()
        waiter = (after_seq, future)
        self._waiters.append(waiter)
        try:
            async with asyncio.timeout(timeout_s):
                return await future
        except TimeoutError:
            return None
        finally:
            if waiter in self._waiters:
                self._waiters.remove(waiter)

    def _check_usable(self) -> None:
        if self._closed:
            raise DriverClosed(f"{type(self).__name__} is closed")
        if self._fault is not None:
            raise self._fault

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _publish(self, frame: Frame) -> None:
        self._latest = frame
        self.frames_delivered += 1
        still_waiting = []
        for after_seq, future in self._waiters:
            if future.done():
                continue
            if frame.seq > after_seq:
                future.set_result(frame)
            else:
                still_waiting.append((after_seq, future))
        self._waiters = still_waiting

    def _wake_all(self) -> None:
        """Release every waiter with ``None`` (close, fault)."""
        waiters, self._waiters = self._waiters, []
        for _, future in waiters:
            if not future.done():
                future.set_result(None)

    def _count_dropped(self, count: int, detail: str) -> None:
        """Count ``count`` lost frames and warn :class:`DroppedFrame`.

        The warning's text holds only the count, so Python's default filter shows each kind
        once instead of once per drop; the details go to the log at DEBUG level.
        """
        self.frames_dropped += count
        _log.debug("%s dropped %d frame(s): %s", type(self).__name__, count, detail)
        warnings.warn(DroppedFrame(f"{type(self).__name__} dropped {count} frame(s)"), stacklevel=2)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# the Pi camera


def _open_picamera2(camera_num: int) -> Any:
    """A new ``picamera2.Picamera2(camera_num)``, imported here so the package imports anywhere."""
    try:
        import picamera2  # the hardware library, imported only when a camera is opened
    except ImportError as exc:
        raise CameraUnavailable(f"picamera2 is not importable ({exc}); {_PICAMERA2_INSTALL_HINT}") from exc
    try:
        return picamera2.Picamera2(camera_num)
    except (RuntimeError, IndexError, OSError) as exc:
        # picamera2 raises RuntimeError("Camera __init__ sequence did not complete.") and
        # IndexError for a camera number that is not attached
        raise CameraUnavailable(
            f"`camera_num` {camera_num}: picamera2 could not open the camera ({exc!r}); check the "
            "ribbon cable, `rpicam-hello --list-cameras`, and that no other process holds the camera"
        ) from exc


def _release_finished(picam2: Any, job: Any) -> None:
    """Release the request of a finished capture job that no loop will take (any thread)."""
    try:
        picam2.wait(job).release()
    except (RuntimeError, OSError, concurrent.futures.CancelledError):
        # picamera2 raises RuntimeError for its own failures; a cancelled job has no request
        _log.exception("could not release a camera request at shutdown")


class _Handoff:
    """Carries finished capture jobs from picamera2's thread to the event loop.

    :meth:`signal` is the ``signal_function`` picamera2 calls on its own thread. It only
    notes the job and schedules :meth:`_take` with ``loop.call_soon_threadsafe``. Each job
    is owned by exactly one party, which releases its request: the loop (``_take``), or,
    when the loop is closed or the camera is closing, whoever finds it here first. A request
    that is never released starves the camera of buffers. Nothing may escape from
    :meth:`signal`: an exception there would end picamera2's event thread.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, on_job: Callable[[Any, Any], None], picam2: Any) -> None:
        self._loop = loop
        self._on_job = on_job
        self._picam2 = picam2
        self._lock = threading.Lock()
        self._jobs: set[Any] = set()
        self._open = True

    def signal(self, job: Any) -> None:
        with self._lock:
            handing = self._open
            if handing:
                self._jobs.add(job)
        if handing:
            try:
                self._loop.call_soon_threadsafe(self._take, job)
                return
            except RuntimeError:  # "Event loop is closed"
                if not self._claim(job):
                    return
        _release_finished(self._picam2, job)

    def _claim(self, job: Any) -> bool:
        with self._lock:
            owned = job in self._jobs
            self._jobs.discard(job)
        return owned

    def _take(self, job: Any) -> None:
        if self._claim(job):
            self._on_job(self._picam2, job)

    def close(self) -> None:
        """Hand over no more jobs; release those finished but not yet taken by the loop."""
        with self._lock:
            self._open = False
            jobs, self._jobs = self._jobs, set()
        for job in jobs:
            _release_finished(self._picam2, job)


class Picamera2Camera(FrameFeed):
    """The Pi camera through picamera2, delivering the ``lores`` stream as :class:`Frame`.

    ``picam2`` is an open ``picamera2.Picamera2`` to use (the driver takes it over and closes
    it); when ``None`` one is opened for ``camera_num``. ``size`` is the (width, height) of
    the lores stream and the frames; ``fps`` the frame rate, fixed with
    ``FrameDurationLimits``; ``sensor_size`` the sensor mode's output size, which must be a
    full-field mode (checked against ``sensor_modes`` and the active pixel array, before and
    after configuring).

    Counters: :attr:`frames_delivered`, :attr:`frames_dropped` (from sensor timestamp gaps,
    each gap also warned as :class:`DroppedFrame`), :attr:`capture_errors`. After
    :data:`MAX_CONSECUTIVE_ERRORS` failed requests in a row the camera stops and
    :attr:`fault` is set; :meth:`wait_frame` then raises it.
    """

    def __init__(
        self,
        *,
        picam2: Any = None,
        size: tuple[int, int] = (320, 240),
        fps: float = 30.0,
        sensor_size: tuple[int, int] = (1640, 1232),
        camera_num: int = 0,
    ) -> None:
        # a camera passed in is handed over: close() closes it, also when this constructor fails
        self._picam2: Any = picam2
        self._loop: asyncio.AbstractEventLoop | None = None
        self._handoff: _Handoff | None = None
        self._init_feed()
        self._last_sensor_t: float | None = None
        self._consecutive_errors = 0
        #: requests that could not be turned into a frame
        self.capture_errors = 0
        #: the sensor mode picamera2 configured (an entry of ``sensor_modes``)
        self.sensor_mode: dict[str, Any] | None = None
        #: the configuration picamera2 applied (``camera_configuration()``)
        self.camera_config: dict[str, Any] | None = None
        self.size = self.sensor_size = (0, 0)
        self.frame_period_s = 0.0
        try:
            self.size = check_frame_size("size", size)
            self.sensor_size = check_frame_size("sensor_size", sensor_size)
            fps = check_fps("fps", fps)
            if isinstance(camera_num, bool) or not isinstance(camera_num, int) or camera_num < 0:
                raise DriverConfigError("camera_num", camera_num, "an int >= 0")
            self.frame_period_s = frame_duration_us(fps) / 1e6
            if self._picam2 is None:
                self._picam2 = _open_picamera2(camera_num)
            self._configure(fps)
        except BaseException:
            self.close()
            raise

    # -- configuration ------------------------------------------------------------------------

    def _configure(self, fps: float) -> None:
        picam2 = self._picam2
        sensor_modes = list(picam2.sensor_modes)  # picamera2 reads them by configuring each once
        array_size = active_array_size(picam2.camera_properties, sensor_modes)
        wanted = find_sensor_mode(sensor_modes, self.sensor_size, SENSOR_BIT_DEPTH)
        if wanted is None:
            available = ", ".join(describe_mode(m) for m in sensor_modes) or "none"
            raise CameraError(
                f"`sensor_size` {self.sensor_size[0]}x{self.sensor_size[1]} {SENSOR_BIT_DEPTH}-bit is not a "
                f"sensor mode of this camera (full field {array_size[0]}x{array_size[1]}); modes: {available}"
            )
        check_full_field(wanted, array_size, "the requested")
        mode_fps = wanted.get("fps")
        if mode_fps and fps > float(mode_fps):
            raise DriverConfigError("fps", fps, f"a number in (0, {float(mode_fps):g}] for sensor mode {describe_mode(wanted)}")
        period_us = frame_duration_us(fps)
        width, height = self.size
        main_size = (min(2 * width, self.sensor_size[0]), min(2 * height, self.sensor_size[1]))
        main_size = (max(main_size[0], width), max(main_size[1], height))
        config = picam2.create_video_configuration(
            main={"size": main_size, "format": "YUV420"},
            lores={"size": self.size, "format": "YUV420"},
            raw=None,
            sensor={"output_size": self.sensor_size, "bit_depth": SENSOR_BIT_DEPTH},
            buffer_count=BUFFER_COUNT,
            controls={"FrameDurationLimits": (period_us, period_us)},
            display=None,
            encode=None,
            queue=True,
        )
        picam2.configure(config)
        applied = picam2.camera_configuration()
        sensor = applied.get("sensor") or {}
        output_size = tuple(sensor.get("output_size") or ())
        chosen = find_sensor_mode(sensor_modes, output_size, sensor.get("bit_depth"))
        if chosen is None:
            raise CameraError(
                f"picamera2 configured sensor output {sensor!r}, which is not one of its sensor modes; "
                f"asked for {describe_mode(wanted)}"
            )
        check_full_field(chosen, array_size, "the configured")
        lores = applied.get("lores") or {}
        if tuple(lores.get("size") or ()) != self.size or lores.get("format") != "YUV420":
            raise CameraError(
                f"picamera2 configured the lores stream as {lores.get('size')} {lores.get('format')}; "
                f"`size` asked for {self.size} YUV420"
            )
        self.sensor_mode = chosen
        self.camera_config = applied

    # -- streaming ----------------------------------------------------------------------------

    def start(self) -> None:
        """Start the camera and the capture chain; call from inside the running event loop."""
        self._check_usable()
        loop = asyncio.get_running_loop()
        if self._loop is not None:
            if self._loop is not loop:
                raise RuntimeError("Picamera2Camera.start() was already called from another event loop")
            return
        handoff = _Handoff(loop, self._on_job, self._picam2)
        try:
            self._picam2.start()  # show_preview=False: picamera2 runs its own event thread
        except RuntimeError as exc:
            raise CameraError(f"picamera2 could not start the camera: {exc}") from exc
        self._loop = loop
        self._handoff = handoff
        self._issue()

    def _issue(self) -> None:
        """Ask picamera2 for the next completed request without waiting for it."""
        if self._closed or self._fault is not None or self._handoff is None:
            return
        try:
            self._picam2.capture_request(wait=False, signal_function=self._handoff.signal)
        except RuntimeError as exc:
            self._set_fault(CameraError(f"picamera2 capture_request failed: {exc}"))

    def _on_job(self, picam2: Any, job: Any) -> None:
        """Runs on the loop thread: take the finished request, release it, publish the frame."""
        try:
            request = picam2.wait(job)  # the job is complete, so this returns at once
        except (RuntimeError, concurrent.futures.CancelledError) as exc:
            self._capture_failed(f"the capture job failed: {exc!r}")
            self._issue()
            return
        error: Exception | None = None
        try:
            if self._closed:
                return
            yuv = request.make_array("lores")
            sensor_timestamp_ns = request.get_metadata()["SensorTimestamp"]
        except (RuntimeError, OSError, ValueError, KeyError) as exc:
            error = exc
        finally:
            request.release()  # always hand the buffers back to the camera, first of all
        if error is not None:
            self._capture_failed(f"reading the request failed: {error!r}")
        else:
            try:
                self._deliver(yuv, sensor_timestamp_ns)
            except (OSError, ValueError) as exc:  # CameraError, FrameFormatError
                self._capture_failed(f"the lores frame is unusable: {exc}")
        self._issue()

    def _deliver(self, yuv: np.ndarray, sensor_timestamp_ns: object) -> None:
        if isinstance(sensor_timestamp_ns, bool) or not isinstance(sensor_timestamp_ns, int):
            raise CameraError(f"SensorTimestamp must be an int of nanoseconds; got {sensor_timestamp_ns!r}")
        t = sensor_timestamp_ns / 1e9
        previous_t = self._last_sensor_t
        if previous_t is not None and t <= previous_t:
            raise CameraError(f"SensorTimestamp went from {previous_t:.6f} s to {t:.6f} s; it must increase")
        if isinstance(yuv, np.ndarray):
            yuv = yuv420_without_padding(yuv, self.size)
        frame = frame_from_yuv420(t, self._seq + 1, yuv, self.size)
        self._next_seq()
        self._last_sensor_t = t
        self._consecutive_errors = 0
        if previous_t is not None:
            missing = frames_dropped_between(previous_t, t, self.frame_period_s)
            if missing:
                self._count_dropped(
                    missing,
                    f"sensor timestamps {previous_t:.6f} s -> {t:.6f} s are {1e3 * (t - previous_t):.1f} ms "
                    f"apart at a {1e3 * self.frame_period_s:.1f} ms frame period",
                )
        self._publish(frame)

    def _capture_failed(self, reason: str) -> None:
        if self._closed:
            return
        self.capture_errors += 1
        self._consecutive_errors += 1
        _log.warning("camera request %d failed: %s", self.capture_errors, reason)
        if self._consecutive_errors >= MAX_CONSECUTIVE_ERRORS:
            self._set_fault(CameraError(f"{self._consecutive_errors} camera requests in a row failed; last: {reason}"))

    def _set_fault(self, error: CameraError) -> None:
        if self._fault is None:
            _log.error("camera stopped: %s", error)
            self._fault = error
        self._wake_all()

    def close(self) -> None:
        """Stop the capture chain, stop and close picamera2; safe to call twice.

        Pending capture jobs are cancelled first (``cancel_all_and_flush``): picamera2 runs
        its jobs in order, so a capture job waiting for a frame that never comes (a loose
        cable) would otherwise hold up ``stop()`` for ever. Requests that finished but did
        not reach the loop yet are released here.
        """
        self._closed = True
        self._loop = None
        picam2, self._picam2 = self._picam2, None
        handoff, self._handoff = self._handoff, None
        self._wake_all()
        if picam2 is None:
            return
        try:
            picam2.cancel_all_and_flush()
            if handoff is not None:
                handoff.close()
            picam2.stop()
        finally:
            picam2.close()


# --------------------------------------------------------------------------------------------
# replay of a video file or a folder of images


def _natural_key(path: Path) -> tuple:
    """Sort key that puts ``frame_2.png`` before ``frame_10.png``."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name))


def numbered_images(folder: Path) -> list[Path]:
    """The image files of ``folder`` in numeric order of their names."""
    images = sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key
    )
    if not images:
        raise CameraError(f"`path` {str(folder)!r} is a folder without images ({', '.join(IMAGE_SUFFIXES)})")
    return images


class VideoFileCamera(FrameFeed):
    """Replays a video file (anything ``cv2.VideoCapture`` reads) or a folder of numbered images.

    Frames are resized to ``size``, converted BGR -> I420 -> :class:`Frame` like the Pi's
    lores stream, and delivered at the file's frame rate (or ``fps``) by ``loop.call_at``
    timers on an absolute grid of the loop's clock; ``Frame.t`` is the loop time of delivery.
    A tick that comes a whole period late delivers the file frame of the slot it falls in
    and drops those of the slots it missed (counted in :attr:`frames_dropped`), as a
    camera's sensor keeps running while nobody reads it. At the
    end of the file it stops (:attr:`finished` becomes True) or, with ``loop_video``, starts
    again from the first frame. Decoding runs on the loop thread (a thread would be invisible
    to a virtual clock), so its cost is charged to the loop: keep replay files small.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        size: tuple[int, int] = (320, 240),
        fps: float | None = None,
        loop_video: bool = False,
    ) -> None:
        self._capture: cv2.VideoCapture | None = None
        self._images: list[Path] | None = None
        self._image_index = 0
        self._timer: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending: np.ndarray | None = None
        self._t0 = 0.0
        self._slot = 0
        self._init_feed()
        #: True once the end of a file without ``loop_video`` was reached
        self.finished = False
        #: times the replay started again from the first frame
        self.loops = 0
        self.path = Path(path)
        self.size = check_frame_size("size", size)
        if fps is not None:
            fps = check_fps("fps", fps)
        if not isinstance(loop_video, bool):
            raise DriverConfigError("loop_video", loop_video, "True or False")
        self.loop_video = loop_video
        try:
            if self.path.is_dir():
                self._images = numbered_images(self.path)
                native_fps = None
            else:
                self._capture = self._open_capture()
                native_fps = self._capture.get(cv2.CAP_PROP_FPS)
            if fps is None:
                fps = self._native_fps(native_fps)
            self.fps = fps
            self.frame_period_s = 1.0 / fps
            self._pending = self._read()
            if self._pending is None:
                raise CameraError(f"`path` {str(self.path)!r}: OpenCV opened it but decoded no frame")
        except BaseException:
            self.close()
            raise

    def _open_capture(self) -> cv2.VideoCapture:
        if not self.path.exists() and "%" not in self.path.name:  # "img_%04d.png" is a sequence
            raise CameraError(f"`path` {str(self.path)!r} does not exist")
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            capture.release()
            raise CameraError(
                f"`path` {str(self.path)!r}: cv2.VideoCapture cannot read it (not a video or image "
                "sequence OpenCV's backends decode)"
            )
        return capture

    def _native_fps(self, native_fps: float | None) -> float:
        if native_fps is None:
            return DEFAULT_IMAGE_FOLDER_FPS
        if math.isfinite(native_fps) and 0.0 < native_fps <= MAX_FPS:
            return float(native_fps)
        raise DriverConfigError(
            "fps", None, f"a number in (0, {MAX_FPS:g}] because {str(self.path)!r} reports a frame rate of {native_fps!r}"
        )

    def _read(self) -> np.ndarray | None:
        """The next BGR image of the source, or ``None`` at its end."""
        if self._images is not None:
            if self._image_index >= len(self._images):
                return None
            image_path = self._images[self._image_index]
            self._image_index += 1
            image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
            if image is None:
                raise CameraError(f"`path` {str(self.path)!r}: cv2.imread cannot read {image_path.name!r}")
            return image
        if self._capture is None:
            return None
        ok, image = self._capture.read()
        return image if ok else None

    def _skip(self) -> bool:
        """Skip one source frame without decoding it; False at the end."""
        if self._images is not None:
            self._image_index += 1
            return self._image_index <= len(self._images)
        return self._capture is not None and self._capture.grab()

    def _rewind(self) -> None:
        self.loops += 1
        if self._images is not None:
            self._image_index = 0
            return
        if self._capture is not None and self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0):
            return
        if self._capture is not None:  # a backend that cannot seek: open it again
            self._capture.release()
        self._capture = self._open_capture()

    def _read_next(self) -> np.ndarray | None:
        image = self._read()
        if image is None and self.loop_video:
            self._rewind()
            image = self._read()
        return image

    def start(self) -> None:
        """Start delivering; the first frame is due now, the next one period later, and so on."""
        self._check_usable()
        loop = asyncio.get_running_loop()
        if self._loop is not None:
            if self._loop is not loop:
                raise RuntimeError("VideoFileCamera.start() was already called from another event loop")
            return
        self._loop = loop
        self._t0 = loop.time()
        self._slot = 0
        self._timer = loop.call_at(self._t0, self._tick)

    def _tick(self) -> None:
        self._timer = None
        loop = self._loop
        if self._closed or loop is None or self._pending is None:
            return
        now = loop.time()
        try:
            # like a sensor, a late tick shows the frame of the slot it falls in; the file
            # frames of the slots it missed are dropped
            current = max(self._slot, math.floor((now - self._t0) / self.frame_period_s + 1e-6))
            missed = current - self._slot
            if missed:
                self._pending = None
                if all(self._skip_one() for _ in range(missed - 1)):
                    self._pending = self._read_next()
                self._count_dropped(missed, f"the loop was {1e3 * (now - self._due(self._slot)):.1f} ms late")
                self._slot = current
            if self._pending is not None:
                yuv = i420_from_bgr(self._pending, self.size)
                self._publish(frame_from_yuv420(now, self._next_seq(), yuv, self.size))
                self._slot += 1
                self._pending = self._read_next()
        except CameraError as exc:
            self._pending = None
            self._fault = exc
            _log.error("video replay stopped: %s", exc)
            self._wake_all()
            return
        if self._pending is None:
            self.finished = True
            return
        self._timer = loop.call_at(self._due(self._slot), self._tick)

    def _skip_one(self) -> bool:
        """Pass over the source frame of a missed slot; False at the end of a file that does not loop."""
        if self._skip():
            return True
        if not self.loop_video:
            return False
        self._rewind()
        return self._skip()

    def _due(self, slot: int) -> float:
        return self._t0 + slot * self.frame_period_s

    def close(self) -> None:
        """Stop the timers and release the file; safe to call twice."""
        self._closed = True
        timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()
        self._loop = None
        self._pending = None
        self._wake_all()
        capture, self._capture = self._capture, None
        if capture is not None:
            capture.release()
