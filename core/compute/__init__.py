"""What every part of the library computes with: where compiled kernels are cached, the
worker threads, cancellation and byte-bounded caches.

Imported before any module that defines a kernel (``core/__init__.py`` does so first), so
that numba knows where to cache them.
"""

from core.compute.cache import ByteLRUCache, CacheStats
from core.compute.cancel import Cancellation
from core.compute.numba_cache import KernelCache, kernel_cache
from core.compute.threads import in_parallel

__all__ = ["ByteLRUCache", "CacheStats", "Cancellation", "KernelCache", "in_parallel",
           "kernel_cache"]
