"""Keep the process's memory close to what the caches account for (glibc only).

numpy and scipy allocate large short-lived arrays (a roadmap build's temporaries are several
times the roadmap) from many threads; glibc keeps freed pages in per-thread arenas. Fewer
arenas and a trim after builds and bursts return them to the system. Elsewhere these calls
are skipped. (The larger effect on resident memory was cached trees keeping evicted
roadmaps alive; the planner cache now drops them together.)
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading

M_ARENA_MAX = -8


def _libc():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return libc if libc is not None and hasattr(libc, "mallopt") else None


_LIBC = _libc()


def limit_arenas(count: int = 2) -> bool:
    """Cap glibc's malloc arenas; True if it applied."""
    return bool(_LIBC is not None and _LIBC.mallopt(M_ARENA_MAX, count))


def trim() -> None:
    """Return freed heap memory to the operating system."""
    if _LIBC is not None and hasattr(_LIBC, "malloc_trim"):
        _LIBC.malloc_trim(0)


class BurstTrimmer:
    """Decides when an idle moment is worth a :func:`trim`.

    A trim walks the whole heap (about a millisecond with a few hundred MB cached), so
    trimming after every request that passes through an idle pool would put that walk on
    every sequential small request. Instead the busy time of the work since the last trim
    is summed, and an idle moment trims only once it reaches ``after_busy_s``: a build or
    a large matrix (whose temporaries are what a trim returns) trims at once, small
    requests share one trim per ``after_busy_s`` of their work.
    """

    def __init__(self, after_busy_s: float = 0.05, release=trim) -> None:
        self.after_busy_s = after_busy_s
        self._release = release
        self._busy = 0.0
        self._lock = threading.Lock()

    def worked(self, seconds: float) -> None:
        """Count ``seconds`` of finished work since the last trim."""
        with self._lock:
            self._busy += seconds

    def idle(self) -> bool:
        """Trim if enough work has run since the last trim; True if it trimmed."""
        with self._lock:
            if self._busy < self.after_busy_s:
                return False
            self._busy = 0.0
        self._release()
        return True
