from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from robot.config import ControlConfig, RobotConfig
from robot.control import Arbiter, PathTracker, predefined_controls, wheel_duties
from robot.state import PathEstimate, SafetyVerdict


def test_predefined_controls_are_the_papers_set():
    controls = predefined_controls(ControlConfig())
    assert set(controls) == {"forward", "slow", "veer_left", "veer_right", "spin_left", "spin_right", "reverse", "stop"}
    assert controls["stop"].linear_m_s == 0 and controls["stop"].angular_rad_s == 0
    assert controls["spin_left"].angular_rad_s > 0 > controls["spin_right"].angular_rad_s
    assert controls["reverse"].linear_m_s < 0


def test_wheel_duties_straight_turn_stop_and_dead_band():
    robot = RobotConfig(motor_dead_band=0.1, max_wheel_speed_m_s=0.6, wheel_base_m=0.15)
    assert wheel_duties(0.0, 0.0, robot) == (0.0, 0.0)
    left, right = wheel_duties(0.3, 0.0, robot)
    assert left == right == pytest.approx(0.1 + 0.9 * 0.5)
    left, right = wheel_duties(0.0, 2.0, robot)  # spin left: left wheel back, right forward
    assert left < 0 < right and left == pytest.approx(-right)
    left, right = wheel_duties(0.001, 0.0, robot)  # tiny command is lifted past the dead band
    assert left > 0.1


@given(st.floats(-2, 2), st.floats(-20, 20))
def test_wheel_duties_stay_in_range_and_keep_the_turn_direction(v, w):
    left, right = wheel_duties(v, w, RobotConfig())
    assert -1 <= left <= 1 and -1 <= right <= 1
    if w > 1e-3 and abs(v) < 10:
        assert right >= left


def test_arbiter_priority_safety_over_evasion_over_path():
    arbiter = Arbiter(ControlConfig(max_accel_m_s2=100))
    arbiter.decide(0.0, SafetyVerdict(0.0))
    ok = SafetyVerdict(0.0)
    stop = SafetyVerdict(0.0, ("obstacle",))
    tracker = PathTracker(ControlConfig())
    path = tracker.propose(0.0, PathEstimate(0.0, True, 100, 0.35, 0.0, 0.0, 1.0))
    assert path is not None
    from robot.state import Command

    evasion = Command(0.0, 0.05, 1.0, "evasion", "veer_left")
    assert arbiter.decide(1.0, stop, evasion=evasion, path=path).reason == "obstacle"
    assert arbiter.decide(2.0, ok, evasion=evasion, path=path).source == "evasion"
    assert arbiter.decide(3.0, ok, path=path).source == "path"
    nothing = arbiter.decide(4.0, ok)
    assert nothing.is_stop and nothing.reason == "no_path"


def test_arbiter_caps_speed_and_limits_acceleration_keeping_curvature():
    arbiter = Arbiter(ControlConfig(max_accel_m_s2=1.0))
    from robot.state import Command

    path = Command(0.0, 0.3, 0.6, "path", "follow")
    first = arbiter.decide(0.0, SafetyVerdict(0.0), path=path)
    assert first.linear_m_s == 0.0  # from standstill, no time has passed
    second = arbiter.decide(0.05, SafetyVerdict(0.05), path=path)
    assert second.linear_m_s == pytest.approx(0.05)
    assert second.angular_rad_s / second.linear_m_s == pytest.approx(2.0)
    free = Arbiter(ControlConfig(max_accel_m_s2=100))
    free.decide(0.0, SafetyVerdict(0.0), path=path)
    capped = free.decide(1.0, SafetyVerdict(1.0, (), 0.1), path=path)
    assert capped.linear_m_s == pytest.approx(0.1) and capped.angular_rad_s == pytest.approx(0.2)


def test_path_tracker_holds_briefly_then_gives_up():
    tracker = PathTracker(ControlConfig(path_hold_s=0.25))
    found = PathEstimate(0.0, True, 100, 0.35, 0.05, 2 * 0.05 / (0.35**2 + 0.05**2), 1.0)
    command = tracker.propose(0.0, found)
    assert command is not None and command.angular_rad_s > 0
    assert command.angular_rad_s == pytest.approx(command.linear_m_s * found.curvature_1_m)
    lost = PathEstimate(0.1, False)
    held = tracker.propose(0.2, lost)
    assert held is not None and held.reason == "hold"
    assert tracker.propose(0.3, lost) is None
    assert not math.isnan(command.linear_m_s)
