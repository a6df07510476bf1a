"""systemd's notify protocol: one datagram of `KEY=value` lines to $NOTIFY_SOCKET.

sd_notify(3) documents the protocol as stable; a leading "@" names a socket in the abstract
namespace.  Outside systemd (no $NOTIFY_SOCKET) every call does nothing.  The variables are
taken out of os.environ when the notifier is made, so child processes do not inherit them
and cannot notify in the daemon's name.
"""

from __future__ import annotations

import os
import socket

__all__ = ["Notifier"]


class Notifier:
    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.pop("NOTIFY_SOCKET", "")
        usec = env.pop("WATCHDOG_USEC", "")
        pid = env.pop("WATCHDOG_PID", "")
        self.address: str | None = None
        self._sock: socket.socket | None = None
        if addr and (addr.startswith("/") or addr.startswith("@")):
            self.address = "\0" + addr[1:] if addr.startswith("@") else addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        # the watchdog applies to us when WATCHDOG_PID is unset or names this process
        self.watchdog_s: float | None = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) / 1e6

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, **fields: object) -> bool:
        """Send KEY=value lines (keys upper-cased); False outside systemd or on failure."""
        if self._sock is None or self.address is None:
            return False
        msg = "\n".join(f"{k.upper()}={str(v).replace(chr(10), ' ')}" for k, v in fields.items())
        try:
            self._sock.sendto(msg.encode(), self.address)
            return True
        except OSError:
            return False

    def ready(self, status: str = "") -> bool:
        return self.send(ready=1, **({"status": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.send(status=text)

    def watchdog(self) -> bool:
        return self.send(watchdog=1)

    def stopping(self, status: str = "") -> bool:
        return self.send(stopping=1, **({"status": status} if status else {}))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
