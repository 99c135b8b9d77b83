"""systemd's notify protocol (sd_notify(3)): one datagram per message to ``$NOTIFY_SOCKET``.

Tiny on purpose: READY=1, STOPPING=1, WATCHDOG=1 and STATUS=… are all labd sends. Without systemd
(no ``NOTIFY_SOCKET``) every call is a no-op, so the daemon runs the same.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends sd_notify messages; a no-op when ``NOTIFY_SOCKET`` is not set."""

    def __init__(self, address: str | None = None, watchdog_usec: int | None = None) -> None:
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        if addr.startswith("@"):
            addr = "\0" + addr[1:]  # abstract namespace socket
        self._address = addr or None
        if watchdog_usec is None:
            watchdog_usec = _watchdog_usec_from_env()
        self.watchdog_usec = watchdog_usec
        self._sock: socket.socket | None = None
        if self._address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to ping: half the watchdog timeout systemd asked for (sd_watchdog_enabled(3))."""
        return None if not self.watchdog_usec else self.watchdog_usec / 2e6

    def send(self, message: str) -> bool:
        """Send one message; False (and no exception) when systemd is not listening."""
        if self._sock is None or self._address is None:
            return False
        try:
            self._sock.sendto(message.encode("utf-8"), self._address)
        except OSError:
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self, status: str = "") -> bool:
        return self.send("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def status(self, status: str) -> bool:
        return self.send(f"STATUS={status}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _watchdog_usec_from_env() -> int | None:
    text = os.environ.get("WATCHDOG_USEC", "")
    pid = os.environ.get("WATCHDOG_PID", "")
    if pid and pid != str(os.getpid()):
        return None  # meant for another process (sd_watchdog_enabled(3))
    try:
        usec = int(text)
    except ValueError:
        return None
    return usec if usec > 0 else None
