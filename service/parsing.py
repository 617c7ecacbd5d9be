"""Large request bodies parsed in worker processes, so that the event loop keeps answering.

orjson parses a whole document, and pydantic validates a whole model, holding the GIL:
on threads, two 12 MiB field bodies parsed at once stalled the event loop for 475 ms (about
36 ms a MiB), long enough for a health check behind HAProxy (``inter 1s fall 2``) to fail
and for warm plans to wait. Bodies over :data:`PROCESS_BODY_BYTES` are parsed and
validated in a small pool of worker processes instead; what comes back (validated models,
numpy grids, tracks as arrays) is cheap to unpickle. Errors come back as the same
exceptions (:mod:`service.process_errors`), so their problem details are the same.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from service.problems import ServiceError
from service.process_errors import exception_parts, rebuilt_exception

log = logging.getLogger("crowdpath")

#: Bodies up to this many bytes are parsed in the serving process (a stall of a few tens of
#: milliseconds at most); larger ones in the parse processes.
PROCESS_BODY_BYTES = 1 << 20

#: Seconds a client is told to wait after the parse process died under a body.
PARSE_RETRY_AFTER = 5

T = TypeVar("T")


class ParsePool:
    """Up to ``processes`` worker processes that run parse functions on large bodies
    (started on first use); with 0, everything is parsed in the calling thread."""

    def __init__(self, processes: int) -> None:
        self.processes = processes
        self._executor: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._closed = False
        self.offloaded = 0  # bodies parsed in a worker process so far (for operators, tests)

    def run(self, parse: Callable[..., T], body: bytes, *args: Any) -> T:
        """``parse(body, *args)``, in a worker process if ``body`` is larger than
        :data:`PROCESS_BODY_BYTES` (blocking, without holding the GIL while it waits).
        ``parse`` and ``args`` must pickle: module-level functions and plain data. Its
        exceptions are raised here as they were there; a worker that dies under the body
        (killed for memory, say) is a 503 problem with Retry-After."""
        if self.processes == 0 or len(body) <= PROCESS_BODY_BYTES:
            return parse(body, *args)
        executor = self._pool()
        self.offloaded += 1
        try:
            failed, value = executor.submit(_parse_in_worker, parse, body, args).result()
        except BrokenProcessPool:
            self._replace(executor)
            raise ServiceError(
                503, "overloaded", "Body parser stopped",
                "the process parsing this request's body stopped (most likely out of "
                "memory); retry after the time in Retry-After, or send a smaller body",
                headers={"Retry-After": str(PARSE_RETRY_AFTER)}, reason="parser_stopped"
            ) from None
        if failed:
            raise rebuilt_exception(*value)
        return value

    def close(self) -> None:
        """Stop the worker processes (a parse in progress ends with them)."""
        with self._lock:
            self._closed = True
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)

    def _pool(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise ServiceError(503, "overloaded", "Shutting down",
                                   "the service is shutting down; retry on another replica",
                                   headers={"Retry-After": str(PARSE_RETRY_AFTER)})
            if self._executor is None:
                # spawn: the server has threads, and a forked child would inherit their locks.
                # (No max_tasks_per_child: on CPython 3.11 a worker retiring at its limit
                # while parses are queued leaves them waiting for ever, gh-115634.)
                self._executor = ProcessPoolExecutor(
                    self.processes, mp_context=multiprocessing.get_context("spawn"),
                    initializer=_lower_priority)
            return self._executor

    def _replace(self, broken: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._executor is broken:
                self._executor = None
        broken.shutdown(wait=False, cancel_futures=True)
        log.warning("a body parse process stopped; the next large body starts a new one")


def _parse_in_worker(parse: Callable[..., Any], body: bytes,
                     args: tuple[Any, ...]) -> tuple[bool, Any]:
    """(False, result) or (True, the exception's parts): a worker's side of :meth:`run`."""
    try:
        return False, parse(body, *args)
    except Exception as exc:  # noqa: BLE001 - every error goes back to the server
        return True, exception_parts(exc)


def _lower_priority() -> None:
    """Parse behind the server's own work (a large body must not slow every warm plan), and
    be the kernel's first choice when memory runs out (a parse dies, not the server)."""
    try:
        os.nice(5)
    except OSError:
        pass
    try:
        with open("/proc/self/oom_score_adj", "w") as adj:
            adj.write("1000")
    except OSError:
        pass
