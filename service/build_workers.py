"""Roadmap builds in worker processes, so that a build neither stalls the server nor kills it.

Sampling, the neighbour search and the collision checks of a build spend much of their time
in numpy and shapely calls that hold the GIL: in the serving process they delay every other
request, health checks included, by tens to hundreds of milliseconds at a time. Here each
build runs in one of a few long-lived worker processes (new interpreters, never forks of
the threaded server), which sends its progress back as it goes and then the
roadmap's arrays in an anonymous shared file (memfd) whose descriptor goes over the socket:
the server maps it and copies nothing.

Workers run at a lower CPU priority than the server (nice 5), so that on a busy machine a
build waits for the requests rather than the other way round. A worker that dies (killed by
the kernel for memory, or by anyone) fails only the build it was running (:class:`BuildProcessDied`); the next build gets a new worker. A worker asks the
kernel to kill it before the server when memory runs out. A build whose request gave up
(its progress callback raises) has its worker killed at once rather than waited for.

Builds wait for a worker in one queue shared fairly by the tenants (:class:`BuildWorkers`):
each build is a handle that every request for the same roadmap waits on, polling its own
cancellation, so a tenant's queued builds never stand before another tenant's first, a
request that gives up frees its thread at once, and a build nobody waits for any more is
dropped (queued) or stopped (running). With ``processes`` 0 the same queue runs builds on
threads of the server.
"""

from __future__ import annotations

import logging
import mmap
import os
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Hashable
from concurrent.futures import Future
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from multiprocessing.connection import Connection
from typing import Any, Callable

import numpy as np

from core import CancelledError, CrowdField, Roadmap, RoadmapParams, build_roadmap
from core.roadmap.prm import roadmap_from_parts, roadmap_parts
from service import memory
from service.problems import ServiceError
from service.process_errors import exception_parts, rebuilt_exception

log = logging.getLogger("crowdpath")

Progress = Callable[[str, float], None]

#: Fields a worker keeps between builds (most recent first), so that builds of several
#: roadmaps of one field send its grids once.
FIELDS_PER_WORKER = 2

#: Seconds between the repeats of a build's last progress report (see _Worker.build).
HEARTBEAT_SECONDS = 0.1

#: Builds whose waiters all left them running for someone to come back (KeepBuilding) that
#: are kept, once ended, until that one does.
KEPT_BUILDS = 8

#: Seconds a worker is given to stop when the workers are closed, before it is killed.
STOP_SECONDS = 2.0


class BuildProcessDied(RuntimeError):
    """The worker process building a roadmap ended before it answered (``exit_code`` is
    the process's, negative for the signal that killed it, e.g. -9 for the kernel's
    out-of-memory killer)."""

    def __init__(self, exit_code: int | None) -> None:
        how = ("was killed by signal %d (the kernel does this when memory runs out)"
               % -exit_code if exit_code is not None and exit_code < 0
               else f"exited with code {exit_code}")
        super().__init__(f"the roadmap build's worker process {how}")
        self.exit_code = exit_code


class KeepBuilding(CancelledError):
    """Raised by a waiter's progress callback or check to stop waiting for a build that must
    go on all the same: someone else (an explicit build that joined a plan's build) waits for
    it again under the same key, and finds it running or, if it ended meanwhile, its result."""


class BuildTooSlow(RuntimeError):
    """A build ran longer than ``max_build_seconds`` and was stopped."""

    def __init__(self, seconds: float) -> None:
        super().__init__(f"the roadmap build ran longer than {seconds:g} s")
        self.seconds = seconds


@dataclass(eq=False)
class _Handle:
    """One build shared by everyone waiting for it: queued in its tenant's lane, then run
    by a build slot, then done (or dropped before it ran, when its last waiter left)."""

    tenant: str
    key: Hashable | None
    field_: CrowdField
    params: RoadmapParams
    future: Future = dataclass_field(default_factory=Future)
    events: list = dataclass_field(default_factory=list)  # (stage, fraction), in order
    waiters: int = 0
    state: str = "queued"  # queued -> running -> done, or queued -> dropped
    stop: bool = False  # its last waiter left: stop it at its next check
    detached: bool = False  # its last waiter left it running for someone to come back
    changed: threading.Condition = dataclass_field(default_factory=threading.Condition)


class BuildWorkers:
    """Roadmap builds shared fairly between tenants: a few build slots (``processes`` worker
    processes, or, with 0, ``in_process_slots`` threads of this process running
    ``in_process``) take queued builds tenant by tenant.

    A build is a shared handle: requests for the same ``key`` wait for one build. The next
    build a free slot takes is the oldest of the tenant with the fewest builds running
    (among equals the one served longest ago), so a tenant's queued builds never stand
    between another tenant and its first place in line. A tenant may have at most
    ``running_per_tenant`` builds running (None: any free slot while no other tenant waits)
    and ``waiting_per_tenant`` queued; beyond, a 429 problem. A waiter polls its
    ``check`` (a cancelled request raises there) every :data:`HEARTBEAT_SECONDS`; when the
    last waiter of a build leaves, a queued build is dropped (no worker is touched) and a
    running one stopped (its worker process killed, the next build starts a new one). A
    build running longer than ``max_seconds`` is stopped and raises :class:`BuildTooSlow`.

    :meth:`build` is a drop-in for :func:`core.build_roadmap` (same arguments, an equal
    roadmap) that blocks the calling thread without holding the GIL meanwhile."""

    def __init__(self, processes: int, in_process: Callable[..., Roadmap] | None = None,
                 in_process_slots: int = 2, running_per_tenant: int | None = None,
                 waiting_per_tenant: int = 8, max_seconds: float | None = None) -> None:
        self.processes = processes
        self.slots = processes or in_process_slots
        self.running_per_tenant, self.waiting_per_tenant = running_per_tenant, waiting_per_tenant
        self.max_seconds = max_seconds
        self._in_process = in_process or build_roadmap
        self._lanes: dict[str, deque[_Handle]] = {}  # the non-empty ones
        self._running: Counter[str] = Counter()
        self._served: dict[str, int] = {}  # turn at which a tenant's build was last taken
        self._turn = 0
        self._handles: dict[Hashable, _Handle] = {}  # queued or running, by key
        self._kept: OrderedDict[Hashable, _Handle] = OrderedDict()  # ended, left detached
        self._cond = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._idle: list[_Worker] = []
        self._workers: set[_Worker] = set()  # idle and building
        self._lock = threading.Lock()
        self._closed = False

    def build(self, field_: CrowdField, params: RoadmapParams = RoadmapParams(),
              progress: Progress | None = None, *, tenant: str = "",
              key: Hashable | None = None, check: Callable[[], None] | None = None) -> Roadmap:
        """Build (or wait for the build of) the roadmap of ``field_`` and ``params`` for
        ``tenant``, reporting ``progress(stage, fraction)`` as :func:`core.build_roadmap`
        does, in order, with the last report repeated every beat. Requests with the same
        ``key`` share one build. Errors of the build (a :class:`core.PlanningError`, say)
        are raised here as they were there; a worker that dies raises
        :class:`BuildProcessDied`, one too slow :class:`BuildTooSlow`. If ``progress`` or
        ``check`` raises, this waiter leaves (the build stops if it was the last, unless
        the exception is :class:`KeepBuilding`) and the exception goes on."""
        handle = self._join(tenant, key, field_, params)
        seen = 0
        stop = True
        try:
            while True:
                with handle.changed:
                    if len(handle.events) == seen and not handle.future.done():
                        handle.changed.wait(HEARTBEAT_SECONDS)
                    events, done = handle.events[seen:], handle.future.done()
                if progress is not None:
                    for event in events:
                        progress(*event)
                    if not events and seen and handle.events[seen - 1][1] < 1.0 and not done:
                        progress(*handle.events[seen - 1])  # a beat: a waiter that gave up
                seen += len(events)
                if done:
                    stop = False
                    return handle.future.result()
                if check is not None:
                    check()
        except KeepBuilding:
            stop = False
            raise
        finally:
            if self._leave(handle, stop) and self.processes:
                # Its slot kills the worker within a beat: wait for that, so that a build
                # given up is over (its memory and CPU freed) when its waiter is.
                futures_wait([handle.future], STOP_SECONDS)

    def pending(self, tenant: str | None = None) -> tuple[int, int]:
        """(running, queued) builds: the tenant's, or everyone's."""
        with self._cond:
            if tenant is not None:
                return self._running[tenant], len(self._lanes.get(tenant, ()))
            return self._running.total(), sum(len(lane) for lane in self._lanes.values())

    def start(self) -> None:
        """Start one worker ahead of the first build (it loads its kernels meanwhile)."""
        if not self.processes:
            return
        with self._lock:
            if self._closed or self._workers:
                return
            worker = _Worker()
            self._workers.add(worker)
            self._idle.append(worker)

    def worker_pids(self) -> list[int]:
        """Process ids of the live workers, idle or building (for operators and tests)."""
        with self._lock:
            return [w.process.pid for w in self._workers if w.alive()]

    def close(self) -> None:
        """Drop the queued builds and stop the idle workers (a running build's worker is
        stopped when it ends)."""
        with self._cond:
            self._closed = True
            dropped = [h for lane in self._lanes.values() for h in lane]
            self._lanes.clear()
            self._cond.notify_all()
        for handle in dropped:
            handle.state = "dropped"
            if handle.future.set_running_or_notify_cancel():
                handle.future.set_exception(CancelledError("the service is shutting down"))
        with self._lock:
            idle, self._idle = self._idle, []
            self._workers.difference_update(idle)
        for worker in idle:
            worker.stop()

    # -- the queue ---------------------------------------------------------------------------
    def _join(self, tenant: str, key: Hashable | None, field_: CrowdField,
              params: RoadmapParams) -> _Handle:
        """The build of ``key`` to wait for: the one queued or running, or one that ended
        after its waiters left it detached, or a new one queued in the tenant's lane (a 429
        if the tenant has ``waiting_per_tenant`` queued already)."""
        with self._cond:
            if self._closed:
                raise CancelledError("the service is shutting down")
            if key is not None:
                handle = self._handles.get(key) or self._kept.pop(key, None)
                if handle is not None and not handle.stop:
                    handle.waiters += 1
                    handle.detached = False
                    return handle
            waiting = len(self._lanes.get(tenant, ()))
            if waiting >= self.waiting_per_tenant:
                raise ServiceError(
                    429, "too_many_builds", "Too many roadmap builds",
                    f"this key's tenant already has {waiting} roadmap builds waiting for a "
                    f"build worker, the most allowed (max_waiting_builds_per_tenant = "
                    f"{self.waiting_per_tenant}); retry after the time in Retry-After, or "
                    "build fewer roadmaps at once", headers={"Retry-After": "5"},
                    limit="builds waiting for a build worker per tenant",
                    maximum=self.waiting_per_tenant, actual=waiting)
            handle = _Handle(tenant, key, field_, params, waiters=1)
            self._lanes.setdefault(tenant, deque()).append(handle)
            if key is not None:
                self._handles[key] = handle
            self._cond.notify()
            while len(self._threads) < self.slots:  # started on first use, as a pool's
                thread = threading.Thread(target=self._serve, daemon=True,
                                          name=f"build-slot-{len(self._threads)}")
                self._threads.append(thread)
                thread.start()
            return handle

    def _leave(self, handle: _Handle, stop: bool) -> bool:
        """A waiter stopped waiting: if it was the last, a queued build is dropped, a
        running one stopped (``stop``) or left to run detached for someone to come back.
        True if a running build was asked to stop."""
        with self._cond:
            handle.waiters -= 1
            if handle.waiters > 0 or handle.state in ("done", "dropped"):
                return False
            if not stop:
                handle.detached = True
                return False
            if handle.state == "queued":
                lane = self._lanes[handle.tenant]
                lane.remove(handle)
                if not lane:
                    del self._lanes[handle.tenant]
                handle.state = "dropped"
                self._forget(handle)
                return False
            handle.stop = True  # its slot sees it within a beat and kills its worker
            return True

    def _forget(self, handle: _Handle) -> None:
        if handle.key is not None and self._handles.get(handle.key) is handle:
            del self._handles[handle.key]

    def _pick(self) -> str | None:
        """The tenant whose build goes next, or None (lock held)."""
        allowed = [t for t in self._lanes if self.running_per_tenant is None
                   or self._running[t] < self.running_per_tenant]
        if not allowed:
            return None
        return min(allowed, key=lambda t: (self._running[t], self._served.get(t, -1)))

    def _serve(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (tenant := self._pick()) is None:
                    self._cond.wait()
                if self._closed:
                    return
                lane = self._lanes[tenant]
                handle = lane.popleft()
                if not lane:
                    del self._lanes[tenant]
                handle.state = "running"
                self._running[tenant] += 1
                self._turn += 1
                self._served[tenant] = self._turn
            self._run(handle)

    def _run(self, handle: _Handle) -> None:
        # The time limit counts from the build's first report, so that a new worker's
        # start (and its loading of the kernels) is not counted against the build.
        deadline: float | None = None

        def check() -> None:
            if handle.stop:
                raise CancelledError("nobody waits for this roadmap build any more")
            if deadline is not None and time.monotonic() > deadline:
                raise BuildTooSlow(self.max_seconds)

        def progress(stage: str, done: float) -> None:
            nonlocal deadline
            if deadline is None and self.max_seconds:
                deadline = time.monotonic() + self.max_seconds
            with handle.changed:
                if not handle.events or handle.events[-1] != (stage, done):
                    handle.events.append((stage, done))
                    handle.changed.notify_all()
            check()

        outcome: BaseException | None = None
        rm = None
        try:
            if self.processes:
                rm = self._in_worker(handle, progress, check)
            else:
                rm = self._in_process(handle.field_, handle.params, progress)
        except BaseException as exc:  # noqa: BLE001 - handed to every waiter
            outcome = exc
        with self._cond:
            handle.state = "done"
            self._running[handle.tenant] -= 1
            if self._running[handle.tenant] <= 0:
                del self._running[handle.tenant]
                if handle.tenant not in self._lanes:
                    self._served.pop(handle.tenant, None)
            self._forget(handle)
            if handle.detached and handle.key is not None and outcome is None:
                self._kept[handle.key] = handle  # for whoever comes back for it
                while len(self._kept) > KEPT_BUILDS:
                    self._kept.popitem(last=False)
            self._cond.notify_all()
        with handle.changed:
            if outcome is None:
                handle.future.set_result(rm)
            else:
                handle.future.set_exception(outcome)
            handle.changed.notify_all()

    def _in_worker(self, handle: _Handle, progress: Progress,
                   check: Callable[[], None]) -> Roadmap:
        worker = self._take()
        try:
            return worker.build(handle.field_, handle.params, progress, check,
                                f"{handle.tenant}/{handle.field_.digest}")
        except BaseException:
            if not worker.clean:  # stopped mid-build: its answer would still be in the pipe
                self._discard(worker)
                worker = None
            raise
        finally:
            if worker is not None:
                self._give_back(worker)

    # -- the worker processes ------------------------------------------------------------------
    def _take(self) -> "_Worker":
        with self._lock:
            while self._idle:
                worker = self._idle.pop()
                if worker.alive():
                    return worker
                worker.kill()  # died while idle: reap it
                self._workers.discard(worker)
            worker = _Worker()
            self._workers.add(worker)
            return worker

    def _give_back(self, worker: "_Worker") -> None:
        with self._lock:
            if not self._closed and worker.alive():
                self._idle.append(worker)
                return
            self._workers.discard(worker)
        worker.stop()

    def _discard(self, worker: "_Worker") -> None:
        worker.kill()
        with self._lock:
            self._workers.discard(worker)


class _Worker:
    """One worker process (``python -m service.build_workers FD``) and the server's end of
    the socket pair it was given. A plain subprocess rather than multiprocessing's spawn:
    nothing of the server's ``__main__`` is imported again in the worker."""

    def __init__(self) -> None:
        ours, theirs = socket.socketpair()
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "service.build_workers", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, close_fds=True)
        finally:
            theirs.close()
        self.sock = ours  # the roadmap arrives on it as a memfd descriptor (SCM_RIGHTS)
        self.conn = Connection(os.dup(ours.fileno()))  # messages, framed by multiprocessing
        self.fields: OrderedDict[str, None] = OrderedDict()  # tenant/digest it holds
        self.clean = True  # False while a build's answer is still in the pipe

    def alive(self) -> bool:
        return self.process.poll() is None

    def build(self, field_: CrowdField, params: RoadmapParams, progress: Progress,
              check: Callable[[], None], cache_key: str) -> Roadmap:
        """Build in this worker; ``cache_key`` names the field in the worker's cache (its
        tenant and digest: a tenant's first build of content another tenant's build sent
        pays for sending it, so that timing does not tell that someone holds it).
        ``check()`` is called every beat and ``progress`` at every report; either raising
        leaves the worker unclean (the caller kills it)."""
        self.clean = False
        if cache_key not in self.fields:
            self._send(("field", cache_key, field_))
        _keep_recent(self.fields, cache_key, None)
        self._send(("build", cache_key, params))
        while True:
            # Between the worker's reports (a stage can take seconds) the build is checked
            # every beat, so that one nobody waits for, or past its time, is stopped
            # within a beat, not at its next stage.
            while not self._ready(HEARTBEAT_SECONDS):
                check()
            message = self._receive()
            kind = message[0]
            if kind == "progress":
                progress(message[1], message[2])
            elif kind == "error":
                self.clean = True
                raise rebuilt_exception(*message[1:])
            elif kind == "built":
                _, scalars, layout, size = message
                arrays = self._receive_arrays(layout, size)
                self.clean = True
                return roadmap_from_parts(field_, params, arrays, scalars)

    def _ready(self, timeout: float) -> bool:
        """Whether a message (or the end of the pipe) is there to read within ``timeout`` s."""
        try:
            return self.conn.poll(timeout)
        except (EOFError, ConnectionResetError, OSError):
            return True  # _receive finds out what happened

    def _send(self, message: tuple) -> None:
        try:
            self.conn.send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            raise self._died() from None

    def _receive(self) -> tuple:
        try:
            return self.conn.recv()
        except (EOFError, ConnectionResetError, OSError):
            raise self._died() from None

    def _receive_arrays(self, layout: list[tuple[str, str, tuple, int]],
                        size: int) -> dict[str, np.ndarray]:
        """The arrays the worker wrote into an anonymous shared file (memfd), whose
        descriptor comes over the socket: mapped read-only, nothing copied, the mapping
        freed with the last array that uses it."""
        try:
            _, fds, _, _ = socket.recv_fds(self.sock, 1, 1)
        except (EOFError, ConnectionResetError, OSError):
            raise self._died() from None
        if len(fds) != 1:
            raise self._died()
        try:
            mapped = mmap.mmap(fds[0], max(size, 1), prot=mmap.PROT_READ) if size else b""
        finally:
            os.close(fds[0])
        return {name: np.frombuffer(mapped, dtype=np.dtype(dtype),
                                    count=int(np.prod(shape)), offset=offset).reshape(shape)
                for name, dtype, shape, offset in layout}

    def _died(self) -> BuildProcessDied:
        try:
            code = self.process.wait(5.0)
        except subprocess.TimeoutExpired:  # the pipe broke but the process lives on
            self.kill()
            code = self.process.returncode
        return BuildProcessDied(code)

    def stop(self) -> None:
        """Ask the worker to end; kill it if it does not within :data:`STOP_SECONDS`."""
        try:
            self.conn.send(("stop",))
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            pass
        try:
            self.process.wait(STOP_SECONDS)
        except subprocess.TimeoutExpired:
            pass
        self.kill()

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.conn.close()
        self.sock.close()


# -- the worker's side -----------------------------------------------------------------------

def serve(fd: int) -> None:
    """Worker process main loop on the socket ``fd``: hold the fields it is sent, build what
    it is asked, send progress, then the roadmap's scalars, array layout and raw arrays (or
    the error)."""
    _be_killed_first()
    _yield_to_the_server()
    _warm_up()
    sock = socket.socket(fileno=fd)
    conn = Connection(os.dup(fd))
    try:
        _serve(sock, conn)
    except (BrokenPipeError, ConnectionResetError, EOFError):
        pass  # the server went away (even mid-build: its next progress report finds out)


def _serve(sock: socket.socket, conn: Connection) -> None:
    fields: OrderedDict[str, CrowdField] = OrderedDict()
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return  # the server went away
        kind = message[0]
        if kind == "stop":
            return
        if kind == "field":
            _, digest, field_ = message
            _keep_recent(fields, digest, field_)
            continue
        _, digest, params = message
        # A build uses its field as recently as the server counts it (_Worker.build): both
        # sides must drop the same one when a third field arrives.
        _keep_recent(fields, digest, fields[digest])
        try:
            rm = build_roadmap(fields[digest], params,
                               lambda stage, done: conn.send(("progress", stage, done)))
        except Exception as exc:  # noqa: BLE001 - every error goes back to the server
            conn.send(("error", *exception_parts(exc)))
            continue
        arrays, scalars = roadmap_parts(rm)
        del rm
        fd, layout, size = _shared_copy(arrays)
        try:
            conn.send(("built", scalars, layout, size))
            socket.send_fds(sock, [b"m"], [fd])
        finally:
            os.close(fd)  # the server holds its own descriptor from here on
        del arrays
        memory.trim()  # a build's temporaries are several times the roadmap


def _warm_up() -> None:
    """Load the build's compiled kernels from numba's cache with a tiny build, so that the
    first real build does not pay for it (the server starts a worker before it needs one)."""
    grid = np.zeros((3, 3))
    tiny = CrowdField.from_grids((0.0, 0.0, 1.0, 1.0), grid, grid, grid, grid)
    build_roadmap(tiny, RoadmapParams(samples=64))


#: How much lower the workers' CPU priority is than the server's (nice increment). At 5 a
#: build competing for a core gets about a third of a request thread's share: on a busy
#: machine requests go first, yet a cold plan's own build is not starved (at 10, under a
#: load of 12, a 200k build took a minute to reach its second stage).
BUILD_NICENESS = 5


def _yield_to_the_server() -> None:
    """Lower this process's CPU priority, so that a build competing with the server for a
    core delays the build rather than health checks and warm plans."""
    try:
        os.nice(BUILD_NICENESS)
    except OSError:
        pass


def _be_killed_first() -> None:
    """Ask the kernel's out-of-memory killer to pick this process before the server."""
    try:
        with open(f"/proc/{os.getpid()}/oom_score_adj", "w") as f:
            f.write("1000")
    except OSError:
        pass  # not Linux, or not allowed: the build still runs


def _shared_copy(arrays: dict[str, np.ndarray]) -> tuple[int, list, int]:
    """The arrays copied into one anonymous shared file (memfd) at aligned offsets: its
    descriptor, the layout [(name, dtype, shape, offset)] and its size in bytes."""
    layout, size = [], 0
    for name, array in arrays.items():
        size = -(-size // 64) * 64  # 64-byte aligned, as numpy's own allocations
        layout.append((name, array.dtype.str, array.shape, size))
        size += array.nbytes
    fd = os.memfd_create("crowdpath-roadmap", os.MFD_CLOEXEC)
    os.ftruncate(fd, size)
    for (_, _, _, offset), array in zip(layout, arrays.values()):
        if not array.nbytes:
            continue  # nothing to write, and a view with a zero in its shape cannot be cast
        # pwrite fills the file's pages three times faster than faulting them in by a copy
        # through a mapping.
        view = memoryview(np.ascontiguousarray(array)).cast("B")
        written = 0
        while written < len(view):
            written += os.pwrite(fd, view[written:], offset + written)
    return fd, layout, size


def _keep_recent(held: OrderedDict, digest: str, value: Any) -> None:
    """Put ``digest`` first in ``held`` and drop all but the :data:`FIELDS_PER_WORKER` most
    recent: the server's record of a worker's fields and the worker's own fields follow the
    same rule, so they always agree on what the worker holds."""
    held[digest] = value
    held.move_to_end(digest, last=False)
    while len(held) > FIELDS_PER_WORKER:
        held.popitem()


if __name__ == "__main__":
    serve(int(sys.argv[1]))
