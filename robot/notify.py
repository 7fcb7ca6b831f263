"""systemd's notification protocol (``sd_notify(3)``): READY, WATCHDOG, STOPPING, STATUS.

The protocol is one datagram of ``KEY=VALUE`` lines to the ``AF_UNIX`` socket named by
``$NOTIFY_SOCKET`` (a path, or an abstract name written with a leading ``@``). systemd documents
it as a stable interface to be reimplemented by services that do not link libsystemd, which is
what this is: a dozen lines, no dependency, and, unlike the ``sdnotify`` package, send errors are
logged instead of silently swallowed.

Without ``$NOTIFY_SOCKET`` (not started by systemd) every call is a no-op.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address: str | bytes | None = None
        self.sent: list[str] = []
        self._sock: socket.socket | None = None
        self._failed = False
        if address:
            # an abstract socket's name starts with a NUL byte in the kernel's view
            self.address = b"\0" + address[1:].encode() if address.startswith("@") else address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines as one message; False if it could not be sent."""
        if self._sock is None:
            return False
        message = "\n".join(lines)
        try:
            self._sock.sendto(message.encode(), self.address)
        except OSError as exc:
            if not self._failed:
                log.error("sd_notify to %r failed: %s", os.environ.get("NOTIFY_SOCKET"), exc)
            self._failed = True
            return False
        self._failed = False
        self.sent.append(message)
        del self.sent[:-64]
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()


def watchdog_period_s() -> float | None:
    """The watchdog timeout systemd set for this process (``$WATCHDOG_USEC``, when
    ``$WATCHDOG_PID`` is unset or is this process), or ``None``."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r: not an integer", usec)
        return None
    return value / 1e6 if value > 0 else None
