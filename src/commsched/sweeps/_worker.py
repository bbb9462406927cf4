"""Dask preload for the workers of the embedded LocalCluster.

Ctrl-C in a terminal sends SIGINT to the whole process group, worker processes included;
they would die printing tracebacks while the client is still shutting the cluster down in
order. The client owns the interrupt (it keeps the finished parts and says how to resume),
so its workers ignore SIGINT and are stopped by the client instead.
"""

from __future__ import annotations

import signal
import threading


def dask_setup(worker) -> None:  # noqa: ARG001 - the preload interface passes the worker
    """Ignore SIGINT in this worker process (``signal`` works from the main thread only)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
