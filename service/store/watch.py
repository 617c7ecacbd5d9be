"""Whether the store can write, as its writes find out: a full disk, noticed and got over.

A store that has no room raises :class:`StoreFull` from a write. :class:`WatchedStore` wraps
a backend, notes every write's outcome in a :class:`WriteHealth` and tells its owner when a
write succeeds again, so that the service can report not-ready meanwhile (``/readyz``), log
the change once with the real error, and store what it kept in memory once there is room.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

from service.store.base import FieldStore, StoreFull

log = logging.getLogger("crowdpath")

#: The store calls that write; every other call passes through unwatched.
WRITES = frozenset(("put_field", "delete_field", "put_roadmap", "touch_roadmap",
                    "set_build_seconds", "probe_write", "put_map", "delete_map"))


class WriteHealth:
    """The outcome of the store's last write: full (since when, and why) or not."""

    def __init__(self, on_change: Callable[[bool], None] | None = None) -> None:
        self._lock = threading.Lock()
        self._on_change = on_change
        self.full_since: float | None = None
        self.reason: str | None = None

    @property
    def full(self) -> bool:
        return self.full_since is not None

    def failed(self, exc: StoreFull) -> None:
        """A write found no room: log it once, with the store's own error."""
        with self._lock:
            first = self.full_since is None
            if first:
                self.full_since = time.time()
            self.reason = str(exc)
        if first:
            log.error("the store has no room to write: %s (cause: %r); uploads answer 507, "
                      "built roadmaps stay in memory and /readyz reports not ready until a "
                      "write succeeds", exc, exc.__cause__)
            if self._on_change is not None:
                self._on_change(True)

    def succeeded(self) -> bool:
        """A write succeeded; True if the store was full until now (logged)."""
        with self._lock:
            since, self.full_since, self.reason = self.full_since, None, None
        if since is None:
            return False
        log.warning("the store can write again after %.0f s without room", time.time() - since)
        if self._on_change is not None:
            self._on_change(False)
        return True


class WatchedStore:
    """A :class:`FieldStore` whose writes report to ``health``; ``on_written`` runs (on the
    writing thread) after every successful write, probes included, e.g. to retry writes
    that failed before."""

    def __init__(self, store: FieldStore, health: WriteHealth,
                 on_written: Callable[[], None] | None = None) -> None:
        self._store, self.health, self._on_written = store, health, on_written

    def __getattr__(self, name: str) -> Any:
        method = getattr(self._store, name)
        if name not in WRITES:
            return method

        def write(*args: Any, **kwargs: Any) -> Any:
            try:
                result = method(*args, **kwargs)
            except StoreFull as exc:
                self.health.failed(exc)
                raise
            self.health.succeeded()
            if self._on_written is not None:
                self._on_written()
            return result
        return write
