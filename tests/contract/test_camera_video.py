"""The video-replay camera driver's own behaviour, on the simulation's virtual-time loop.

What every camera must do is checked in ``test_camera.py`` (this driver is its
``video-file`` backend). These timing tests run on :func:`robot.clock.new_virtual_loop`,
whose clock jumps to the next timer when nothing is ready and is moved on by
:meth:`robot.clock.VirtualClock.busy` to charge a task's compute time, as in the simulation.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import VideoFileCamera, i420_from_bgr
from drivers.errors import CameraError, DriverConfigError, DroppedFrame
from drivers.yuv import frame_from_yuv420
from robot.clock import virtual_clock_of
from tests.contract.support import run
from tests.contract.test_camera import (
    SIZE,
    VIDEO_FPS,
    VIDEO_FRAMES,
    collect,
    source_image,
    write_video,
)


@pytest.fixture
def video_path(tmp_path: Path) -> Path:
    return write_video(tmp_path / "replay.avi")


def test_the_virtual_loop_jumps_over_idle_time() -> None:
    async def body() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        start = loop.time()
        await asyncio.sleep(20.0)
        return start, loop.time()

    wall = time.monotonic()
    start, end = run(body(), virtual=True)
    assert end - start == pytest.approx(20.0)
    assert time.monotonic() - wall < 1.0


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
    start, frames = run(body(), virtual=True)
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

    frames = run(body(), virtual=True)
    camera.close()
    np.testing.assert_allclose(np.diff([f.t for f in frames]), 0.1, atol=1e-9)
    assert camera.frame_period_s == pytest.approx(0.1)


def test_replay_frames_are_the_file_resized_through_i420(video_path: Path) -> None:
    camera = VideoFileCamera(video_path, size=SIZE)

    async def body():
        camera.start()
        return await collect(camera, 3)

    frames = run(body(), virtual=True)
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

    last = run(body(), virtual=True)
    assert camera.finished and last.seq == VIDEO_FRAMES
    camera.close()


def test_replay_loops_with_loop_video(video_path: Path) -> None:
    camera = VideoFileCamera(video_path, size=SIZE, loop_video=True)

    async def body():
        camera.start()
        return await collect(camera, 2 * VIDEO_FRAMES + 2)

    frames = run(body(), virtual=True)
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
        virtual_clock_of(loop).busy(3.5 * period)  # a task held the loop for 3.5 periods (charged compute)
        with pytest.warns(DroppedFrame, match="dropped 2 frame"):
            late = await camera.wait_frame(first.seq, 1.0)
        after = await camera.wait_frame(late.seq, 1.0)
        return first, late, after

    first, late, after = run(body(), virtual=True)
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

    frames = run(body(), virtual=True)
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

    assert run(body(), virtual=True) == 2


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

    frame = run(body(), virtual=True)
    camera.close()
    reference = frame_from_yuv420(frame.t, frame.seq, i420_from_bgr(bgr, SIZE), SIZE)
    np.testing.assert_array_equal(frame.bgr, reference.bgr)
    np.testing.assert_array_equal(frame.gray, reference.gray)
