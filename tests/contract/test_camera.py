"""Contract tests for cameras, and the picamera2 and video-replay drivers' own behaviour.

The ``check_*`` coroutines are what any :class:`drivers.base.Camera` must do. They run for
every backend of the ``camera_kind`` fixture: ``Picamera2Camera`` on the picamera2 test
double (``tests/picamera2_double.py``, whose camera completes frames on a thread of its own
like libcamera), ``VideoFileCamera`` on a short video written here with ``cv2.VideoWriter``,
and, with ``ROBOT_HW_TESTS=1`` on the robot, ``Picamera2Camera`` on the real camera
(gpiozero's ``test_real_pins.py`` pattern).

The contract runs on a real asyncio loop in asyncio's debug mode (which also rejects
non-thread-safe loop calls from other threads). The replay camera's timing tests run on a
small virtual-time loop (:class:`VirtualTimeLoop`), whose clock jumps to the next timer
when nothing is ready, as the simulation's does.
"""

from __future__ import annotations

import asyncio
import os
import selectors
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from drivers.base import Camera
from drivers.camera import (
    MAX_CONSECUTIVE_ERRORS,
    Picamera2Camera,
    VideoFileCamera,
    active_array_size,
    frames_dropped_between,
    i420_from_bgr,
    yuv420_without_padding,
)
from drivers.errors import (
    CameraError,
    CameraUnavailable,
    DriverClosed,
    DriverConfigError,
    DroppedFrame,
)
from drivers.yuv import frame_from_yuv420
from tests.picamera2_double import (
    IMX219_CAMERA_PROPERTIES,
    IMX219_SENSOR_MODES,
    Picamera2,
    lores_luma,
    lores_yuv420,
    picamera2_module,
)

HW = os.environ.get("ROBOT_HW_TESTS") == "1"
needs_hw = pytest.mark.skipif(not HW, reason="needs the robot's camera: set ROBOT_HW_TESTS=1 on the Pi")

SIZE = (320, 240)
#: the double runs at 40 Hz (the full-field IMX219 mode tops out at 41.85 Hz) to keep tests short
DOUBLE_FPS = 40.0
VIDEO_FPS = 40.0
VIDEO_FRAMES = 12
VIDEO_SOURCE_SIZE = (640, 480)
#: generous bound for "arrives": a busy 2-core machine can delay threads by tens of ms
ARRIVE_S = 2.0


def run(coro: Coroutine[Any, Any, Any], *, loop_factory: Callable[[], asyncio.AbstractEventLoop] | None = None):
    """Run ``coro`` on a new loop in asyncio's debug mode."""
    with asyncio.Runner(debug=True, loop_factory=loop_factory) as runner:
        return runner.run(coro)


class _AdvancingSelector(selectors.DefaultSelector):
    """A selector that, instead of sleeping until the next timer, moves the clock there."""

    def __init__(self, clock: VirtualTimeLoop) -> None:
        super().__init__()
        self._clock = clock

    def select(self, timeout: float | None = None):
        events = super().select(0)
        if events or timeout == 0:
            return events
        if timeout is None:  # no timer at all: only another thread can wake the loop
            return super().select(None)
        self._clock.advance(timeout)
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop on a virtual clock (looptime-style): idle time costs no wall time."""

    def __init__(self) -> None:
        self._virtual_now_s = 1000.0
        super().__init__(selector=_AdvancingSelector(self))

    def time(self) -> float:
        return self._virtual_now_s

    def advance(self, seconds: float) -> None:
        """Move the clock forward, as the simulation does to charge a task's compute time."""
        self._virtual_now_s += seconds


def test_virtual_time_loop_jumps_over_idle_time() -> None:
    async def body() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        start = loop.time()
        await asyncio.sleep(3600.0)
        return start, loop.time()

    wall = time.monotonic()
    start, end = run(body(), loop_factory=VirtualTimeLoop)
    assert end - start == pytest.approx(3600.0)
    assert time.monotonic() - wall < 1.0


# -- sources ----------------------------------------------------------------------------------


def source_image(index: int, size: tuple[int, int] = VIDEO_SOURCE_SIZE) -> np.ndarray:
    """Frame ``index`` of the test video: a coloured background and a square that moves."""
    width, height = size
    image = np.empty((height, width, 3), np.uint8)
    image[:] = ((40 + 15 * index) % 256, 90, (200 - 10 * index) % 256)
    x = (20 + 40 * index) % (width - width // 8)
    cv2.rectangle(image, (x, height // 3), (x + width // 8, height // 3 + height // 8), (255, 255, 255), -1)
    return image


def write_video(path: Path, frames: int = VIDEO_FRAMES, fps: float = VIDEO_FPS, size=VIDEO_SOURCE_SIZE) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, size)
    assert writer.isOpened(), "OpenCV cannot write MJPG .avi here"
    for index in range(frames):
        writer.write(source_image(index, size))
    writer.release()
    return path


@pytest.fixture
def video_path(tmp_path: Path) -> Path:
    return write_video(tmp_path / "replay.avi")


# -- the contract: what any camera must do ------------------------------------------------------

MakeCamera = Callable[[], Camera]


@pytest.fixture(params=["picamera2-double", "video-file", pytest.param("picamera2-real", marks=needs_hw)])
def camera_kind(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def make_camera(camera_kind: str, tmp_path: Path):
    made: list[Camera] = []

    def make() -> Camera:
        if camera_kind == "picamera2-double":
            camera: Camera = Picamera2Camera(picam2=Picamera2(), size=SIZE, fps=DOUBLE_FPS)
        elif camera_kind == "video-file":
            path = tmp_path / "contract.avi"
            if not path.exists():
                write_video(path)
            camera = VideoFileCamera(path, size=SIZE, loop_video=True)
        else:
            camera = Picamera2Camera(size=SIZE, fps=30.0)
        made.append(camera)
        return camera

    yield make
    for camera in made:
        camera.close()


async def collect(camera: Camera, count: int) -> list:
    frames = []
    seq = 0
    for _ in range(count):
        frame = await camera.wait_frame(seq, ARRIVE_S)
        assert frame is not None, f"no frame within {ARRIVE_S} s after seq {seq}"
        frames.append(frame)
        seq = frame.seq
    return frames


async def check_is_a_camera(make: MakeCamera) -> None:
    camera = make()
    assert isinstance(camera, Camera)
    assert camera.size == SIZE
    assert 0.0 < camera.frame_period_s < 1.0
    assert camera.latest() is None


async def check_frames_arrive_in_order(make: MakeCamera) -> None:
    camera = make()
    camera.start()
    frames = await collect(camera, 6)
    seqs = [f.seq for f in frames]
    times = [f.t for f in frames]
    assert seqs == sorted(set(seqs)) and seqs[0] >= 1
    assert all(b > a for a, b in zip(times, times[1:], strict=False))
    for frame in frames:
        assert frame.bgr.shape == (240, 320, 3) and frame.bgr.dtype == np.uint8
        assert frame.gray.shape == (240, 320) and frame.gray.dtype == np.uint8
        assert frame.size == SIZE
        assert not frame.bgr.flags.writeable and not frame.gray.flags.writeable
    # frames are stamped on the loop's clock and are not from the future
    now = asyncio.get_running_loop().time()
    assert frames[-1].t <= now + 1e-6
    assert now - frames[-1].t < ARRIVE_S


async def check_wait_frame_newer_or_none(make: MakeCamera) -> None:
    camera = make()
    loop = asyncio.get_running_loop()
    start = loop.time()
    assert await camera.wait_frame(0, 0.05) is None  # not started: nothing comes
    assert loop.time() - start >= 0.05 - 1e-3
    camera.start()
    first = await camera.wait_frame(0, ARRIVE_S)
    assert first is not None
    newer = await camera.wait_frame(first.seq, ARRIVE_S)
    assert newer is not None and newer.seq > first.seq and newer.t > first.t
    # the latest frame is returned at once when it is already newer than asked
    assert await camera.wait_frame(newer.seq - 1, 0.0) is camera.latest()
    # a frame that will not come in time gives None after the timeout
    start = loop.time()
    assert await camera.wait_frame(newer.seq + 10_000, 0.1) is None
    assert loop.time() - start >= 0.1 - 1e-3
    with pytest.raises(DriverConfigError, match="timeout_s"):
        await camera.wait_frame(0, -1.0)


async def check_latest_never_blocks(make: MakeCamera) -> None:
    camera = make()
    camera.start()
    frames = await collect(camera, 2)
    start = time.perf_counter()
    for _ in range(1000):
        latest = camera.latest()
    assert (time.perf_counter() - start) / 1000 < 1e-4
    assert latest is not None and latest.seq >= frames[-1].seq


async def check_close(make: MakeCamera) -> None:
    camera = make()
    camera.start()
    await collect(camera, 1)
    waiter = asyncio.ensure_future(camera.wait_frame(10**9, 30.0))
    await asyncio.sleep(0)
    loop = asyncio.get_running_loop()
    start = loop.time()
    camera.close()
    assert await waiter is None  # close wakes waiters instead of leaving them for 30 s
    assert loop.time() - start < 1.0
    camera.close()  # safe twice
    with pytest.raises(DriverClosed):
        await camera.wait_frame(0, 0.1)
    with pytest.raises(DriverClosed):
        camera.start()


async def check_context_manager(make: MakeCamera) -> None:
    with make() as camera:
        camera.start()
        await collect(camera, 1)
    with pytest.raises(DriverClosed):
        camera.start()


CONTRACT = [
    check_is_a_camera,
    check_frames_arrive_in_order,
    check_wait_frame_newer_or_none,
    check_latest_never_blocks,
    check_close,
    check_context_manager,
]


@pytest.mark.parametrize("check", CONTRACT, ids=lambda check: check.__name__.removeprefix("check_"))
def test_camera_contract(make_camera: MakeCamera, check) -> None:
    run(check(make_camera))


# -- Picamera2Camera on the double ----------------------------------------------------------


@pytest.fixture
def double() -> Picamera2:
    return Picamera2()


def start_and_collect(camera: Picamera2Camera, count: int) -> list:
    async def body():
        camera.start()
        return await collect(camera, count)

    return run(body())


def test_configures_full_field_mode_with_yuv_lores(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=30.0)
    asked = double.configured[-1]
    assert asked["sensor"] == {"output_size": (1640, 1232), "bit_depth": 10}
    assert asked["lores"]["size"] == SIZE and asked["lores"]["format"] == "YUV420"
    assert asked["main"]["format"] == "YUV420"
    assert asked["main"]["size"][0] >= SIZE[0] and asked["main"]["size"][1] >= SIZE[1]
    assert asked["controls"]["FrameDurationLimits"] == (33333, 33333)
    assert asked["buffer_count"] <= 4
    assert camera.sensor_mode["size"] == (1640, 1232)
    assert camera.sensor_mode["crop_limits"] == (0, 0, 3280, 2464)
    assert camera.frame_period_s == pytest.approx(0.033333)
    camera.close()
    assert double.close_calls >= 1 and not double.is_open


def test_missing_full_field_mode_is_refused_naming_it() -> None:
    modes = [m for m in IMX219_SENSOR_MODES if m["size"] != (1640, 1232)]
    double = Picamera2(sensor_modes=modes)
    with pytest.raises(CameraError, match="1640x1232 10-bit") as excinfo:
        Picamera2Camera(picam2=double, size=SIZE)
    assert "3280x2464" in str(excinfo.value)  # it says what the full field is
    assert not double.is_open  # the constructor closed what it was given


def test_cropping_mode_is_refused_naming_mode_and_crop() -> None:
    double = Picamera2()
    with pytest.raises(CameraError, match=r"640x480 10-bit .* crops the sensor to 1280x960"):
        Picamera2Camera(picam2=double, size=SIZE, sensor_size=(640, 480))
    assert not double.is_open


def test_mode_picamera2_substitutes_is_checked_after_configure() -> None:
    # the full-field mode is listed, but the camera answers configure() with a cropping one
    class SubstitutingDouble(Picamera2):
        def _choose_mode(self, output_size, bit_depth):
            return next(m for m in self.sensor_modes if m["size"] == (1920, 1080) and m["bit_depth"] == 10)

    double = SubstitutingDouble()
    with pytest.raises(CameraError, match=r"configured sensor mode 1920x1080 10-bit"):
        Picamera2Camera(picam2=double, size=SIZE)
    assert not double.is_open


def test_full_field_reference_is_the_active_area_not_the_native_size() -> None:
    # the IMX219 reports a 3296x2480 native array around a 3280x2464 active area
    assert active_array_size(IMX219_CAMERA_PROPERTIES, list(IMX219_SENSOR_MODES)) == (3280, 2464)
    assert active_array_size({"PixelArraySize": (1456, 1088)}, []) == (1456, 1088)
    with pytest.raises(CameraError, match="PixelArrayActiveAreas"):
        active_array_size({}, [])


@pytest.mark.parametrize(
    ("kwargs", "parameter"),
    [
        ({"size": (321, 240)}, "size"),
        ({"size": (320,)}, "size"),
        ({"fps": 0}, "fps"),
        ({"fps": float("nan")}, "fps"),
        ({"fps": 60.0}, "fps"),  # above the full-field mode's 41.85 Hz
        ({"sensor_size": (1640, -2)}, "sensor_size"),
        ({"camera_num": -1}, "camera_num"),
    ],
)
def test_bad_parameters_are_named(kwargs: dict, parameter: str) -> None:
    double = Picamera2()
    with pytest.raises(DriverConfigError, match=f"`{parameter}` must be") as excinfo:
        Picamera2Camera(picam2=double, **kwargs)
    assert excinfo.value.parameter == parameter
    assert not double.is_open  # the camera handed over is closed


def test_fps_error_names_the_mode_limit() -> None:
    with pytest.raises(DriverConfigError, match=r"\(0, 41.85\] for sensor mode 1640x1232"):
        Picamera2Camera(picam2=Picamera2(), fps=60.0)


def test_sensor_timestamp_becomes_t(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)
    frames = start_and_collect(camera, 5)
    camera.close()
    by_index = {request.index: request for request in double.handed_out}
    stamps = sorted(request.timestamp_ns for request in by_index.values())
    for frame in frames:
        assert any(frame.t == ns / 1e9 for ns in stamps)
        # the luma is the picture the sensor took for that timestamp, padding-free
        request = next(r for r in double.handed_out if r.timestamp_ns / 1e9 == frame.t)
        np.testing.assert_array_equal(frame.gray, lores_luma(request.index, SIZE))
    # SensorTimestamp is on the monotonic clock, the same clock as the loop's
    assert abs(time.monotonic() - frames[-1].t) < ARRIVE_S


def test_stride_padding_is_cut_from_every_plane() -> None:
    double = Picamera2(lores_stride_pad=64)
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)
    frames = start_and_collect(camera, 3)
    camera.close()
    assert double.camera_config["lores"]["stride"] == SIZE[0] + 64
    for frame in frames:
        request = next(r for r in double.handed_out if r.timestamp_ns / 1e9 == frame.t)
        # the same picture as from a stream without padding, colour planes included
        packed = lores_yuv420(request.index, SIZE)
        np.testing.assert_array_equal(frame.gray, lores_luma(request.index, SIZE))
        np.testing.assert_array_equal(frame.bgr, cv2.cvtColor(packed, cv2.COLOR_YUV2BGR_I420))


def test_yuv420_without_padding_matches_a_packed_image() -> None:
    size = (6, 4)
    packed = np.arange(36, dtype=np.uint8).reshape(6, 6)  # Y 4x6, U 2x3, V 2x3
    stride = 10
    flat = np.full(stride * 6, 0xEE, np.uint8)
    flat[: 4 * stride].reshape(4, stride)[:, :6] = packed[:4]
    chroma = packed[4:].reshape(-1)
    flat[40:50].reshape(2, 5)[:, :3] = chroma[:6].reshape(2, 3)
    flat[50:60].reshape(2, 5)[:, :3] = chroma[6:].reshape(2, 3)
    padded = flat.reshape(6, stride)
    np.testing.assert_array_equal(yuv420_without_padding(padded, size), packed)
    assert yuv420_without_padding(packed, size) is packed


def test_every_request_is_released(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)
    start_and_collect(camera, 8)
    camera.close()
    assert len(double.handed_out) >= 8
    assert double.unreleased() == []
    assert all(request.release_count == 1 for request in double.handed_out)
    assert double.frames_lost_no_buffer == 0


def test_request_is_released_when_make_array_raises(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)
    double.fail_make_array(2)
    frames = start_and_collect(camera, 4)  # the chain goes on after the failures
    camera.close()
    assert camera.capture_errors == 2
    assert [f.seq for f in frames] == [1, 2, 3, 4]
    def names(request) -> list[str]:
        return [name for name, _ in request.calls]

    failed = [r for r in double.handed_out if "get_metadata" not in names(r)]
    assert len(failed) == 2
    assert all(names(r) == ["make_array", "release"] for r in failed)
    assert all(r.release_count == 1 for r in double.handed_out)
    assert double.unreleased() == []


def test_persistent_failure_faults_the_camera_and_stops_the_chain(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)
    double.fail_make_array(100)

    async def body():
        camera.start()
        with pytest.raises(CameraError, match=f"{MAX_CONSECUTIVE_ERRORS} camera requests in a row failed"):
            while True:
                await camera.wait_frame(0, ARRIVE_S)
        calls = double.capture_request_calls
        await asyncio.sleep(5 / DOUBLE_FPS)
        assert double.capture_request_calls == calls  # nothing more is asked for

    run(body())
    assert camera.fault is not None and camera.capture_errors == MAX_CONSECUTIVE_ERRORS
    assert camera.latest() is None
    camera.close()
    assert double.unreleased() == []


def test_signal_runs_on_picamera2_thread_and_everything_else_on_the_loop(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)
    loop_threads: set[int] = set()

    async def body():
        loop_threads.add(threading.get_ident())
        camera.start()
        return await collect(camera, 5)

    run(body())
    camera.close()
    assert double.signal_threads == {double.camera_thread_ident}
    assert double.camera_thread_ident not in loop_threads
    calls = double.calls_on_requests()
    assert {name for name, _ in calls} == {"make_array", "get_metadata", "release"}
    assert {thread for _, thread in calls} == loop_threads


def test_on_job_runs_on_the_loop_thread(double: Picamera2, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[tuple[int, bool]] = []
    original = Picamera2Camera._on_job

    def spy(self, picam2, job):
        seen.append((threading.get_ident(), asyncio.get_running_loop() is not None))
        original(self, picam2, job)

    monkeypatch.setattr(Picamera2Camera, "_on_job", spy)
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)

    async def body():
        camera.start()
        await collect(camera, 3)
        return threading.get_ident()

    loop_thread = run(body())
    camera.close()
    assert seen and all(thread == loop_thread and in_loop for thread, in_loop in seen)


def test_close_stops_the_chain(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)

    async def body():
        camera.start()
        await collect(camera, 3)
        camera.close()
        calls = double.capture_request_calls
        await asyncio.sleep(5 / DOUBLE_FPS)
        assert double.capture_request_calls == calls

    run(body())
    assert double.stop_calls >= 1 and not double.is_open and not double.started
    assert double.unreleased() == []


def test_close_does_not_hang_on_a_stalled_camera(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)

    async def body():
        camera.start()
        await collect(camera, 2)
        double.stall()  # a capture job now waits for a frame that never comes
        await asyncio.sleep(3 / DOUBLE_FPS)
        start = time.monotonic()
        camera.close()
        return time.monotonic() - start

    assert run(body()) < 1.0
    assert double.cancelled_jobs >= 1 and not double.is_open


def test_dropped_frames_are_counted_and_warned(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)

    async def body():
        camera.start()
        frames = await collect(camera, 2)
        double.skip_frames(3)
        with pytest.warns(DroppedFrame) as record:
            while camera.frames_dropped < 3:
                frame = await camera.wait_frame(frames[-1].seq, ARRIVE_S)
                assert frame is not None
                frames.append(frame)
        return frames, [str(w.message) for w in record]

    frames, messages = run(body())
    camera.close()
    # a loaded machine may make the double lose a frame of its own as well; the three
    # skipped ones show up as one gap of four periods
    assert any("dropped 3 frame(s)" in message for message in messages)
    assert camera.frames_dropped >= 3
    gaps = np.diff([f.t for f in frames])
    assert any(gap == pytest.approx(4 / DOUBLE_FPS, abs=1e-6) for gap in gaps)


def test_frames_dropped_between() -> None:
    period = 1 / 30
    assert frames_dropped_between(0.0, period, period) == 0
    assert frames_dropped_between(0.0, 1.4 * period, period) == 0
    assert frames_dropped_between(0.0, 2 * period, period) == 1
    assert frames_dropped_between(0.0, 1.6 * period, period) == 1
    assert frames_dropped_between(0.0, 5 * period, period) == 4


def test_request_finished_after_the_loop_closed_is_released(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)
    start_and_collect(camera, 2)  # the loop closes with a capture job still queued
    deadline = time.monotonic() + ARRIVE_S
    while double.capture_request_calls > len(double.handed_out):  # until that job has its request
        assert time.monotonic() < deadline, "the queued capture job never finished"
        time.sleep(0.005)
    time.sleep(0.05)
    # picamera2's thread could not hand it to the closed loop: it released it there, or
    # left it for close(), which works outside any loop
    camera.close()
    assert double.unreleased() == [] and not double.is_open
    assert all(request.release_count == 1 for request in double.handed_out)


def test_start_outside_a_running_loop_is_refused(double: Picamera2) -> None:
    camera = Picamera2Camera(picam2=double, size=SIZE, fps=DOUBLE_FPS)
    with pytest.raises(RuntimeError, match="no running event loop"):
        camera.start()
    camera.close()


def test_picamera2_missing_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "picamera2", None)  # makes `import picamera2` fail
    with pytest.raises(CameraUnavailable, match="python3-picamera2") as excinfo:
        Picamera2Camera()
    assert "--system-site-packages" in str(excinfo.value)


def test_picamera2_is_imported_lazily_and_opened_with_camera_num(monkeypatch: pytest.MonkeyPatch) -> None:
    module = picamera2_module()
    monkeypatch.setitem(sys.modules, "picamera2", module)
    camera = Picamera2Camera(camera_num=1)
    (opened,) = module.instances
    assert opened.camera_idx == 1 and opened.configured
    camera.close()
    assert not opened.is_open


def test_camera_that_cannot_open_is_unavailable_naming_camera_num(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "picamera2", picamera2_module(fail_open=True))
    with pytest.raises(CameraUnavailable, match="`camera_num` 0"):
        Picamera2Camera()


def test_drivers_import_without_picamera2() -> None:
    code = "import sys, drivers.camera; assert 'picamera2' not in sys.modules and 'libcamera' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[2], timeout=60)


# -- VideoFileCamera ---------------------------------------------------------------------------


def test_replay_runs_at_the_file_rate_on_a_virtual_clock(tmp_path: Path) -> None:
    path = write_video(tmp_path / "long.avi", frames=120, fps=25.0)
    camera = VideoFileCamera(path, size=SIZE)
    assert camera.fps == pytest.approx(25.0)

    async def body():
        start = asyncio.get_running_loop().time()
        camera.start()
        frames = []
        while not camera.finished:
            frame = await camera.wait_frame(frames[-1].seq if frames else 0, 1.0)
            if frame is not None:
                frames.append(frame)
        return start, frames

    wall = time.monotonic()
    start, frames = run(body(), loop_factory=VirtualTimeLoop)
    assert time.monotonic() - wall < 5.0  # 4.8 s of video, mostly decode time here
    camera.close()
    assert [f.seq for f in frames] == list(range(1, 121))
    times = np.array([f.t for f in frames])
    np.testing.assert_allclose(times - start, np.arange(120) / 25.0, atol=1e-9)
    assert camera.frames_delivered == 120 and camera.frames_dropped == 0


def test_replay_fps_overrides_the_file_rate(video_path: Path) -> None:
    camera = VideoFileCamera(video_path, size=SIZE, fps=10.0)

    async def body():
        camera.start()
        return await collect(camera, 3)

    frames = run(body(), loop_factory=VirtualTimeLoop)
    camera.close()
    np.testing.assert_allclose(np.diff([f.t for f in frames]), 0.1, atol=1e-9)
    assert camera.frame_period_s == pytest.approx(0.1)


def test_replay_frames_are_the_file_resized_through_i420(video_path: Path) -> None:
    camera = VideoFileCamera(video_path, size=SIZE)

    async def body():
        camera.start()
        return await collect(camera, 3)

    frames = run(body(), loop_factory=VirtualTimeLoop)
    camera.close()
    for index, frame in enumerate(frames):
        expected = cv2.resize(source_image(index), SIZE, interpolation=cv2.INTER_AREA)
        # MJPG and the I420 round trip are lossy; the picture must still match closely
        error = np.abs(frame.bgr.astype(int) - expected.astype(int))
        assert error.mean() < 6.0, f"frame {index}: mean error {error.mean():.1f}"
        assert abs(int(frame.gray.mean()) - int(cv2.cvtColor(expected, cv2.COLOR_BGR2GRAY).mean())) < 6


def test_replay_stops_at_the_end(video_path: Path) -> None:
    camera = VideoFileCamera(video_path, size=SIZE)

    async def body():
        camera.start()
        await asyncio.sleep(10 * VIDEO_FRAMES / VIDEO_FPS)
        last = camera.latest()
        assert await camera.wait_frame(last.seq, 1.0) is None
        return last

    last = run(body(), loop_factory=VirtualTimeLoop)
    assert camera.finished and last.seq == VIDEO_FRAMES
    camera.close()


def test_replay_loops_with_loop_video(video_path: Path) -> None:
    camera = VideoFileCamera(video_path, size=SIZE, loop_video=True)

    async def body():
        camera.start()
        return await collect(camera, 2 * VIDEO_FRAMES + 2)

    frames = run(body(), loop_factory=VirtualTimeLoop)
    camera.close()
    assert not camera.finished and camera.loops == 2
    assert [f.seq for f in frames] == list(range(1, 2 * VIDEO_FRAMES + 3))
    assert all(b.t > a.t for a, b in zip(frames, frames[1:], strict=False))
    # the second pass shows the same pictures as the first
    np.testing.assert_array_equal(frames[VIDEO_FRAMES + 1].gray, frames[1].gray)


def test_replay_skips_frames_when_the_loop_is_late(video_path: Path) -> None:
    camera = VideoFileCamera(video_path, size=SIZE)
    period = 1 / VIDEO_FPS

    async def body():
        loop = asyncio.get_running_loop()
        camera.start()
        first = await camera.wait_frame(0, 1.0)
        loop.advance(3.5 * period)  # a task held the loop for 3.5 periods (charged compute)
        with pytest.warns(DroppedFrame, match="dropped 2 frame"):
            late = await camera.wait_frame(first.seq, 1.0)
        after = await camera.wait_frame(late.seq, 1.0)
        return first, late, after

    first, late, after = run(body(), loop_factory=VirtualTimeLoop)
    camera.close()
    assert camera.frames_dropped == 2
    # like a sensor, the late tick shows the frame of the current slot (file frame 3), and
    # the next one is back on the grid
    assert late.t == pytest.approx(first.t + 3.5 * period)
    assert after.t == pytest.approx(first.t + 4 * period)
    assert (first.seq, late.seq, after.seq) == (1, 2, 3)
    for frame, index in ((late, 3), (after, 4)):
        expected = cv2.resize(source_image(index), SIZE, interpolation=cv2.INTER_AREA)
        assert np.abs(frame.bgr.astype(int) - expected.astype(int)).mean() < 6.0


def test_replay_of_a_folder_of_numbered_images(tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    for index in (1, 2, 10):  # numeric order, not text order
        cv2.imwrite(str(folder / f"frame_{index}.png"), source_image(index, SIZE))
    (folder / "notes.txt").write_text("not an image")
    camera = VideoFileCamera(folder, size=SIZE, fps=5.0)

    async def body():
        camera.start()
        frames = await collect(camera, 3)
        await asyncio.sleep(1.0)
        return frames

    frames = run(body(), loop_factory=VirtualTimeLoop)
    camera.close()
    assert camera.finished
    for frame, index in zip(frames, (1, 2, 10), strict=True):
        assert np.abs(frame.bgr.astype(int) - source_image(index, SIZE).astype(int)).mean() < 3.0
    np.testing.assert_allclose(np.diff([f.t for f in frames]), 0.2, atol=1e-9)


def test_replay_folder_default_rate(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "0001.png"), source_image(0, SIZE))
    camera = VideoFileCamera(tmp_path, size=SIZE)
    assert camera.fps == 30.0
    camera.close()


@pytest.mark.parametrize("content", [None, b"this is not a video" * 50, b""])
def test_unreadable_file_names_the_path(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / "broken.avi"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(CameraError, match="broken.avi"):
        VideoFileCamera(path)


def test_folder_without_images_and_unreadable_image_name_the_path(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="folder without images"):
        VideoFileCamera(tmp_path)
    (tmp_path / "0001.png").write_bytes(b"not a png")
    with pytest.raises(CameraError, match="0001.png"):
        VideoFileCamera(tmp_path)


@pytest.mark.parametrize(
    ("kwargs", "parameter"),
    [({"size": (320, 241)}, "size"), ({"fps": -1.0}, "fps"), ({"loop_video": "yes"}, "loop_video")],
)
def test_replay_bad_parameters_are_named(video_path: Path, kwargs: dict, parameter: str) -> None:
    with pytest.raises(DriverConfigError, match=f"`{parameter}` must be"):
        VideoFileCamera(video_path, **kwargs)


def test_replay_close_cancels_its_timer(video_path: Path) -> None:
    camera = VideoFileCamera(video_path, size=SIZE)

    async def body():
        camera.start()
        await collect(camera, 2)
        camera.close()
        await asyncio.sleep(1.0)
        return camera.frames_delivered

    assert run(body(), loop_factory=VirtualTimeLoop) == 2


def test_replay_frames_match_the_pi_conversion(video_path: Path) -> None:
    """The replay builds frames exactly as the Pi path does from an I420 array."""
    capture = cv2.VideoCapture(str(video_path))
    ok, bgr = capture.read()
    capture.release()
    assert ok
    camera = VideoFileCamera(video_path, size=SIZE)

    async def body():
        camera.start()
        return await camera.wait_frame(0, 1.0)

    frame = run(body(), loop_factory=VirtualTimeLoop)
    camera.close()
    reference = frame_from_yuv420(frame.t, frame.seq, i420_from_bgr(bgr, SIZE), SIZE)
    np.testing.assert_array_equal(frame.bgr, reference.bgr)
    np.testing.assert_array_equal(frame.gray, reference.gray)


# -- the real camera -------------------------------------------------------------------------


@needs_hw
def test_real_camera_is_full_field_on_the_monotonic_clock() -> None:
    camera = Picamera2Camera(size=SIZE, fps=30.0)
    try:
        assert camera.sensor_mode["size"] == (1640, 1232)
        crop = camera.sensor_mode["crop_limits"]
        assert crop[0] == 0 and crop[1] == 0

        async def body():
            camera.start()
            frames = await collect(camera, 30)
            return frames, asyncio.get_running_loop().time()

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DroppedFrame)  # the first frames may come unevenly
            frames, now = run(body())
        # SensorTimestamp is CLOCK_MONOTONIC: a frame is a few periods old at most
        assert 0.0 <= now - frames[-1].t < 0.2
        periods = np.diff([f.t for f in frames[5:]])
        assert np.median(periods) == pytest.approx(1 / 30, rel=0.05)
    finally:
        camera.close()
