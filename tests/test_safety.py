"""Each safety rule on its own, on the pure rule object (the loop-level tests drive the sim)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.types import Frame, Range, RangeState
from robot.config import ControlConfig, LoopConfig, SafetyConfig
from robot.safety import Safety, TaskHealth
from robot.state import Board, PathEstimate


def frame(t):
    return Frame(t=t, seq=0, bgr=np.full((240, 320, 3), 90, np.uint8), gray=np.full((240, 320), 90, np.uint8))


def healthy_board(now=10.0, range_m=2.0):
    board = Board()
    board.frame = frame(now - 0.01)
    board.range = Range(now - 0.02, RangeState.VALID, range_m)
    board.last_valid_range = board.range
    board.path = PathEstimate(now - 0.01, True)
    return board


def tasks(now=10.0, **dead):
    return [TaskHealth(n, not dead.get(n, False), 0.05, now - 0.01, 0.0) for n in ("camera", "sonar", "path")]


@pytest.fixture
def safety():
    return Safety(SafetyConfig(stop_distance_m=0.25, echo_hold_s=1.0), LoopConfig(sonar_hz=16, camera_hz=30), ControlConfig())


def test_fresh_valid_data_allows_motion(safety):
    verdict = safety.check(10.0, healthy_board(), tasks(), True)
    assert not verdict.stop and verdict.speed_cap_m_s == pytest.approx(ControlConfig().cruise_m_s)


def test_obstacle_below_stop_distance_stops_and_clears_only_past_the_margin(safety):
    board = healthy_board(range_m=0.2)
    assert safety.check(10.0, board, tasks(), True).reasons == ("obstacle",)
    board.range = Range(9.99, RangeState.VALID, 0.27)  # above stop, inside stop + margin
    assert safety.check(10.0, board, tasks(), True).reasons == ("obstacle",)
    board.range = Range(9.99, RangeState.VALID, 0.31)
    assert not safety.check(10.0, board, tasks(), True).stop


def test_no_echo_is_never_clear(safety):
    board = healthy_board()
    board.range = Range(9.98, RangeState.NO_ECHO)
    board.last_valid_range = None
    assert safety.check(10.0, board, tasks(), True).reasons == ("no_echo",)
    # a recent valid echo vouches for its distance minus what was driven since
    board.last_valid_range = Range(9.5, RangeState.VALID, 1.0)
    board.last_valid_odometry_m = 0.0
    board.odometry_m = 0.2
    assert not safety.check(10.0, board, tasks(), True).stop
    board.odometry_m = 0.8  # used up: 1.0 - 0.8 < 0.25
    assert safety.check(10.0, board, tasks(), True).reasons == ("obstacle",)
    # ... and for at most echo_hold_s
    board.odometry_m = 0.0
    assert safety.check(10.6, board, [TaskHealth(t.name, True, 0.05, 10.59, 0.0) for t in tasks()], True).reasons[0] in ("no_echo", "range_stale")
    board.range = Range(10.55, RangeState.NO_ECHO)
    board.frame = frame(10.58)
    assert safety.check(10.6, board, tasks(10.6), True).reasons == ("no_echo",)


def test_failed_and_stale_and_missing_range(safety):
    board = healthy_board()
    board.range = Range(9.99, RangeState.FAILED)
    assert safety.check(10.0, board, tasks(), True).reasons == ("sonar_failed",)
    board.range = Range(10.0 - 3.1 / 16, RangeState.VALID, 2.0)
    assert safety.check(10.0, board, tasks(), True).reasons == ("range_stale",)
    board.range = None
    assert safety.check(10.0, board, tasks(), True).reasons == ("range_missing",)


def test_frame_rules(safety):
    board = healthy_board()
    board.frame = frame(10.0 - 0.2)
    assert safety.check(10.0, board, tasks(), True).reasons == ("frame_stale",)
    board.frame = None
    assert safety.check(10.0, board, tasks(), True).reasons == ("frame_missing",)
    board = healthy_board()
    board.path = PathEstimate(9.99, False, frame_ok=False)
    assert safety.check(10.0, board, tasks(), True).reasons == ("frame_invalid",)


def test_dead_or_stalled_task_and_lost_motor_link(safety):
    board = healthy_board()
    assert safety.check(10.0, board, tasks(path=True), True).reasons == ("task_dead:path",)
    stalled = [TaskHealth("path", True, 0.05, 9.7, 0.0)]
    assert safety.check(10.0, board, stalled, True).reasons == ("task_stalled:path",)
    assert safety.check(10.0, board, tasks(), False).reasons == ("motor_link",)


def test_speed_cap_slows_towards_the_stop_distance(safety):
    caps = [safety.check(10.0, healthy_board(range_m=r), tasks(), True).speed_cap_m_s for r in (2.0, 0.6, 0.4, 0.3)]
    assert caps == sorted(caps, reverse=True)
    assert caps[-1] == pytest.approx(ControlConfig().slow_m_s, abs=0.03)


def test_an_unconfirmed_camera_obstacle_is_not_fused_with_the_sonar(safety):
    from robot.perception.obstacles import Obstacles
    from robot.perception.ranging import fuse_range

    board = healthy_board(range_m=1.5)

    def seen(frames):
        board.obstacles = Obstacles(9.99, "moving", (), np.zeros((30, 40), bool), np.zeros((240, 320), np.uint8),
                                    0.12, 0.01, frames)

    for frames, expected in ((1, None), (2, None), (3, (0.12, 9.99, 0.01))):
        seen(frames)
        assert safety.confirmed_camera(board) == expected
    # the firmware's fusion (eq 14) with what it may use: one frame's obstacle leaves the sonar's 1.5 m
    seen(1)
    assert fuse_range(board.range, None, 0.0, None, max_camera_age_s=0.2).range_m == 1.5
    assert not safety.check(10.0, board, tasks(), True).stop
    seen(3)
    m, t, sigma = safety.confirmed_camera(board)
    board.fused = fuse_range(board.range, m, sigma, t, max_camera_age_s=0.2)
    assert board.fused.range_m == pytest.approx(0.12) and "camera" in board.fused.sources
    assert safety.check(10.0, board, tasks(), True).reasons == ("obstacle",)
