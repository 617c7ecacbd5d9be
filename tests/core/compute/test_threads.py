"""The process's helper threads: every run called once, the caller back only when all are
done, errors passed on, and a forked child served by threads of its own."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from core.compute.threads import helpers, in_parallel


def test_every_run_is_called_once_and_all_are_done_on_return():
    calls: list[int] = []
    lock = threading.Lock()

    def run(k: int) -> None:
        time.sleep(0.01 * (5 - k))  # the later runs finish first
        with lock:
            calls.append(k)

    in_parallel(*[lambda k=k: run(k) for k in range(5)])
    assert sorted(calls) == list(range(5))


def test_the_first_runs_error_comes_after_the_others_are_done():
    done = threading.Event()

    def first() -> None:
        raise ValueError("first")

    def second() -> None:
        time.sleep(0.05)
        done.set()

    with pytest.raises(ValueError, match="first"):
        in_parallel(first, second)
    assert done.is_set()  # nothing still writes into the caller's arrays


def test_a_helpers_error_is_raised_to_the_caller():
    def failing() -> None:
        raise KeyError("helper")

    with pytest.raises(KeyError, match="helper"):
        in_parallel(lambda: None, failing)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_forked_child_starts_helpers_of_its_own():
    """A child forked after the helpers started (its copy of the pool has no threads) gets
    new ones instead of waiting forever."""
    out = np.zeros(2)
    in_parallel(lambda: out.__setitem__(0, 1.0), lambda: out.__setitem__(1, 1.0))
    parent_pool = helpers()
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: answers 1 if both runs ran on a pool of its own, within 60 s
        try:
            signal.alarm(60)
            mine = np.zeros(2)
            in_parallel(lambda: mine.__setitem__(0, 2.0), lambda: mine.__setitem__(1, 2.0))
            ok = helpers() is not parent_pool and mine.tolist() == [2.0, 2.0]
            os.write(write, b"1" if ok else b"0")
        finally:
            os._exit(0)
    os.close(write)
    answer = os.read(read, 1)
    os.close(read)
    os.waitpid(pid, 0)
    assert answer == b"1"
