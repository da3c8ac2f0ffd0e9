"""The service manager's notification socket (systemd's sd_notify protocol, without libsystemd).

Under a unit with ``Type=notify`` systemd sets ``NOTIFY_SOCKET`` (a datagram socket, ``@name``
for the abstract namespace) and, with ``WatchdogSec=``, ``WATCHDOG_USEC``. The companion says
``READY=1`` once it hears the autopilot, ``WATCHDOG=1`` from its ticker (so a stalled event loop
is restarted; it ticks while ``--serve`` waits too), ``STATUS=`` its phase or what it waits for
(on each change), and ``STOPPING=1`` on the way out. Without the variable
every call is a no-op; a send that fails is counted, never raised (the flight goes on).
"""

from __future__ import annotations

import os
import socket

from daif_mav.link import timebase


class Notifier:
    """One process's notification socket (``environ``: the variables to read, default os.environ)."""

    def __init__(self, environ=None):
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET") or None
        self.address = None if path is None else ("\0" + path[1:] if path.startswith("@") else path)
        usec = env.get("WATCHDOG_USEC")
        try:
            self.watchdog_s = int(usec) / 1e6 if usec else None
        except ValueError:
            self.watchdog_s = None
        self.failures = 0
        self._sock: socket.socket | None = None
        self._last_watchdog_s = -1e18
        self.ready_sent = False
        self._status: str | None = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *fields: str) -> bool:
        """One notification of ``KEY=VALUE`` fields; True if it left."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)
            self._sock.sendto("\n".join(fields).encode(), self.address)
            return True
        except OSError:
            self.failures += 1
            return False

    def ready(self, status: str) -> None:
        """READY=1 (once) with a status line."""
        if not self.ready_sent:
            self.ready_sent = self.send("READY=1", f"STATUS={status}")
            self._status = status

    def status(self, status: str) -> None:
        """STATUS= (what ``systemctl status`` shows), sent only when it changed."""
        if status != self._status and self.send(f"STATUS={status}"):
            self._status = status

    def watchdog(self) -> None:
        """WATCHDOG=1 at half the watchdog period at most (call it as often as you like)."""
        if self.watchdog_s is None:
            return
        now = timebase.monotonic()
        if now - self._last_watchdog_s >= self.watchdog_s / 2.0:
            self._last_watchdog_s = now
            self.send("WATCHDOG=1")

    def stopping(self) -> None:
        self.send("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
