"""The systemd notification protocol (``sd_notify``), for ``Type=notify`` units with a watchdog.

The service manager passes ``NOTIFY_SOCKET`` (an AF_UNIX datagram socket: a path, or an abstract
name written with a leading ``@``) and, with ``WatchdogSec=``, ``WATCHDOG_USEC`` (and
``WATCHDOG_PID``, the process it is for). Each message is one datagram of newline-separated
``KEY=VALUE`` lines (see sd_notify(3)). The daemon sends:

* ``READY=1`` once the drives are enabled (after the start-up gate), with a ``STATUS=``;
* ``WATCHDOG=1`` every ``WATCHDOG_USEC / 2``, from the loop's own progress: the notifier is one
  of the loop's record sinks (:meth:`Notifier.push`, called once per executed cycle), so the
  pings come from the cycles themselves, never from a timer thread, and a stuck or stopped loop
  stops them and the manager acts (``WatchdogSec=``). Per cycle that costs one clock read and
  one comparison; the ping itself (one non-blocking datagram) happens twice per watchdog period;
* ``STATUS=`` lines: the cycle and the deadline misses so far with each ping, the run's cycles,
  misses and skipped deadlines at its end;
* ``STOPPING=1`` when the run ends (the drives are being stopped).

No systemd library: a few lines of socket code. Nothing here raises once the notifier is made:
a failed send is counted (:attr:`Notifier.failures`) and the daemon goes on; a datagram that the
manager's queue cannot take at once is dropped, never waited for (non-blocking socket).
Stdlib only (a ground-floor module).
"""
from __future__ import annotations

import math
import os
import socket
import time
from typing import TYPE_CHECKING, Any, Callable, Mapping

from rtctrl.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np


def _address(name: str) -> str | bytes:
    """``NOTIFY_SOCKET`` as a socket address: ``@name`` is the abstract ``\\0name``."""
    return b"\0" + name[1:].encode() if name.startswith("@") else name


class Notifier:
    """A client of the service manager's notification socket ``address`` (``NOTIFY_SOCKET``).

    ``watchdog`` s (``WATCHDOG_USEC`` / 1e6) or None: then :meth:`push` pings ``WATCHDOG=1``
    every ``watchdog / 2`` (from :meth:`ready` on). ``clock`` is CLOCK_MONOTONIC by default.
    A :class:`~rtctrl.protocols.RecordSink` of the loop (it never drops a record: ``dropped`` 0).
    """

    dropped = 0

    def __init__(self, address: str, watchdog: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not address or address[0] not in "/@":
            raise ConfigError("NOTIFY_SOCKET", f"must be an absolute socket path or an @abstract name, "
                              f"got {address!r}")
        self.address = address
        self.watchdog = watchdog
        #: s between two pings (the systemd recommendation: half the watchdog)
        self.spacing = math.inf if watchdog is None else watchdog / 2.0
        self.clock = clock
        self.sent = 0
        self.pings = 0
        self.misses = 0                        # deadline misses of the cycles pushed so far
        self.failures = 0
        self.last_error = ""
        self._due = math.inf                   # no ping before READY
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setblocking(False)

    @classmethod
    def from_environ(cls, environ: Mapping[str, str] | None = None) -> Notifier | None:
        """The notifier the environment asks for, or None without ``NOTIFY_SOCKET``. The watchdog is
        ours when ``WATCHDOG_USEC`` is set and ``WATCHDOG_PID`` is unset or this process."""
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        if not address:
            return None
        watchdog = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec and (not pid or pid == str(os.getpid())):
            try:
                value = int(usec)
            except ValueError:
                value = 0
            if value <= 0:
                raise ConfigError("WATCHDOG_USEC", f"must be a positive number of microseconds, got {usec!r}")
            watchdog = value / 1e6
        return cls(address, watchdog)

    def send(self, *lines: str) -> bool:
        """Send one message of ``KEY=VALUE`` ``lines``; False (counted) when it could not be sent."""
        try:
            self._sock.sendto("\n".join(lines).encode(), _address(self.address))
        except OSError as exc:        # no manager listening, queue full (EAGAIN), ...: never stop the daemon
            self.failures += 1
            self.last_error = f"{self.address}: {exc.strerror or exc}"
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> bool:
        """``READY=1`` with ``STATUS=status``; starts the watchdog pacing."""
        self._due = self.clock() + self.spacing
        return self.send("READY=1", f"STATUS={status}")

    def status(self, status: str) -> bool:
        """``STATUS=status`` alone."""
        return self.send(f"STATUS={status}")

    def stopping(self, status: str) -> bool:
        """``STOPPING=1`` with ``STATUS=status``: the manager stops watching (no more pings)."""
        self._due = math.inf
        return self.send("STOPPING=1", f"STATUS={status}")

    def push(self, rec: np.void) -> None:
        """The loop's record of a cycle (it ran): ``WATCHDOG=1`` with ``STATUS=running: cycle k, M deadline misses``
        when a ping is due. RT-safe: a field read, a clock read and a comparison; a due ping
        adds one non-blocking datagram."""
        if rec["missed"]:
            self.misses += 1
        if self.clock() >= self._due:
            self._ping(int(rec["cycle"]))

    def _ping(self, cycle: int) -> None:
        self._due = self.clock() + self.spacing
        self.pings += 1
        self.send("WATCHDOG=1", f"STATUS=running: cycle {cycle}, {self.misses} deadline misses")

    def push_event(self, t: float, kind: str, text: str, data: dict[str, Any] | None = None) -> None:
        """Events are not the manager's business (they are recorded and published elsewhere)."""

    def close(self) -> None:
        """Nothing to flush: the loop's end is :meth:`stopping` (the socket stays open for it)."""

    def shutdown(self) -> None:
        """Close the socket (not RT)."""
        self._sock.close()
