"""Where the compiled kernels are cached: chosen once, when core is imported.

numba caches a ``cache=True`` kernel in the first writable place of: ``NUMBA_CACHE_DIR``,
``__pycache__`` beside the sources, the user's cache directory (``~/.cache/numba`` on Linux).
When none is writable (a system-wide install with read-only site-packages, run by a user
without a writable home, and no ``NUMBA_CACHE_DIR``) it refuses to *define* the kernel, so
``import core`` failed with ``cannot cache function ...: no locator available``. Here core's
own files get one more place, last: a temporary directory of this process, removed at exit.
The kernels then work but are compiled in every process (about a minute on two cores), which
a warning says, with the fix.

Imported by ``core/__init__.py`` before any kernel module. The choice is logged through
:mod:`logging` (logger ``core.compute.numba_cache``) and described by :func:`kernel_cache`.
"""

from __future__ import annotations

import atexit
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from numba.core import caching, config

__all__ = ["KernelCache", "kernel_cache"]

log = logging.getLogger(__name__)

#: The core package: every kernel module lives under it.
_CORE = Path(__file__).resolve().parents[1]

#: What each of numba's locators means, in the words the log uses.
_KINDS = {
    "UserProvidedCacheLocator": "NUMBA_CACHE_DIR",
    "InTreeCacheLocator": "beside the sources",
    "UserWideCacheLocator": "user's cache directory",
}


@dataclass(frozen=True)
class KernelCache:
    """Where core's compiled kernels are cached in this process.

    ``kind``: ``NUMBA_CACHE_DIR``, ``beside the sources``, ``user's cache directory``,
    ``not cached`` (a temporary directory of this process, removed at exit) or
    ``numba's locators`` (``NUMBA_CACHE_LOCATOR_CLASSES`` chooses; nothing checked).
    ``path``: the cache directory of ``core.cost``'s kernels, if known (each package of
    core has its own, of the same kind: beside its sources, or under the same root)."""

    kind: str
    path: str | None

    def describe(self) -> str:
        """Where the kernels are cached, in a few words for a log line or the CLI."""
        if self.kind == "not cached":
            return (f"not cached: compiled in every process into {self.path} (removed at "
                    "exit)")
        return f"{self.kind} ({self.path})" if self.path else self.kind


def _probe() -> None:  # a function of core's, for numba's locators to place
    pass


class _ProcessCacheLocator(caching.UserProvidedCacheLocator):
    """numba's last resort for core's own files: a temporary directory of this process."""

    directory: str | None = None

    def __init__(self, py_func, py_file) -> None:
        super().__init__(py_func, py_file)
        self._cache_path = os.path.join(self.directory or "",
                                        self.get_suitable_cache_subpath(py_file))

    @classmethod
    def from_function(cls, py_func, py_file):
        if cls.directory is None or not Path(py_file).resolve().is_relative_to(_CORE):
            return None
        # The grandparent's: the parent returns None without NUMBA_CACHE_DIR.
        return super(caching.UserProvidedCacheLocator, cls).from_function(py_func, py_file)


def _choose() -> KernelCache:
    """Find where numba will cache core's kernels; if nowhere, add the temporary place."""
    if config.CACHE_LOCATOR_CLASSES:
        log.info("compiled kernels cached where NUMBA_CACHE_LOCATOR_CLASSES says")
        return KernelCache("numba's locators", None)
    # A module with kernels stands for all of them: each package of core caches its kernels
    # beside its own sources, all in one install, so one is writable where any is.
    source = str(_CORE / "cost" / "model.py")
    tried = []
    for locator_class in caching.CacheImpl._locator_classes:
        if locator_class is _ProcessCacheLocator:
            continue
        locator = locator_class.from_function(_probe, source)
        if locator is not None:
            return KernelCache(_KINDS.get(locator_class.__name__, locator_class.__name__),
                               locator.get_cache_path())
        kind = _KINDS.get(locator_class.__name__)
        if kind is not None and (kind != "NUMBA_CACHE_DIR" or config.CACHE_DIR):
            tried.append(f"{kind} {locator_class(_probe, source).get_cache_path()}")
    try:
        directory = tempfile.mkdtemp(prefix="crowdpath-numba-")
    except OSError:  # not even a temporary directory: numba's own error at the first kernel
        log.error("no writable cache for the compiled kernels, not even a temporary "
                  "directory: set NUMBA_CACHE_DIR to a writable directory")
        return KernelCache("none", None)
    atexit.register(shutil.rmtree, directory, ignore_errors=True)
    _ProcessCacheLocator.directory = directory
    caching.CacheImpl._locator_classes.append(_ProcessCacheLocator)
    log.warning("compiled kernels are not cached: no writable place (tried %s; NUMBA_CACHE_DIR "
                "%s), so every process compiles them, about a minute on two cores, into %s; "
                "set NUMBA_CACHE_DIR to a writable directory to keep them", ", ".join(tried),
                "unset" if not config.CACHE_DIR else "not writable", directory)
    return KernelCache("not cached", directory)


_chosen = _choose()
if _chosen.kind not in ("not cached", "none"):
    log.info("compiled kernels cached: %s", _chosen.describe())
if config.CACHE_DIR and _chosen.kind != "NUMBA_CACHE_DIR":
    # numba skips a cache directory it may not write (it does not even read it).
    log.warning("NUMBA_CACHE_DIR %s is not writable, so numba ignores it (the kernels it "
                "holds too)", config.CACHE_DIR)


def kernel_cache() -> KernelCache:
    """Where core's compiled kernels are cached in this process (chosen at import)."""
    return _chosen
