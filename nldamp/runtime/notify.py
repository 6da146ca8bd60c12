"""sd_notify(3) for the service: READY, WATCHDOG, STOPPING over ``$NOTIFY_SOCKET``.

systemd hands a ``Type=notify`` service an AF_UNIX datagram socket in ``NOTIFY_SOCKET`` (a path,
or ``@name`` for the abstract namespace) and, with ``WatchdogSec=``, the interval in
``WATCHDOG_USEC`` (for the process ``WATCHDOG_PID``, if set). Each message is one datagram of
newline-separated ``KEY=value`` lines. Without ``NOTIFY_SOCKET`` every call does nothing, so the
same ``nldamp run`` works by hand.

:class:`LoopNotifier` is a control-loop observer: READY=1 at the loop's first RUNNING cycle (the
backends are open and the drives enabled by then), WATCHDOG=1 every half watchdog interval *from
the cycles themselves* — a loop that stalls stops pinging, and systemd restarts the service.
"""

from __future__ import annotations

import logging
import os
import socket
import time

import numpy as np

log = logging.getLogger(__name__)


class Notifier:
    """Datagrams to ``$NOTIFY_SOCKET`` (or ``address``); a no-op without one."""

    def __init__(self, address: str | None = None, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        address = address if address is not None else env.get("NOTIFY_SOCKET")
        self.address = None if not address else ("\0" + address[1:] if address.startswith("@") else address)
        self._sock: socket.socket | None = None
        if self.address is not None:
            # non-blocking: the loop's thread sends the pings; a full queue drops one, never waits
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        mine = pid is None or pid == str(os.getpid())
        #: the watchdog interval [s], None without WatchdogSec= (or when it is another process's)
        self.watchdog: float | None = int(usec) / 1e6 if usec and usec.isdigit() and int(usec) > 0 and mine else None

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, *lines: str) -> None:
        if self._sock is None or self.address is None:
            return
        try:
            self._sock.sendto("\n".join(lines).encode(), self.address)
        except OSError as exc:  # systemd gone or the socket full: the service goes on
            log.warning("sd_notify to %s failed: %s", self.address, exc)

    def ready(self, status: str) -> None:
        self.send("READY=1", f"STATUS={status}")

    def stopping(self, status: str) -> None:
        self.send("STOPPING=1", f"STATUS={status}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class LoopNotifier:
    """Observer: READY=1 at the first running cycle, WATCHDOG=1 every half interval from the cycles."""

    def __init__(self, notifier: Notifier) -> None:
        self.notifier = notifier
        self.ready = False
        self._every = None if notifier.watchdog is None else notifier.watchdog / 2
        self._last = -np.inf
        self.pings = 0

    def __call__(self, row: np.void) -> None:
        if not self.ready and str(row["state"]) == "running":
            self.ready = True
            self.notifier.ready(f"running, cycle {int(row['cycle'])}")
        if self._every is not None:
            now = time.monotonic()
            if now - self._last >= self._every:
                self._last = now
                self.notifier.send("WATCHDOG=1")
                self.pings += 1
