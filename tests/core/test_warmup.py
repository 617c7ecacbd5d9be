"""Where core's compiled kernels are cached, and whether they are being loaded.

The import tests install a copy of core on a file system mounted read-only (a private mount
namespace made with ``unshare``: as root, a chmod would not stop numba from writing), with
no ``NUMBA_CACHE_DIR``, as a system-wide install run by another user is. numba then has no
cache beside the sources; ``import core`` must still work, and say through ``logging`` which
cache the kernels use.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: Run in the read-only install: import core, log at INFO, compile and call one kernel.
IMPORT_AND_CALL = """
import logging, sys
logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
sys.path.insert(0, {site!r})
import numpy as np
import core
from core.field.cells import point_cells
assert core.__file__.startswith({site!r}), core.__file__
cells = point_cells(np.array([[0.0, 0.0], [1.0, 1.0], [5.0, 5.0]]), 1.0)
print("within", cells.within(np.array([0.5, 0.5]), 1.0).tolist())
"""


def _can_mount_read_only(tmp_path: Path) -> bool:
    probe = tmp_path / "probe"
    probe.mkdir()
    done = subprocess.run(
        ["unshare", "--mount", "--propagation", "private", "sh", "-c",
         f"mount --bind {probe} {probe} && mount -o remount,bind,ro {probe} && "
         f"! touch {probe}/written 2>/dev/null"], capture_output=True)
    return done.returncode == 0 and not (probe / "written").exists()


def _read_only_install(tmp_path: Path, home: Path) -> subprocess.CompletedProcess:
    """Copy core's sources (no caches) under a directory, mount it read-only in a private
    mount namespace, and run IMPORT_AND_CALL there with ``HOME=home`` and no NUMBA_CACHE_DIR."""
    if shutil.which("unshare") is None or not _can_mount_read_only(tmp_path):
        pytest.skip("needs unshare and mount (root in a mount namespace)")
    site = tmp_path / "site"
    shutil.copytree(ROOT / "core", site / "core",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (site / "home").mkdir()
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("NUMBA_", "XDG_", "PYTHON"))}
    env.update(HOME=str(home), PYTHONDONTWRITEBYTECODE="1", TMPDIR=str(tmp_path))
    script = IMPORT_AND_CALL.format(site=str(site))
    return subprocess.run(
        ["unshare", "--mount", "--propagation", "private", "sh", "-c",
         f'mount --bind "{site}" "{site}" && mount -o remount,bind,ro "{site}" && '
         f'exec "{sys.executable}" -c "$0"', script],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)


def test_import_core_read_only_without_any_writable_cache_compiles_uncached(tmp_path):
    """Sources read-only, HOME read-only too (a system user's): no cache anywhere. Today:
    ``cannot cache function ...: no locator available``. Required: the import works, the
    kernels compile in the process, and a warning says they are not cached and how to fix."""
    done = _read_only_install(tmp_path, home=tmp_path / "site" / "home")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "within [0, 1]" in done.stdout
    records = [line for line in done.stderr.splitlines() if line.startswith("WARNING core")]
    assert records, done.stderr[-3000:]
    assert "not cached" in records[0] and "NUMBA_CACHE_DIR" in records[0], records
    # Nothing written beside the sources (it is read-only) or left behind in the temp dir.
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith("crowdpath-numba")]
    assert leftovers == []


def test_import_core_read_only_caches_in_the_users_cache_directory_and_says_so(tmp_path):
    """Sources read-only, HOME writable: the kernels are cached in the user's cache directory
    (numba's own fallback), and core logs where."""
    home = tmp_path / "home"
    home.mkdir()
    done = _read_only_install(tmp_path, home=home)
    assert done.returncode == 0, done.stderr[-3000:]
    records = [line for line in done.stderr.splitlines() if line.startswith("INFO core")]
    assert any("user's cache directory" in r and str(home / ".cache") in r
               for r in records), done.stderr[-3000:]
    assert list((home / ".cache").rglob("*.nbi")), "nothing was cached"


def test_an_unwritable_numba_cache_dir_is_named_in_a_warning():
    """numba skips a NUMBA_CACHE_DIR it may not write, silently (and so recompiles what
    that directory holds): core says so. /proc refuses even root."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["NUMBA_CACHE_DIR"] = "/proc/crowdpath-no-such-cache"
    done = subprocess.run(
        [sys.executable, "-c", "import logging; logging.basicConfig(level=logging.INFO, "
         "format='%(levelname)s %(name)s: %(message)s'); import core"],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "WARNING core.compute.numba_cache: NUMBA_CACHE_DIR /proc/crowdpath-no-such-cache is not " \
           "writable" in done.stderr, done.stderr[-3000:]


def test_the_cache_in_use_is_described():
    from core.compute.numba_cache import kernel_cache

    cache = kernel_cache()
    assert cache.kind in ("NUMBA_CACHE_DIR", "beside the sources", "user's cache directory",
                          "not cached", "numba's locators")
    assert cache.kind in cache.describe()


# -- the warm-up's state ---------------------------------------------------------------------
def test_warm_up_state_loading_only_while_a_first_warm_up_runs():
    from core.warmup import KernelWarmUp

    state = KernelWarmUp()
    assert not state.loading()  # nobody warms up: requests load kernels themselves
    called = []
    assert not state.call_when_loaded(lambda: called.append(1))  # nothing to wait for
    gate, entered = threading.Event(), threading.Event()

    def slow() -> None:
        entered.set()
        gate.wait(10)

    worker = threading.Thread(target=state.run, args=(slow,))
    worker.start()
    assert entered.wait(10)
    assert state.loading()
    assert state.call_when_loaded(lambda: called.append(2))
    gate.set()
    worker.join(10)
    assert called == [2] and not state.loading() and state.loaded
    state.run(slow)  # once loaded, a later warm-up never reports loading again
    assert not state.loading()


def test_a_failed_warm_up_ends_the_wait():
    from core.warmup import KernelWarmUp

    state = KernelWarmUp()
    called = []

    def broken() -> None:
        assert state.loading()
        state.call_when_loaded(lambda: called.append(1))
        raise RuntimeError("no compiler")

    with pytest.raises(RuntimeError):
        state.run(broken)
    assert called == [1] and not state.loading() and not state.loaded


def test_warm_up_loads_the_kernels_of_static_and_time_dependent_plans():
    """Every kernel a plan answer runs, static or with a time axis (depart_at), is loaded by
    the warm-up, so none compiles on a request's time."""
    from core import warm_up
    from core.cost import trajectory
    from core.search import timed as timesearch

    assert warm_up() >= 0.0
    for kernel in (timesearch._search_passage, timesearch._sample_path_td,
                   trajectory._sampled_rows, trajectory._profile_rows):
        assert kernel.signatures, kernel
