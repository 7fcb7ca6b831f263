"""The picamera2 camera driver's own behaviour, on the picamera2 test double and the real camera.

What every camera must do is checked in ``test_camera.py`` (this driver on the double is
its ``picamera2-double`` backend, on the robot its ``picamera2-real`` one). Here: the
full-field sensor mode, SensorTimestamp, stride padding, request release, the request chain's
threads, faults, dropped frames and the lazy import. ``tests/picamera2_double.py`` completes
frames on a thread of its own like libcamera; everything runs on a real-time loop in
asyncio's debug mode, which also rejects non-thread-safe loop calls from other threads.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import (
    MAX_CONSECUTIVE_ERRORS,
    Picamera2Camera,
    active_array_size,
    frames_dropped_between,
    yuv420_without_padding,
)
from drivers.errors import (
    CameraError,
    CameraUnavailable,
    DriverConfigError,
    DroppedFrame,
)
from tests.contract.support import run
from tests.contract.test_camera import ARRIVE_S, DOUBLE_FPS, SIZE, collect
from tests.picamera2_double import (
    IMX219_CAMERA_PROPERTIES,
    IMX219_SENSOR_MODES,
    Picamera2,
    lores_luma,
    lores_yuv420,
    picamera2_module,
)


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


# -- the real camera -------------------------------------------------------------------------


@pytest.mark.hw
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
