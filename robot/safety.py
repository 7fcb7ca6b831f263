"""The safety layer (docs/safety.md): the highest-priority candidate, needing no model.

Motion is allowed only when every rule passes on fresh data. The rules, by name (these names
are the stop reasons in run summaries):

``obstacle``        the range ahead is below the stop distance (cleared only above stop
                    distance + resume margin), or the space a recent echo vouched for has
                    been used up by the distance driven since
``no_echo``         no valid echo for longer than ``echo_hold_s``: a missing echo means
                    "nothing in range *or* a failed ping", never "clear"
``sonar_failed``    the sensor did not answer the last ping at all
``range_stale`` / ``range_missing``   no reading, or the latest is older than
                    ``range_stale_periods`` sonar periods
``frame_stale`` / ``frame_missing``   likewise for camera frames
``frame_invalid``   the latest frame shows no picture (black, covered lens)
``task_dead:NAME`` / ``task_stalled:NAME``   a task that feeds the selector died, or has not
                    finished a step for ``task_stall_periods`` of its periods
``motor_link``      the motor driver reports its link lost

Range rules are also evaluated the moment a reading arrives (:meth:`Safety.range_reasons`),
so an obstacle stops the motors without waiting for the next control tick.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from robot.config import ControlConfig, LoopConfig, SafetyConfig
from robot.state import Board, RangeState, SafetyVerdict


@dataclass(frozen=True)
class TaskHealth:
    name: str
    alive: bool
    period_s: float
    last_step_end: float | None
    started_at: float


class Safety:
    def __init__(self, cfg: SafetyConfig, loop: LoopConfig, control: ControlConfig, *, confirm_frames: int = 3) -> None:
        self.cfg = cfg
        self.confirm_frames = confirm_frames
        #: a stop the camera started holds until this time (re-armed while it still sees it)
        self._camera_stop_until = -math.inf
        self.control = control
        self.range_stale_s = cfg.range_stale_periods / loop.sonar_hz
        self.frame_stale_s = cfg.frame_stale_periods / loop.camera_hz
        self._obstacle_latched = False

    def free_space_m(self, now: float, board: Board) -> float | None:
        """Distance ahead known to be free (from the sonar's face), or ``None`` if unknown."""
        valid = board.last_valid_range
        if valid is None or now - valid.t > self.cfg.echo_hold_s:
            return None
        assert valid.range_m is not None
        return valid.range_m - (board.odometry_m - board.last_valid_odometry_m)

    def range_reasons(self, now: float, board: Board) -> list[str]:
        reading = board.range
        if reading is None:
            return ["range_missing"]
        if now - reading.t > self.range_stale_s:
            return ["range_stale"]
        if reading.state is RangeState.FAILED:
            return ["sonar_failed"]
        threshold = self.cfg.stop_distance_m + (self.cfg.resume_margin_m if self._obstacle_latched else 0.0)
        camera = self.camera_ahead_m(now, board)
        if reading.state is RangeState.VALID:
            fused = board.fused
            distance = fused.range_m if fused is not None and fused.t == reading.t and fused.range_m is not None else reading.range_m
            assert distance is not None
            blocked = distance < threshold
        else:
            free = self.free_space_m(now, board)
            if free is None:
                # the camera can add a stop, never lift one: no echo stays "not clear"
                self._obstacle_latched = self._camera_blocks(now, camera, threshold)
                return ["obstacle" if self._obstacle_latched else "no_echo"]
            blocked = free < threshold
        blocked = self._camera_blocks(now, camera, threshold) or blocked
        self._obstacle_latched = blocked
        return ["obstacle"] if blocked else []

    def _camera_blocks(self, now: float, camera: float | None, threshold: float) -> bool:
        """The camera sees an obstacle within ``threshold``, or did less than ``camera_hold_s``
        ago: a camera stop is not lifted by one frame that misses the obstacle."""
        if camera is not None and camera < threshold:
            self._camera_stop_until = now + self.cfg.camera_hold_s
        return now < self._camera_stop_until

    def confirmed_camera(self, board: Board) -> tuple[float, float, float] | None:
        """The camera's nearest obstacle ahead as (distance from the sonar's face, frame time,
        sigma) once seen in ``confirm_frames`` consecutive frames, else ``None``: what the
        fusion with the sonar may use (an unconfirmed one must not stop the robot that way
        either)."""
        obstacles = board.obstacles
        if obstacles is None or obstacles.ahead_m is None or obstacles.ahead_frames < self.confirm_frames:
            return None
        return float(obstacles.ahead_m), obstacles.t, float(obstacles.ahead_sigma_m)

    def fresh_camera(self, now: float, board: Board) -> tuple[float, float, float] | None:
        """:meth:`confirmed_camera` if its frame is no older than ``frame_stale_s``, else ``None``."""
        confirmed = self.confirmed_camera(board)
        if confirmed is None or now - confirmed[1] > self.frame_stale_s:
            return None
        return confirmed

    def camera_ahead_m(self, now: float, board: Board) -> float | None:
        """The camera's nearest obstacle ahead (from the sonar's face), if confirmed and fresh."""
        fresh = self.fresh_camera(now, board)
        return None if fresh is None else fresh[0]

    def speed_cap(self, now: float, board: Board) -> float | None:
        """Linear speed allowed by the free space ahead: slow down towards the stop distance."""
        free = self.free_space_m(now, board)
        camera = self.camera_ahead_m(now, board)
        if camera is not None:
            free = camera if free is None else min(free, camera)
        if free is None:
            return None
        cfg = self.cfg
        span = max(cfg.slow_distance_m - cfg.stop_distance_m, 1e-3)
        fraction = min(max((free - cfg.stop_distance_m) / span, 0.0), 1.0)
        return self.control.slow_m_s + fraction * (self.control.cruise_m_s - self.control.slow_m_s)

    def check(
        self, now: float, board: Board, tasks: Iterable[TaskHealth], motor_link_ok: bool
    ) -> SafetyVerdict:
        reasons = self.range_reasons(now, board)
        frame = board.frame
        if frame is None:
            reasons.append("frame_missing")
        elif now - frame.t > self.frame_stale_s:
            reasons.append("frame_stale")
        elif board.path is not None and not board.path.frame_ok:
            reasons.append("frame_invalid")
        for task in tasks:
            if not task.alive:
                reasons.append(f"task_dead:{task.name}")
                continue
            last = task.last_step_end if task.last_step_end is not None else task.started_at
            if now - last > self.cfg.task_stall_periods * task.period_s:
                reasons.append(f"task_stalled:{task.name}")
        if not motor_link_ok:
            reasons.append("motor_link")
        return SafetyVerdict(t=now, reasons=tuple(reasons), speed_cap_m_s=self.speed_cap(now, board))
