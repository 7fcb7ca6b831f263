"""The application's error tree. Each error is also a builtin (``ConfigError`` is a ``ValueError``).

A :class:`UsageError` (bad config, world, argument) makes the CLI exit with status 2 and a
one-line message; anything else is a fault.
"""

from __future__ import annotations


class RobotError(Exception):
    """Base of the application's errors."""


class UsageError(RobotError):
    """Bad input from the user: exit status 2, one line, no traceback unless ``--debug``."""


class ConfigError(UsageError, ValueError):
    """A config file, key or value is wrong; the message names the file, the key, the value
    and what is allowed."""


class SafetyError(RobotError, RuntimeError):
    """The safety layer could not be set up (the robot must not move)."""
