"""Who owns the robot's hardware, and the drivers the config asks for.

One process owns the camera, the sonar and the motors: the service (``robot run``) or, when no
service runs, a standalone ``robot drive`` / ``robot teleop`` / ``robot calibrate motors``.
Ownership is an exclusive ``flock`` on ``[service] lock_path``; the lock file holds a line
naming the holder, which a refused process prints. The kernel drops the lock when its holder
exits, however it exits, so a crashed holder never leaves a stale lock behind.

:func:`open_drivers` builds the drivers named in ``[drivers]`` (the real ones, or their
simulated twins on a MuJoCo world running on the loop's real clock).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robot.config import Config
from robot.errors import UsageError


class HardwareBusy(UsageError):
    """Another process holds the hardware lock; the message names it (exit status 2)."""


def _holder_text(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "an unknown process"
    since = info.get("since")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(since)) if isinstance(since, int | float) else "?"
    return f"{info.get('purpose', '?')} (pid {info.get('pid', '?')}, user {info.get('user', '?')}, since {when})"


@contextlib.contextmanager
def hardware_lock(path: str | Path, purpose: str) -> Iterator[Path]:
    """Hold the exclusive hardware lock at ``path`` for the ``with`` block.

    Raises :class:`HardwareBusy` naming the holder when another process has it, and
    :class:`UsageError` naming the path when it cannot be created."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o664)
    except OSError as exc:
        raise UsageError(
            f"cannot open the hardware lock {path}: {exc.strerror}; set `[service] lock_path` to a writable path"
        ) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                raise
            raise HardwareBusy(f"the robot's hardware is in use by {_holder_text(path)} (lock {path})") from None
        info = {
            "purpose": purpose,
            "pid": os.getpid(),
            "user": _user_name(),
            "since": time.time(),
            "argv": sys.argv[:6],
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        try:
            yield path
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the flock


def _user_name() -> str:
    import pwd

    try:
        return pwd.getpwuid(os.getuid()).pw_name
    except KeyError:
        return str(os.getuid())


@dataclass
class Drivers:
    camera: Any
    sonar: Any
    motors: Any
    #: the simulated world when any driver is a sim twin (for status and ground truth)
    world: Any = None


def open_drivers(cfg: Config, stack: contextlib.ExitStack, *, seed: int = 0) -> Drivers:
    """Open the drivers ``cfg.drivers`` names; each is closed by ``stack`` (motors last opened,
    first closed, so they stop before anything else is released). Must be called from inside the
    running event loop (the serial driver attaches its reader to it)."""
    d = cfg.drivers
    r = cfg.robot
    size = (r.camera_width_px, r.camera_height_px)
    world = None
    faults = None
    if "sim" in (d.camera, d.sonar, d.motors):
        from drivers.sim.engine import SimWorld
        from drivers.sim.fakes import SimFaults
        from drivers.sim.world import WorldError, load_world
        from robot.sim import body_from_config

        try:
            spec = load_world(cfg.service.sim_world)
        except WorldError as exc:
            raise UsageError(f"`[service] sim_world`: {exc}") from None
        # a world on the loop's real clock: sim time is tied to loop time at the first event
        world = stack.enter_context(SimWorld(spec, body_from_config(cfg), seed=seed, loop_offset_s=None))
        faults = SimFaults()

    if d.camera == "sim":
        from drivers.sim.fakes import SimCamera

        camera = SimCamera(world, faults, seed=seed * 4 + 1)
    elif d.camera == "video":
        from drivers.camera import VideoFileCamera

        if not d.video_path:
            raise UsageError("`[drivers] camera = \"video\"` needs `[drivers] video_path`")
        camera = VideoFileCamera(d.video_path, size=size, fps=cfg.loop.camera_hz, loop_video=True)
    else:
        from drivers.camera import Picamera2Camera

        camera = Picamera2Camera(size=size, fps=cfg.loop.camera_hz)
    stack.callback(camera.close)

    if d.sonar == "sim":
        from drivers.sim.fakes import SimSonar

        sonar = SimSonar(world, faults, seed=seed * 4 + 2)
    else:
        from drivers.sonar import HCSR04

        sonar = HCSR04(
            d.sonar_trigger_pin, d.sonar_echo_pin, scale=cfg.robot.sonar_scale, offset_m=cfg.robot.sonar_offset_m
        )
    stack.callback(sonar.close)

    if d.motors == "sim":
        from drivers.sim.fakes import SimMotors

        motors = SimMotors(world, faults)
    elif d.motors == "serial":
        from drivers.serial_motors import SerialMotors

        motors = SerialMotors(d.serial_url, baudrate=d.serial_baudrate)
        motors.attach()
    else:
        from drivers.gpio_motors import GpioMotors

        motors = GpioMotors(d.left_motor_pins, d.right_motor_pins, kind=d.gpio_motor_kind)
    stack.callback(motors.close)
    return Drivers(camera, sonar, motors, world)
