"""``dsse serve --workers N``: uvicorn's supervisor, each worker on its own listening socket.

uvicorn's supervisor runs N worker processes and restarts one that dies, but they share
one listening socket bound by the parent. The worker whose event loop wakes first then
accepts every connection waiting (asyncio accepts up to its backlog at once), so a
client's burst of keep-alive connections lands on one worker while the others idle: two
workers served 98 requests a second in one run and 313 in the next. Here each worker
binds its own socket with ``SO_REUSEPORT`` and the kernel spreads the connections over
the workers by their address hash; the parent holds no listening socket (one nobody
accepts on would strand the connections hashed to it).
"""

from __future__ import annotations

import os
import socket
import sys

import uvicorn
from uvicorn.config import STARTUP_FAILURE
from uvicorn.supervisors import multiprocess


def reuse_port_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port) that other processes may bind too."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def port_free(host: str, port: int) -> str:
    """Why the workers should not listen on (host, port); "" when they can.

    The port must be free: bound without ``SO_REUSEPORT``, so that a server already
    listening there (another ``dsse serve --workers`` too, whose sockets would otherwise
    admit ours into their group and share its connections) is found.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            return exc.strerror or str(exc)
    return ""


class ReusePortWorker(multiprocess.Process):
    """A uvicorn worker process that listens on a socket of its own."""

    def target(self, sockets: list[socket.socket] | None = None) -> None:  # pragma: no cover
        """In the worker: bind, then serve (what uvicorn's worker does with its socket)."""
        try:
            sock = reuse_port_socket(self.config.host, self.config.port)
        except OSError as exc:
            print(f"worker {os.getpid()}: cannot listen: {exc}", file=sys.stderr)
            sys.exit(STARTUP_FAILURE)
        super().target([sock])


def run_workers(config: uvicorn.Config) -> None:
    """Supervise ``config.workers`` workers until a signal stops them (uvicorn's supervisor)."""
    # Every worker it starts, first or replacement, is made by this module-level name.
    multiprocess.Process = ReusePortWorker  # type: ignore[misc]
    multiprocess.Multiprocess(config, sockets=[]).run()
