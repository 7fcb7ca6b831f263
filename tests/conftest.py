"""Settings for the whole test suite.

Tests marked ``hw`` need the robot itself (a Pi 4 with the camera, the HC-SR04 and the
motor bridge wired up) and run only with ``ROBOT_HW_TESTS=1``. Anywhere else they are
deselected at collection, not skipped: a normal run reports only what it ran.
"""

from __future__ import annotations

import os

import pytest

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
