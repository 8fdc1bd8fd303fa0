"""This process's own TCP sockets, seen from the outside: Zenoh's linger, switched off.

Zenoh 1.10 sets ``SO_LINGER`` to 10 s on every TCP link it opens or accepts
(``zenoh-link-tcp``: ``TCP_LINGER_TIMEOUT``, fixed when Zenoh is built, no config key). On Linux a
close() of a socket that still has unsent data then blocks the calling thread until the data is
acknowledged or 10 s have passed, whether or not the socket is non-blocking. Towards a host that
was cut off, nothing is ever acknowledged: when the lease closes that link, the thread that drops
the socket (a worker of the runtime that also reads every other link) sleeps in close() for 10 s,
and the router forwards nothing to anyone meanwhile (docs/hosts.md, "Partitions": host B's robots
went about 10 s without the world). With the linger off, close() returns at once and the kernel
goes on sending, or giving up, in the background (an orphaned socket: ``tcp_orphan_retries``), as
it does for any socket closed without linger; data of a healthy link is still delivered.

:class:`Unlinger` is a daemon thread that looks at this process's sockets every ``period_s``
(``/proc/self/fd``; Linux only, a no-op elsewhere) and switches off the linger of every TCP socket
that has one. Zenoh sets it right after a link is made, and a dead link is closed at the earliest
a lease (2 s for the project's routers) later.
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import threading

log = logging.getLogger(__name__)

__all__ = ["unlinger_tcp_sockets", "Unlinger"]

_LINGER_OFF = struct.pack("ii", 0, 0)


def unlinger_tcp_sockets(fd_dir: str = "/proc/self/fd") -> int:
    """Switch off ``SO_LINGER`` on each of this process's TCP sockets that has it on; returns how
    many it switched. A socket is reached through a duplicate of its descriptor (the option is
    the socket's, shared by every descriptor of it); the duplicate is closed again, which never
    closes the socket while its owner holds it."""
    try:
        names = os.listdir(fd_dir)
    except OSError:
        return 0
    n = 0
    for name in names:
        try:
            if not os.readlink(f"{fd_dir}/{name}").startswith("socket:"):
                continue
            dup = os.dup(int(name))
        except (OSError, ValueError):  # closed meanwhile, or listdir's own descriptor
            continue
        try:
            s = socket.socket(fileno=dup)
        except OSError:
            os.close(dup)
            continue
        try:
            if s.type == socket.SOCK_STREAM and s.family in (socket.AF_INET, socket.AF_INET6):
                on, _secs = struct.unpack("ii", s.getsockopt(socket.SOL_SOCKET, socket.SO_LINGER, 8))
                if on:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _LINGER_OFF)
                    n += 1
        except OSError:
            pass
        finally:
            s.close()
    return n


class Unlinger:
    """A daemon thread running :func:`unlinger_tcp_sockets` every ``period_s`` until :meth:`stop`."""

    def __init__(self, period_s: float = 0.2) -> None:
        self.period_s = period_s
        self.switched = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "Unlinger":
        if not os.path.isdir("/proc/self/fd"):
            log.debug("no /proc/self/fd: Zenoh's TCP linger stays on")
            return self
        self._thread = threading.Thread(target=self._run, name="unlinger", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            k = unlinger_tcp_sockets()
            if k:
                self.switched += k
                log.debug("TCP linger switched off on %d socket(s)", k)
            self._stop.wait(self.period_s)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
