"""Where the firmware writes what happened: typed values on named channels.

:class:`MemoryRecorder` keeps everything in memory for run summaries and tests. The MCAP
writer for drives on the robot implements the same :class:`Recorder` protocol.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any, Protocol


class Recorder(Protocol):
    def write(self, channel: str, t: float, value: Any) -> None:
        """Record ``value`` (a frozen dataclass or a plain tuple) on ``channel`` at loop time ``t``."""

    def close(self) -> None: ...


class MemoryRecorder:
    """Keeps every value of every channel except those in ``skip`` (by default the camera
    frames, which would take 230 kB each)."""

    def __init__(self, skip: frozenset[str] = frozenset({"frame"})) -> None:
        self.channels: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        self.skip = skip

    def write(self, channel: str, t: float, value: Any) -> None:
        if channel not in self.skip:
            self.channels[channel].append((t, value))

    def get(self, channel: str) -> list[tuple[float, Any]]:
        return self.channels.get(channel, [])

    def close(self) -> None:
        pass


class NullRecorder:
    def write(self, channel: str, t: float, value: Any) -> None:
        pass

    def close(self) -> None:
        pass
