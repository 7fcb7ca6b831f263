"""Settings and shared fixtures for the whole test suite.

Tests marked ``hw`` need the robot itself (a Pi 4 with the camera, the HC-SR04 and the
motor bridge wired up) and run only with ``ROBOT_HW_TESTS=1``. Anywhere else they are
deselected at collection, not skipped: a normal run reports only what it ran.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from gpiozero.pins.mock import MockFactory, MockPWMPin

from tests.worlds_fixture import ROOM

#: the environment variable that turns the hardware tests on, and the value that does
HW_TESTS_ENV = "ROBOT_HW_TESTS"


def hw_tests_enabled() -> bool:
    """True on the robot, when ``ROBOT_HW_TESTS=1`` asks for the hardware tests."""
    return os.environ.get(HW_TESTS_ENV) == "1"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Deselect every ``hw`` test unless ``ROBOT_HW_TESTS=1``; with it, deselect nothing."""
    if hw_tests_enabled():
        return
    hardware = [item for item in items if item.get_closest_marker("hw") is not None]
    if hardware:
        config.hook.pytest_deselected(items=hardware)
        items[:] = [item for item in items if item.get_closest_marker("hw") is None]


def _fresh_factory(factory: MockFactory) -> Iterator[MockFactory]:
    try:
        yield factory
    finally:
        factory.reset()
        factory.close()


@pytest.fixture
def mock_factory() -> Iterator[MockFactory]:
    """A fresh gpiozero ``MockFactory`` for one test, handed to each device as its
    ``pin_factory`` (never set as gpiozero's global default), reset and closed afterwards."""
    yield from _fresh_factory(MockFactory())


@pytest.fixture
def mock_pwm_factory() -> Iterator[MockFactory]:
    """The same with PWM-capable pins (``MockPWMPin``), as in gpiozero's own output-device
    tests, for the motor drivers. gpiozero keeps a pin PWM-capable or not for its life, so the
    sonar's ``MockTriggerPin`` needs the plain factory."""
    yield from _fresh_factory(MockFactory(pin_class=MockPWMPin))


@pytest.fixture(autouse=True)
def _card_latency_measured_quickly(monkeypatch: pytest.MonkeyPatch) -> None:
    """A model card's latency is measured in a fresh interpreter, in rounds spread out in time
    (``LATENCY_IN_SUBPROCESS``, ``LATENCY_PAUSE_S``), for a real model on a noisy host; the
    tests' tiny trainings time nothing that matters, so they measure in-process without
    waiting (tests/test_inference.py runs the separate process once)."""
    import robot.learn.common

    monkeypatch.setattr(robot.learn.common, "LATENCY_PAUSE_S", 0.0)
    monkeypatch.setattr(robot.learn.common, "LATENCY_IN_SUBPROCESS", False)


@pytest.fixture
def room(tmp_path: Path) -> Path:
    """The closed-loop tests' world (:data:`tests.worlds_fixture.ROOM`) as a TOML file."""
    path = tmp_path / "room.toml"
    path.write_text(ROOM)
    return path
