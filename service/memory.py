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
