"""What the contract suites share: how a check runs on a loop, waiting on the loop, sim worlds.

Every contract check is a coroutine and runs on a fresh event loop of its own, in asyncio's
debug mode (which also refuses loop calls made from any thread but the loop's). Backends on
real hardware libraries (gpiozero mock pins, a pty, picamera2's double, OpenCV) run in real
time; the simulated twins run on :func:`robot.clock.new_virtual_loop`, the loop the
simulation itself uses, whose clock jumps to the next timer when nothing is ready.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from drivers.sim.body import RobotBody
from drivers.sim.engine import SimWorld
from drivers.sim.world import WALL_THICKNESS_M, WorldSpec, parse_world
from robot.clock import new_virtual_loop

T = TypeVar("T")

#: a check that takes longer than this much loop time has hung
CHECK_TIMEOUT_S = 30.0
#: longest a check waits for a condition that should hold at once (real-time backends)
WAIT_S = 1.0


def run(coro: Coroutine[Any, Any, T], *, virtual: bool = False) -> T:
    """Run ``coro`` on a fresh loop in debug mode: virtual time if ``virtual``, else real time.

    Bounded by :data:`CHECK_TIMEOUT_S` of the loop's own time, so a hung check fails (on a
    virtual loop a hang costs almost no wall time: the clock jumps to the deadline).
    """

    async def bounded() -> T:
        async with asyncio.timeout(CHECK_TIMEOUT_S):
            return await coro

    with asyncio.Runner(debug=True, loop_factory=new_virtual_loop if virtual else None) as runner:
        return runner.run(bounded())


async def eventually(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    """Wait on the loop until ``predicate()`` holds; fail after ``timeout_s`` of loop time."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError(f"condition not met within {timeout_s} s")
        await asyncio.sleep(0.001)


# -- simulated worlds for the twins -----------------------------------------------------------

BODY = RobotBody()
#: the room the twins stand in: 6 m x 3 m, walls centred on its boundary
ROOM_M = (6.0, 3.0)
#: x of the inner face of the room's east wall, which the robot faces
EAST_WALL_X_M = ROOM_M[0] - WALL_THICKNESS_M / 2


def room_facing_east_wall(sonar_to_wall_m: float) -> WorldSpec:
    """The room, with the robot on its centre line facing the east wall so that its sonar is
    ``sonar_to_wall_m`` from the wall (past 4 m the sonar faces nothing within range)."""
    start_x = EAST_WALL_X_M - BODY.sonar_x_m - sonar_to_wall_m
    if not 0.5 <= start_x <= EAST_WALL_X_M - 0.5:
        raise ValueError(f"`sonar_to_wall_m` must leave the robot inside the room; got {sonar_to_wall_m!r}")
    y = ROOM_M[1] / 2
    return parse_world({
        "name": "contract-room",
        "rooms": [{"name": "Lab", "footprint": [0.0, 0.0, *ROOM_M]}],
        "path": {"points": [[start_x, y], [EAST_WALL_X_M - 0.3, y]]},
        "start": {"at": [start_x, y], "yaw_deg": 0.0},
        "goal": {"at": [EAST_WALL_X_M - 0.3, y]},
    })


def sim_world(sonar_to_wall_m: float = 1.5, *, render: bool = False) -> SimWorld:
    """A :class:`SimWorld` of :func:`room_facing_east_wall` on the virtual loop's clock (sim
    time 0 is loop time 0), without wheel ripple."""
    return SimWorld(room_facing_east_wall(sonar_to_wall_m), BODY, render=render, wheel_noise=0.0)
