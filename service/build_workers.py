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
"""

from __future__ import annotations

import importlib
import logging
import mmap
import os
import pickle
import socket
import subprocess
import sys
import threading
from collections import OrderedDict
from multiprocessing.connection import Connection
from typing import Any, Callable

import numpy as np

from core import CrowdField, Roadmap, RoadmapParams, build_roadmap
from core.roadmap import roadmap_from_parts, roadmap_parts
from service import memory

log = logging.getLogger("crowdpath")

Progress = Callable[[str, float], None]

#: Fields a worker keeps between builds (most recent first), so that builds of several
#: roadmaps of one field send its grids once.
FIELDS_PER_WORKER = 2

#: Seconds between the repeats of a build's last progress report (see _Worker.build).
HEARTBEAT_SECONDS = 0.1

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


class BuildWorkers:
    """Up to ``processes`` roadmap builds at once, each in a worker process of its own.

    :meth:`build` is a drop-in for :func:`core.build_roadmap` (same arguments, an equal
    roadmap) that blocks the calling thread without holding the GIL while the worker
    builds. Workers start on first use and are kept for later builds."""

    def __init__(self, processes: int) -> None:
        self.processes = processes
        self._slots = threading.BoundedSemaphore(processes)
        self._idle: list[_Worker] = []
        self._workers: set[_Worker] = set()  # idle and building
        self._lock = threading.Lock()
        self._closed = False

    def build(self, field_: CrowdField, params: RoadmapParams = RoadmapParams(),
              progress: Progress | None = None) -> Roadmap:
        """Build the roadmap of ``field_`` and ``params`` in a worker process, reporting
        ``progress(stage, fraction)`` as :func:`core.build_roadmap` does. Errors of the build
        (a :class:`core.PlanningError`, say) are raised here as they were there; a worker
        that dies raises :class:`BuildProcessDied`. If ``progress`` raises (a cancelled
        request), the worker is killed and the exception goes on."""
        with self._slots:
            worker = self._take()
            try:
                rm = worker.build(field_, params, progress)
            except BaseException:
                if not worker.clean:
                    self._forget(worker)
                    worker = None
                raise
            finally:
                if worker is not None:
                    self._give_back(worker)
            return rm

    def start(self) -> None:
        """Start one worker ahead of the first build (it loads its kernels meanwhile)."""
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
        """Stop the idle workers (a running build's worker is stopped when it ends)."""
        with self._lock:
            self._closed = True
            idle, self._idle = self._idle, []
            self._workers.difference_update(idle)
        for worker in idle:
            worker.stop()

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

    def _forget(self, worker: "_Worker") -> None:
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
        self.fields: OrderedDict[str, None] = OrderedDict()  # digests the worker holds
        self.clean = True  # False while a build's answer is still in the pipe

    def alive(self) -> bool:
        return self.process.poll() is None

    def build(self, field_: CrowdField, params: RoadmapParams,
              progress: Progress | None) -> Roadmap:
        self.clean = False
        if field_.digest not in self.fields:
            self._send(("field", field_.digest, field_))
        _keep_recent(self.fields, field_.digest, None)
        self._send(("build", field_.digest, params))
        last: tuple[str, float] | None = None
        while True:
            # Between the worker's reports (a stage can take seconds), the last one is given
            # again now and then, so that a request that gave up (its progress callback
            # raises) kills the worker within a beat, not at the next stage.
            while progress is not None and last is not None and last[1] < 1.0 \
                    and not self._ready(HEARTBEAT_SECONDS):
                progress(*last)
            message = self._receive()
            kind = message[0]
            if kind == "progress":
                last = (message[1], message[2])
                if progress is not None:
                    progress(*last)
            elif kind == "error":
                self.clean = True
                raise _rebuilt_exception(*message[1:])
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


def _rebuilt_exception(module: str, name: str, message: str,
                       attributes: dict[str, Any]) -> BaseException:
    """The worker's exception as an instance of its own class, made without calling its
    ``__init__`` (whose signature pickling cannot know), with the same message and
    attributes; a class that cannot be found becomes a RuntimeError with the message."""
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return RuntimeError(f"{name}: {message}")
    if not (isinstance(cls, type) and issubclass(cls, BaseException)):
        return RuntimeError(f"{name}: {message}")
    exc = cls.__new__(cls)
    BaseException.__init__(exc, message)
    exc.__dict__.update(attributes)
    return exc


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
            conn.send(("error", type(exc).__module__, type(exc).__qualname__, str(exc),
                       _plain_attributes(exc)))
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


def _plain_attributes(exc: BaseException) -> dict[str, Any]:
    """The exception's attributes that survive pickling (core errors keep plain data)."""
    kept = {}
    for key, value in vars(exc).items():
        try:
            pickle.dumps(value)
        except Exception:  # noqa: BLE001
            continue
        kept[key] = value
    return kept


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
