"""The fake twins on real asyncio loops (and one virtual-clock loop), and every fault switch."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Coroutine, Iterator
from typing import Any, TypeVar

import numpy as np
import pytest

from drivers.base import Camera, Motors, RangeSensor
from drivers.errors import DriverClosed, DriverConfigError, MotorLinkLost
from drivers.sim.body import RobotBody
from drivers.sim.engine import SimWorld
from drivers.sim.fakes import (
    DEAD_SENSOR_WAIT_S,
    ECHO_TIMEOUT_S,
    PING_OVERHEAD_S,
    SimCamera,
    SimFaults,
    SimMotors,
    SimSonar,
    add_sensor_noise,
)
from drivers.sim.world import WorldSpec, parse_world
from drivers.types import SPEED_OF_SOUND_M_S, RangeState, WheelCommand
from robot.clock import new_virtual_loop

T = TypeVar("T")
BODY = RobotBody()


def room(start_x: float = 1.0) -> WorldSpec:
    """A 6 m x 3 m room with the robot facing the east wall (inner face at x = 5.95)."""
    return parse_world({
        "name": "room",
        "rooms": [{"name": "Lab", "footprint": [0.0, 0.0, 6.0, 3.0]}],
        "path": {"points": [[start_x, 1.5], [5.5, 1.5]]},
        "start": {"at": [start_x, 1.5]},
        "goal": {"at": [5.5, 1.5]},
    })


@pytest.fixture
def world_factory() -> Iterator[Any]:
    made: list[SimWorld] = []

    def make(spec: WorldSpec | None = None, *, render: bool = True, **kwargs: Any) -> SimWorld:
        kwargs.setdefault("loop_offset_s", None)  # real loops: tie sim time 0 to the first event
        kwargs.setdefault("wheel_noise", 0.0)
        world = SimWorld(spec if spec is not None else room(), BODY, render=render, **kwargs)
        made.append(world)
        return world

    yield make
    for world in made:
        world.close()


def run(coro: Coroutine[Any, Any, T]) -> T:
    return asyncio.run(coro)


def test_the_fakes_implement_the_protocols(world_factory: Any) -> None:
    world = world_factory()
    faults = SimFaults()
    assert isinstance(SimCamera(world, faults), Camera)
    assert isinstance(SimSonar(world, faults), RangeSensor)
    assert isinstance(SimMotors(world, faults), Motors)


def test_sensor_noise_is_gaussian_and_seeded() -> None:
    grey = np.full((120, 160, 3), 128, dtype=np.uint8)
    a = add_sensor_noise(grey, 4.0, np.random.default_rng(1))
    b = add_sensor_noise(grey, 4.0, np.random.default_rng(1))
    assert np.array_equal(a, b)
    diff = a.astype(float) - 128
    assert abs(diff.mean()) < 0.1 and diff.std() == pytest.approx(4.0, rel=0.05)
    assert add_sensor_noise(grey, 0.0, np.random.default_rng(1)) is grey


# ---------------------------------------------------------------------------------------
# camera


def test_camera_delivers_frames_on_the_loop_clock(world_factory: Any) -> None:
    world = world_factory()
    camera = SimCamera(world, SimFaults(), seed=1, phase_s=0.004)

    async def main() -> list[Any]:
        camera.start()
        frames, seq = [], 0
        loop = asyncio.get_running_loop()
        t_end = loop.time() + 0.35
        while loop.time() < t_end:
            frame = await camera.wait_frame(seq, timeout_s=0.5)
            assert frame is not None
            frames.append((frame, loop.time()))
            seq = frame.seq
        return frames

    frames = run(main())
    camera.close()
    period = 1 / BODY.camera_fps
    assert 8 <= len(frames) <= 12
    assert [f.seq for f, _ in frames] == list(range(frames[0][0].seq, frames[0][0].seq + len(frames)))
    for frame, got_at in frames:
        k = (frame.t - 0.004) / period
        assert k == pytest.approx(round(k), abs=1e-6)  # stamped on the phase grid
        assert got_at >= frame.t
        assert frame.size == (BODY.camera_width_px, BODY.camera_height_px)
        assert frame.bgr.dtype == np.uint8 and frame.gray.shape == (BODY.camera_height_px, BODY.camera_width_px)
    assert camera.frames_delivered == frames[-1][0].seq
    assert camera.latest() is frames[-1][0]


def test_camera_noise_and_black_fault(world_factory: Any) -> None:
    world = world_factory()
    world.advance_to(0.5)  # let the robot settle on its wheels
    faults = SimFaults()
    noisy = SimCamera(world, faults, seed=1, noise_sigma=3.0)
    clean = SimCamera(world, faults, seed=1, noise_sigma=0.0)

    async def two_frames(camera: SimCamera) -> tuple[Any, Any]:
        camera.start()
        first = await camera.wait_frame(0, 0.5)
        second = await camera.wait_frame(first.seq, 0.5)
        return first, second

    a, b = run(two_frames(noisy))
    c, d = run(two_frames(clean))
    # the robot stands still: frames differ only by sensor noise
    diff = a.gray.astype(float) - b.gray.astype(float)
    assert 2.0 < diff.std() < 5.0
    assert np.abs(c.gray.astype(float) - d.gray.astype(float)).mean() < 0.05
    # the camera sees the blue tape ahead in the lower image (B > R in BGR)
    h, w = c.bgr.shape[:2]
    centre = c.bgr[int(h * 0.8), w // 2]
    assert int(centre[0]) > int(centre[2]) + 40
    faults.camera_black = True
    black = SimCamera(world, faults, seed=2)
    e, _ = run(two_frames(black))
    assert e.bgr.max() == 0
    assert e.gray.min() == e.gray.max() <= 16  # video-range black luma from the I420 conversion
    assert black.frames_black >= 2
    for camera in (noisy, clean, black):
        camera.close()


def test_camera_stalled_fault_delivers_nothing_until_cleared(world_factory: Any) -> None:
    world = world_factory()
    faults = SimFaults(camera_stalled=True)
    camera = SimCamera(world, faults)

    async def main() -> tuple[Any, Any]:
        camera.start()
        stalled = await camera.wait_frame(0, timeout_s=0.2)
        faults.camera_stalled = False
        resumed = await camera.wait_frame(0, timeout_s=0.2)
        return stalled, resumed

    stalled, resumed = run(main())
    camera.close()
    assert stalled is None
    assert camera.frames_stalled >= 5
    assert resumed is not None and resumed.seq == 1


def test_camera_skips_frames_when_the_loop_is_late(world_factory: Any) -> None:
    world = world_factory()
    camera = SimCamera(world)

    async def main() -> Any:
        camera.start()
        first = await camera.wait_frame(0, 0.5)
        time.sleep(0.15)  # hold the loop thread, as an overlong task would  # noqa: ASYNC251
        second = await camera.wait_frame(first.seq, 0.5)
        third = await camera.wait_frame(second.seq, 0.5)
        return first, second, third

    first, second, third = run(main())
    camera.close()
    period = 1 / BODY.camera_fps
    assert camera.frames_late >= 3
    assert second.seq == first.seq + 1 and third.seq == second.seq + 1  # no burst of old frames
    assert second.t - first.t >= 0.15 - period  # the newest frame time, not the overdue one
    assert third.t - second.t == pytest.approx(period, abs=1e-9)


def test_camera_close_releases_waiters_and_is_safe_twice(world_factory: Any) -> None:
    world = world_factory()
    camera = SimCamera(world, SimFaults(camera_stalled=True))

    async def main() -> Any:
        camera.start()
        loop = asyncio.get_running_loop()
        loop.call_later(0.05, camera.close)
        return await camera.wait_frame(0, timeout_s=5.0)

    assert run(main()) is None
    camera.close()
    with pytest.raises(DriverClosed):
        run(camera.wait_frame(0, 0.1))
    with pytest.raises(DriverClosed):
        camera.start()


def test_camera_rejects_bad_parameters(world_factory: Any) -> None:
    with pytest.raises(DriverConfigError, match="`noise_sigma` must be a number in"):
        SimCamera(world_factory(), noise_sigma=-1.0)
    with pytest.raises(DriverConfigError, match="`world` must be a SimWorld built with render=True"):
        SimCamera(world_factory(render=False))


# ---------------------------------------------------------------------------------------
# sonar


def _ping(sonar: SimSonar) -> tuple[Any, float, float]:
    async def main() -> tuple[Any, float, float]:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        reading = await sonar.measure()
        return reading, t0, loop.time() - t0

    return run(main())


def test_sonar_sees_the_wall_at_the_right_distance_within_noise(world_factory: Any) -> None:
    world = world_factory(room(start_x=4.0), render=False)
    sonar = SimSonar(world, seed=3, noise_sigma_m=0.005, dropout=0.0)
    true_m = 5.95 - (4.0 + BODY.sonar_x_m)

    async def main() -> list[tuple[Any, float, float]]:
        loop = asyncio.get_running_loop()
        out = []
        for _ in range(6):
            t0 = loop.time()
            reading = await sonar.measure()
            out.append((reading, t0, loop.time() - t0))
        return out

    readings = run(main())
    values = [r.range_m for r, _, _ in readings]
    for reading, t0, elapsed in readings:
        assert reading.state is RangeState.VALID
        assert abs(reading.range_m - true_m) < 4 * 0.005
        assert reading.sigma_m == 0.005
        assert reading.t >= t0
        round_trip = 2 * true_m / SPEED_OF_SOUND_M_S + PING_OVERHEAD_S
        assert round_trip - 1e-4 <= elapsed < round_trip + 0.06  # the ping takes the echo's time
    assert len(set(values)) > 1  # noisy
    pings = [r.t for r, _, _ in readings]
    assert min(b - a for a, b in zip(pings, pings[1:], strict=False)) >= sonar.min_period_s - 1e-6


def test_sonar_is_seeded(world_factory: Any) -> None:
    def first_reading(seed: int) -> float:
        world = world_factory(room(start_x=4.0), render=False)
        return _ping(SimSonar(world, seed=seed, dropout=0.0))[0].range_m

    assert first_reading(7) == first_reading(7)
    assert first_reading(7) != first_reading(8)


def test_sonar_gives_no_echo_past_four_metres(world_factory: Any) -> None:
    world = world_factory(room(start_x=1.0), render=False)
    reading, _, elapsed = _ping(SimSonar(world, dropout=0.0))
    assert reading.state is RangeState.NO_ECHO and reading.range_m is None
    assert elapsed >= ECHO_TIMEOUT_S


def test_sonar_random_dropout(world_factory: Any) -> None:
    world = world_factory(room(start_x=4.0), render=False)
    sonar = SimSonar(world, seed=1, dropout=1.0)
    reading, _, elapsed = _ping(sonar)
    assert reading.state is RangeState.NO_ECHO
    assert elapsed >= ECHO_TIMEOUT_S
    assert sonar.no_echo == 1


def test_sonar_no_echo_fault(world_factory: Any) -> None:
    world = world_factory(room(start_x=4.0), render=False)
    faults = SimFaults(sonar_no_echo=True)
    sonar = SimSonar(world, faults, dropout=0.0)
    reading, _, elapsed = _ping(sonar)
    assert reading.state is RangeState.NO_ECHO
    assert elapsed >= ECHO_TIMEOUT_S
    faults.sonar_no_echo = False
    assert _ping(sonar)[0].state is RangeState.VALID


def test_sonar_dead_fault(world_factory: Any) -> None:
    world = world_factory(room(start_x=4.0), render=False)
    sonar = SimSonar(world, SimFaults(sonar_dead=True))
    reading, _, elapsed = _ping(sonar)
    assert reading.state is RangeState.FAILED and reading.range_m is None
    assert elapsed >= DEAD_SENSOR_WAIT_S
    assert sonar.failed == 1


def test_sonar_stall_fault_hangs_until_cancelled(world_factory: Any) -> None:
    world = world_factory(room(start_x=4.0), render=False)
    faults = SimFaults(sonar_stall=True)
    sonar = SimSonar(world, faults, dropout=0.0)

    async def main() -> Any:
        with pytest.raises(TimeoutError):
            async with asyncio.timeout(0.2):
                await sonar.measure()
        faults.sonar_stall = False
        return await asyncio.wait_for(sonar.measure(), 1.0)  # the cancelled call let go of the sensor

    assert run(main()).state is RangeState.VALID


def test_sonar_close(world_factory: Any) -> None:
    world = world_factory(render=False)
    sonar = SimSonar(world)
    sonar.close()
    sonar.close()
    with pytest.raises(DriverClosed):
        run(sonar.measure())


# ---------------------------------------------------------------------------------------
# motors


def test_motors_drive_the_world_and_keep_a_trace(world_factory: Any) -> None:
    world = world_factory(render=False)
    motors = SimMotors(world)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        start = loop.time()
        while loop.time() - start < 0.5:  # 20 Hz commands, as the control loop sends them
            motors.drive(WheelCommand(loop.time(), 0.8, 0.8))
            await asyncio.sleep(0.05)
        motors.stop()

    run(main())
    assert world.pose()[0] > 1.1
    assert len(motors.trace) >= 9
    assert motors.trace[-1].is_stop
    assert world.wheel_duty == (0.0, 0.0)
    assert motors.controller_timeouts == []  # commands kept coming: no timeout
    assert motors.link_ok
    motors.close()
    assert motors.trace[-1].is_stop  # close stops (nothing further, it was stopped)
    motors.close()
    with pytest.raises(DriverClosed):
        motors.drive(WheelCommand(0.0, 0.1, 0.1))


def test_motor_disconnect_raises_and_the_controller_stops_by_itself(world_factory: Any) -> None:
    world = world_factory(render=False)
    faults = SimFaults()
    motors = SimMotors(world, faults, heartbeat_timeout_s=0.25)

    async def main() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        motors.drive(WheelCommand(loop.time(), 1.0, 1.0))
        await asyncio.sleep(0.1)
        faults.motor_disconnect = True
        lost_at = loop.time()
        with pytest.raises(MotorLinkLost) as info:
            motors.drive(WheelCommand(loop.time(), 1.0, 1.0))
        assert isinstance(info.value, ConnectionError)
        assert not motors.link_ok
        motors.stop()  # best effort: no exception with the link down
        await asyncio.sleep(0.1)
        assert world.wheel_duty == (1.0, 1.0)  # still driving on the last command it heard...
        await asyncio.sleep(0.2)
        assert world.wheel_duty == (0.0, 0.0)  # ...until its heartbeat timeout
        world.advance_to(world.sim_time_at(loop.time() + 0.5))
        return lost_at, world.velocity()[0]

    lost_at, v_after = run(main())
    assert len(motors.controller_timeouts) == 1
    assert motors.controller_timeouts[0] == pytest.approx(lost_at - 0.1 + 0.25, abs=0.02)
    assert abs(v_after) < 0.02
    faults.motor_disconnect = False

    async def reconnect() -> None:
        motors.drive(WheelCommand(asyncio.get_running_loop().time(), 0.5, 0.5))

    run(reconnect())
    assert motors.link_ok and world.wheel_duty == (0.5, 0.5)
    motors.close()


def test_controller_stops_the_wheels_when_commands_stop_coming(world_factory: Any) -> None:
    world = world_factory(render=False)
    motors = SimMotors(world, heartbeat_timeout_s=0.1)

    async def main() -> None:
        motors.drive(WheelCommand(asyncio.get_running_loop().time(), 0.6, 0.6))
        await asyncio.sleep(0.2)

    run(main())
    assert world.wheel_duty == (0.0, 0.0)
    assert len(motors.controller_timeouts) == 1
    motors.close()


def test_motors_reject_bad_commands(world_factory: Any) -> None:
    world = world_factory(render=False)
    motors = SimMotors(world)
    with pytest.raises(DriverConfigError, match="`command` must be a WheelCommand"):
        motors.drive((0.5, 0.5))  # type: ignore[arg-type]
    with pytest.raises(DriverConfigError, match="`heartbeat_timeout_s`"):
        SimMotors(world, heartbeat_timeout_s=0.0)


# ---------------------------------------------------------------------------------------
# all three on one loop, on real time and on a virtual clock


async def _drive_and_sense(camera: SimCamera, sonar: SimSonar, motors: SimMotors, seconds: float) -> list[Any]:
    """A miniature control loop: 20 Hz motor commands, sonar as fast as allowed, frames."""
    loop = asyncio.get_running_loop()
    camera.start()
    readings = []

    async def ranging() -> None:
        while True:
            readings.append(await sonar.measure())
            await asyncio.sleep(0.0625 - (loop.time() - readings[-1].t))

    ranger = asyncio.ensure_future(ranging())
    t_next = loop.time()
    end = loop.time() + seconds
    while t_next < end:
        motors.drive(WheelCommand(t_next, 0.7, 0.7))
        t_next += 0.05
        await asyncio.sleep(t_next - loop.time())
    ranger.cancel()
    motors.stop()
    return readings


def test_the_three_fakes_share_one_world_on_a_real_loop(world_factory: Any) -> None:
    world = world_factory(room(start_x=3.5))
    faults = SimFaults()
    camera, sonar, motors = SimCamera(world, faults), SimSonar(world, faults, dropout=0.0), SimMotors(world, faults)
    readings = run(_drive_and_sense(camera, sonar, motors, 0.6))
    valid = [r.range_m for r in readings if r.state is RangeState.VALID]
    assert len(valid) >= 5
    assert valid[-1] < valid[0] - 0.1  # driving towards the wall, the range shrinks
    assert camera.frames_delivered >= 15
    for fake in (camera, sonar, motors):
        fake.close()


def test_the_fakes_run_on_a_virtual_clock() -> None:
    """5 s of loop time with no threads and no wall-clock reads: it runs faster than real time."""
    world = SimWorld(room(start_x=1.0), BODY, wheel_noise=0.0)  # default: loop time is sim time
    faults = SimFaults()
    camera, sonar, motors = SimCamera(world, faults), SimSonar(world, faults, dropout=0.0), SimMotors(world, faults)
    loop = new_virtual_loop()
    wall0 = time.perf_counter()
    try:
        readings = loop.run_until_complete(_drive_and_sense(camera, sonar, motors, 5.0))
        end_t = loop.time()
    finally:
        loop.close()
    wall_s = time.perf_counter() - wall0
    try:
        assert end_t == pytest.approx(5.0, abs=0.06)
        assert wall_s < 5.0
        assert world.t == pytest.approx(end_t, abs=0.003)  # physics followed the virtual clock
        assert world.pose()[0] > 2.5
        assert camera.frames_delivered == pytest.approx(5.0 * BODY.camera_fps, abs=2)
        assert camera.frames_late == 0
        assert len(readings) >= 70
        valid = [r for r in readings if r.state is RangeState.VALID]
        assert valid and valid[-1].range_m < valid[0].range_m - 0.5  # the wall came within range and nearer
        assert math.isfinite(motors.trace[-1].t) and motors.trace[-1].is_stop
    finally:
        for fake in (camera, sonar, motors):
            fake.close()
        world.close()
