"""Helper threads for compiled loops that release the GIL, started once per process.

A matrix's cell reads and a roadmap build's pair scans, disc tests and arc layout split
their work in two or more runs: the calling thread does the first, helper threads the
others. Starting and joining threads on every call cost about 3 ms of a warm 100 x 100
matrix in-process (20.5 against 17.0 ms, interleaved), so the helpers live as long as the
process. Work handed to them must not itself wait on them (none of these loops does), so
they cannot deadlock; concurrent callers share them, one helper per CPU but the caller's.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Callable

__all__ = ["helpers", "in_parallel"]

_pool: tuple[int, ThreadPoolExecutor] | None = None  # (the pid that started it, the pool)
_lock = threading.Lock()


def helpers() -> ThreadPoolExecutor:
    """The process's helper threads. A forked child starts its own: threads do not survive
    a fork, and work queued to the parent's pool would wait forever."""
    global _pool
    with _lock:
        if _pool is None or _pool[0] != os.getpid():
            _pool = (os.getpid(), ThreadPoolExecutor(
                max_workers=max(1, (os.cpu_count() or 2) - 1), thread_name_prefix="helper"))
        return _pool[1]


def in_parallel(*runs: Callable[[], object]) -> None:
    """Call every run, the first on this thread and the others on the helpers, and return
    once all are done (raising the first run's error, else a helper's)."""
    pending = [helpers().submit(run) for run in runs[1:]]
    try:
        if runs:
            runs[0]()
    finally:
        wait(pending)  # none may still write into the caller's arrays once it returns
    for future in pending:
        future.result()
