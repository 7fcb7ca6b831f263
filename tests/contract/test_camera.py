"""The Camera contract: what every :class:`drivers.base.Camera` must do, run on each backend.

Backends (``camera_kind``):

``picamera2-double``
    :class:`~drivers.camera.Picamera2Camera` on the picamera2 test double
    (``tests/picamera2_double.py``), whose camera completes frames on a thread of its own
    like libcamera; real time.
``video-file``
    :class:`~drivers.camera.VideoFileCamera` replaying a short video written here with
    ``cv2.VideoWriter``; real time.
``sim``
    :class:`~drivers.sim.fakes.SimCamera` rendering a :class:`~drivers.sim.engine.SimWorld`
    room, on the simulation's virtual-time loop.
``picamera2-real`` (``hw``: only with ``ROBOT_HW_TESTS=1`` on the robot)
    :class:`~drivers.camera.Picamera2Camera` on the real camera (gpiozero's
    ``test_real_pins.py`` pattern).

Every check is a coroutine run on a fresh loop in asyncio's debug mode, which also rejects
non-thread-safe loop calls from other threads (:func:`tests.contract.support.run`). Each
driver's own behaviour is tested in ``test_camera_picamera2.py`` and ``test_camera_video.py``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.base import Camera
from drivers.camera import Picamera2Camera, VideoFileCamera
from drivers.errors import DriverClosed, DriverConfigError
from drivers.sim.engine import SimWorld
from drivers.sim.fakes import SimCamera, SimFaults
from tests.contract.support import run, sim_world
from tests.picamera2_double import Picamera2

SIZE = (320, 240)
#: the double runs at 40 Hz (the full-field IMX219 mode tops out at 41.85 Hz) to keep tests short
DOUBLE_FPS = 40.0
VIDEO_FPS = 40.0
VIDEO_FRAMES = 12
VIDEO_SOURCE_SIZE = (640, 480)
#: generous bound for "arrives": a busy 2-core machine can delay threads by tens of ms
ARRIVE_S = 2.0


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


async def collect(camera: Camera, count: int) -> list:
    frames = []
    seq = 0
    for _ in range(count):
        frame = await camera.wait_frame(seq, ARRIVE_S)
        assert frame is not None, f"no frame within {ARRIVE_S} s after seq {seq}"
        frames.append(frame)
        seq = frame.seq
    return frames


# -- the contract: what any camera must do ------------------------------------------------------

MakeCamera = Callable[[], Camera]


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
    # a frame that will not come in time gives None after the timeout, even while other
    # frames arrive meanwhile
    start = loop.time()
    assert await camera.wait_frame(newer.seq + 10_000, 0.25) is None
    assert loop.time() - start >= 0.25 - 1e-3
    assert camera.latest().seq > newer.seq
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


# -- the backends ------------------------------------------------------------------------------

#: backends whose checks run on the simulation's virtual-time loop
VIRTUAL_KINDS = {"sim"}


@pytest.fixture(params=["picamera2-double", "video-file", "sim", pytest.param("picamera2-real", marks=pytest.mark.hw)])
def camera_kind(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def make_camera(camera_kind: str, tmp_path: Path):
    made: list[Camera] = []
    worlds: list[SimWorld] = []

    def make() -> Camera:
        if camera_kind == "picamera2-double":
            camera: Camera = Picamera2Camera(picam2=Picamera2(), size=SIZE, fps=DOUBLE_FPS)
        elif camera_kind == "video-file":
            path = tmp_path / "contract.avi"
            if not path.exists():
                write_video(path)
            camera = VideoFileCamera(path, size=SIZE, loop_video=True)
        elif camera_kind == "sim":
            worlds.append(sim_world(render=True))
            camera = SimCamera(worlds[-1], SimFaults(), seed=len(worlds))
        else:
            camera = Picamera2Camera(size=SIZE, fps=30.0)
        made.append(camera)
        return camera

    yield make
    for camera in made:
        camera.close()
    for world in worlds:
        world.close()


@pytest.mark.parametrize("check", CONTRACT, ids=lambda check: check.__name__.removeprefix("check_"))
def test_camera_contract(camera_kind: str, make_camera: MakeCamera, check) -> None:
    run(check(make_camera), virtual=camera_kind in VIRTUAL_KINDS)
