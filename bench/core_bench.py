"""Benchmark of crowdpath's core: roadmap build time and memory, plan latency, plan quality,
and OMPL's PRM* side by side.

Run from the repository root::

    .venv/bin/python bench/core_bench.py            # full run, about 10 minutes
    .venv/bin/python bench/core_bench.py --quick    # smaller sizes, fewer repeats, < 2 minutes
    .venv/bin/python bench/core_bench.py --quality  # refinement modes only (quality.json/.md)
    .venv/bin/python bench/core_bench.py --scaling  # only the scaling curve, about 3 minutes

A run of some sections (``--only``, ``--scaling``) replaces those sections in the existing
``core.json`` and keeps the others, each section stamped with when and on which core digest
it was measured.

Writes ``bench/results/core.json`` (every number, plus the machine and a digest of core's
sources) and ``bench/results/core.md`` (the tables, also printed).

Scenes are 10 m x 10 m fields with a few obstacles: ``blob`` (a standing crowd, denser in the
middle), ``vortex`` (a unit-speed crowd circling the centre) and ``walled`` (three walls with
gaps across a density gradient). Times are medians over repeats (perf_counter); memory is the
peak RSS (``ru_maxrss``) of a fresh subprocess per size, absolute and above the RSS after
imports. Plan quality is the invasiveness of plans relative to a near-optimal reference: the
better of a dense lattice roadmap with a wide neighbourhood and an independent dense PRM*,
each planned by the same Planner and refined continuously with
:func:`core.plan.refine.refine_path` under the social cost. OMPL runs in child processes with
timeouts, since its own ``solve`` can deadlock with a Python objective (see ``ompl_prm``).
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import math
import os
import platform
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import scipy
import shapely

from core import (
    CostModel,
    CrowdField,
    FreeSpace,
    Planner,
    PlanningError,
    PlanResult,
    RoadmapParams,
    Sampler,
    build_roadmap,
    evaluate_path,
    integrate_arcs,
    prm_radius,
)
from core.cost.objective import Objective
from core.plan.refine import (
    length_cost,
    quick_refine,
    quick_refine_scored,
    refine_path,
    social_cost,
)

T = TypeVar("T")
Point = tuple[float, float]
Row = dict[str, Any]

BENCH_DIR = Path(__file__).resolve().parent
REPO_DIR = BENCH_DIR.parent
BOUNDS = (0.0, 0.0, 10.0, 10.0)
#: The paper's objective: invasiveness only (no time weight), default speed limits.
MODEL = CostModel()
#: Marker of the result line a child process prints on stdout.
RESULT_MARKER = "BENCH-RESULT "

# Targets of the brief (seconds, megabytes, percent).
TARGET_BUILD_S = {20_000: 1.0, 100_000: 6.0}
TARGET_PEAK_MB = {100_000: 1500.0}
TARGET_COLD_MS = 100.0
TARGET_WARM_MS = 1.0
TARGET_EXCESS_PCT = 1.0
#: Scaling curve (issue 10): build + arc costs and peak RSS at the largest roadmap.
TARGET_SCALING_S = {200_000: 15.0}
TARGET_SCALING_PEAK_MB = {200_000: 2500.0}


# ---------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class Config:
    """Sizes and repeat counts of one run (``full`` or ``quick``)."""

    name: str
    build_grids: tuple[int, ...]
    build_sizes: tuple[int, ...]
    build_repeats: tuple[tuple[int, int], ...]  # (largest n, repeats) in increasing n
    scaling_sizes: tuple[int, ...]
    scaling_repeats: tuple[tuple[int, int], ...]  # fresh processes per size, as build_repeats
    single_worker_timing: bool
    latency_scenes: tuple[str, ...]
    latency_samples: int
    cold_goals: int
    warm_starts_per_goal: int
    refine_plans: int
    quality_samples: int
    quality_seeds: tuple[int, ...]
    quality_pairs: int
    reference_samples: int
    reference_spacings: float  # connection radius of the reference lattice, in spacings
    reference_max_segment: float
    reference_prm_samples: int  # dense PRM* roadmap seeding the second reference candidate
    ompl_runs: tuple[tuple[str, int], ...]  # (scene, milestones)
    ompl_timeout_s: float
    solve_probe_milestones: int
    solve_probe_timeout_s: float
    solve_probe_attempts: int

    def repeats(self, samples: int, table: tuple[tuple[int, int], ...] | None = None) -> int:
        """How many times a roadmap of ``samples`` vertices is built for timing."""
        table = self.build_repeats if table is None else table
        for largest, count in table:
            if samples <= largest:
                return count
        return table[-1][1]


FULL = Config(
    name="full",
    build_grids=(200, 100),
    build_sizes=(5_000, 20_000, 100_000),
    build_repeats=((20_000, 5), (10**9, 3)),
    scaling_sizes=(5_000, 20_000, 100_000, 200_000),
    scaling_repeats=((20_000, 5), (100_000, 3), (10**9, 3)),
    single_worker_timing=True,
    latency_scenes=("blob", "vortex", "walled"),
    latency_samples=20_000,
    cold_goals=10,
    warm_starts_per_goal=20,
    refine_plans=15,
    quality_samples=20_000,
    quality_seeds=(0, 1, 2),
    quality_pairs=3,
    reference_samples=60_000,
    reference_spacings=6.0,
    reference_max_segment=0.1,
    reference_prm_samples=100_000,
    ompl_runs=(("blob", 5_000), ("vortex", 5_000), ("walled", 5_000), ("walled", 20_000)),
    ompl_timeout_s=420.0,
    solve_probe_milestones=1_000,
    solve_probe_timeout_s=15.0,
    solve_probe_attempts=4,
)

QUICK = Config(
    name="quick",
    build_grids=(200, 100),
    build_sizes=(5_000, 20_000),
    build_repeats=((10**9, 3),),
    scaling_sizes=(5_000, 20_000, 100_000, 200_000),
    scaling_repeats=((20_000, 2), (10**9, 1)),
    single_worker_timing=False,
    latency_scenes=("blob",),
    latency_samples=20_000,
    cold_goals=5,
    warm_starts_per_goal=8,
    refine_plans=5,
    quality_samples=20_000,
    quality_seeds=(0,),
    quality_pairs=2,
    reference_samples=25_000,
    reference_spacings=5.5,
    reference_max_segment=0.1,
    reference_prm_samples=40_000,
    ompl_runs=(("walled", 2_000),),
    ompl_timeout_s=120.0,
    solve_probe_milestones=500,
    solve_probe_timeout_s=8.0,
    solve_probe_attempts=2,
)


# ---------------------------------------------------------------------------------------------
# Scenes


@dataclass(frozen=True)
class Scene:
    """A benchmark scene: how its field is made and the start/goal pairs planned on it."""

    name: str
    description: str
    pairs: tuple[tuple[Point, Point], ...]


SCENES: dict[str, Scene] = {
    "blob": Scene(
        "blob",
        "standing crowd, rho = 0.5 + exp(-r^2 / (2 * 1.5^2)) around (5, 5), mu = 0, s2 = 1; "
        "a square, a disc and a thin bar as obstacles",
        (((1.0, 5.0), (9.0, 5.0)), ((1.0, 1.0), (9.0, 9.0)), ((2.0, 9.0), (8.0, 1.0))),
    ),
    "vortex": Scene(
        "vortex",
        "rho = 1, unit-speed vortex mu = (-(y-5), x-5) / sqrt(r^2 + 0.5^2) around (5, 5), "
        "s2 = 0.25; a disc and two bars as obstacles",
        (((2.0, 5.0), (8.0, 5.0)), ((5.0, 1.0), (5.0, 9.0)), ((1.0, 9.0), (9.0, 1.0))),
    ),
    "walled": Scene(
        "walled",
        "rho = 0.5 + 0.08 x + 0.04 y, mu = (0, 0.2), s2 = 0.5; three 0.2 m walls at x = 2.5, "
        "5, 7.5 leaving gaps at the top, bottom, top",
        (((1.0, 5.0), (9.0, 5.0)), ((1.0, 1.0), (9.0, 9.0)), ((1.0, 9.0), (9.0, 1.0))),
    ),
}


def make_field(scene: str, grid: int) -> CrowdField:
    """The field of ``scene`` on a ``grid`` x ``grid`` node grid over 10 m x 10 m."""
    xmin, ymin, xmax, ymax = BOUNDS
    x, y = np.meshgrid(np.linspace(xmin, xmax, grid), np.linspace(ymin, ymax, grid))
    dx, dy = x - 5.0, y - 5.0
    ones = np.ones_like(x)
    if scene == "blob":
        density = 0.5 + 1.0 * np.exp(-(dx**2 + dy**2) / (2 * 1.5**2))
        obstacles = [
            shapely.box(1.5, 6.5, 2.5, 7.5),
            shapely.Point(7.2, 2.8).buffer(0.5),
            shapely.box(6.0, 7.0, 8.0, 7.3),
        ]
        return CrowdField.from_grids(BOUNDS, density, 0 * ones, 0 * ones, ones, obstacles)
    if scene == "vortex":
        scale = 1.0 / np.sqrt(dx**2 + dy**2 + 0.5**2)  # |mu| = r / sqrt(r^2 + r0^2)
        obstacles = [
            shapely.Point(2.5, 2.5).buffer(0.4),
            shapely.box(6.8, 6.2, 7.8, 6.6),
            shapely.box(2.0, 7.0, 2.4, 8.2),
        ]
        return CrowdField.from_grids(BOUNDS, ones, -dy * scale, dx * scale, 0.25 * ones, obstacles)
    if scene == "walled":
        density = 0.5 + 0.08 * x + 0.04 * y
        walls = [
            shapely.box(2.4, 0.0, 2.6, 6.5),
            shapely.box(4.9, 3.5, 5.1, 10.0),
            shapely.box(7.4, 0.0, 7.6, 6.5),
        ]
        return CrowdField.from_grids(BOUNDS, density, 0 * ones, 0.2 * ones, 0.5 * ones, walls)
    raise ValueError(f"unknown scene {scene!r}")


# ---------------------------------------------------------------------------------------------
# Small helpers


def timed(fn: Callable[..., T], *args: Any, **kwargs: Any) -> tuple[T, float]:
    """Call ``fn(*args, **kwargs)`` and return its result and wall time in seconds."""
    began = time.perf_counter()
    value = fn(*args, **kwargs)
    return value, time.perf_counter() - began


def summary(values: Sequence[float], scale: float = 1.0) -> dict[str, float]:
    """Median, p90, min, max and count of ``values`` multiplied by ``scale``."""
    data = np.asarray(values, dtype=np.float64) * scale
    if len(data) == 0:
        return {"count": 0}
    return {
        "median": float(np.median(data)),
        "p90": float(np.percentile(data, 90)),
        "min": float(data.min()),
        "max": float(data.max()),
        "count": len(data),
    }


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MB (ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6


def high_water_mb() -> float:
    """Peak RSS of this process's address space (VmHWM), in MB: a cross-check of ru_maxrss."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e6
    return float("nan")


def current_rss_mb() -> float:
    """Current resident set size of this process, in MB."""
    with open("/proc/self/statm") as statm:
        pages = int(statm.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (the machine is shared and noisy)."""
    return [round(v, 2) for v in os.getloadavg()]


def python_loop_s(iterations: int = 10_000_000) -> float:
    """Seconds of an empty Python loop of ``iterations``: how fast this machine is today."""
    began = time.perf_counter()
    for _ in range(iterations):
        pass
    return time.perf_counter() - began


def random_free_points(
    free: FreeSpace, rng: np.random.Generator, count: int, margin: float = 0.3
) -> list[Point]:
    """``count`` uniform random points of free space at least ``margin`` m inside the bounds."""
    b = free.bounds
    out: list[Point] = []
    while len(out) < count:
        p = rng.uniform([b.xmin + margin, b.ymin + margin], [b.xmax - margin, b.ymax - margin])
        if free.contains(p)[0]:
            out.append((float(p[0]), float(p[1])))
    return out


def random_start(
    free: FreeSpace, rng: np.random.Generator, goal: Point, min_distance: float = 3.0
) -> Point:
    """A random free point at least ``min_distance`` m from ``goal``."""
    while True:
        (p,) = random_free_points(free, rng, 1)
        if math.dist(p, goal) >= min_distance:
            return p


def excess_pct(value: float, reference: float) -> float:
    """Relative excess (value - reference) / reference, in percent."""
    return 100.0 * (value - reference) / reference


def core_digest() -> str:
    """Digest of core's sources, so that numbers can be tied to a version of the code."""
    hasher = hashlib.sha256()
    for path in sorted((REPO_DIR / "core").glob("*.py")):
        hasher.update(path.name.encode())
        hasher.update(path.read_bytes())
    return hasher.hexdigest()[:16]


def run_child(arguments: Sequence[str], timeout: float) -> tuple[str, Row | None, str]:
    """Run this script as ``--child ...`` in a fresh interpreter.

    The child is started through ``/bin/sh``, which forks it: on Linux a process's
    ``ru_maxrss`` starts from its parent's peak RSS at fork-and-exec time, so a child forked
    straight from this (large) process would report this process's peak as its own. The
    shell is small, so the grandchild's ``ru_maxrss`` is its own. On timeout the whole process
    group (shell and child) is killed.

    Returns (status, result, stderr tail): status is ``ok``, ``timeout`` (the child was
    killed), ``crashed (...)`` (non-zero exit or a signal) or ``no-result``.
    """
    command = [
        "/bin/sh",
        "-c",
        '"$@"; exit $?',
        "sh",
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        *arguments,
    ]
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO_DIR,
        start_new_session=True,
    )
    try:
        stdout, stderr = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        _, stderr = process.communicate()
        return "timeout", None, _useful_stderr(stderr)[-600:]
    tail = _useful_stderr(stderr)[-1200:]
    result = None
    for line in stdout.splitlines():
        if line.startswith(RESULT_MARKER):
            result = json.loads(line[len(RESULT_MARKER) :])
    if process.returncode != 0:
        return f"crashed (exit {process.returncode})", result, tail
    return ("ok" if result is not None else "no-result"), result, tail


def _useful_stderr(text: str) -> str:
    """Child stderr without nanobind's reference-leak report printed at interpreter exit."""
    lines = [line for line in text.splitlines() if not line.startswith(("nanobind:", " - "))]
    return "\n".join(lines)


def emit(result: Row) -> None:
    """Print a child's result line."""
    print(RESULT_MARKER + json.dumps(result), flush=True)


# ---------------------------------------------------------------------------------------------
# 1. Roadmap build time and memory


def bench_build(cfg: Config, log: Callable[[str], None]) -> list[Row]:
    """Median build_roadmap, integrate_arcs and total seconds per grid and size (blob scene)."""
    rows: list[Row] = []
    for grid in cfg.build_grids:
        field = make_field("blob", grid)
        for samples in cfg.build_sizes:
            repeats = cfg.repeats(samples)
            build, integrate, total, single = [], [], [], []
            edges = 0
            radius = 0.0
            for _ in range(repeats):
                gc.collect()
                roadmap, build_s = timed(build_roadmap, field, RoadmapParams(samples))
                arcs, integrate_s = timed(integrate_arcs, roadmap, field, MODEL, 2)
                build.append(build_s)
                integrate.append(integrate_s)
                total.append(build_s + integrate_s)
                if cfg.single_worker_timing:
                    del arcs
                    arcs, single_s = timed(integrate_arcs, roadmap, field, MODEL, 1)
                    single.append(single_s)
                edges, radius = roadmap.edge_count, roadmap.radius
                del roadmap, arcs
            row: Row = {
                "grid": grid,
                "samples": samples,
                "repeats": repeats,
                "edges": edges,
                "radius_m": radius,
                "build_s": summary(build),
                "integrate_s": summary(integrate),
                "total_s": summary(total),
                "integrate_1_worker_s": summary(single) if single else None,
                "target_total_s": TARGET_BUILD_S.get(samples),
            }
            row["pass"] = (
                None
                if row["target_total_s"] is None
                else row["total_s"]["median"] <= row["target_total_s"]
            )
            rows.append(row)
            log(
                f"  build grid {grid} n={samples}: total median "
                f"{row['total_s']['median']:.3f} s (build {row['build_s']['median']:.3f}, "
                f"integrate {row['integrate_s']['median']:.3f}), {edges} edges"
            )
    return rows


def measure_build(scene: str, grid: int, samples: int, field: CrowdField) -> Row:
    """Build + arc costs of ``samples`` vertices on ``field``: times and peak RSS before,
    after the build and after the integration (the caller decides what ran before)."""
    baseline = peak_rss_mb()
    roadmap, build_s = timed(build_roadmap, field, RoadmapParams(samples))
    after_build = peak_rss_mb()
    arcs, integrate_s = timed(integrate_arcs, roadmap, field, MODEL, 2)
    peak = peak_rss_mb()
    return {
        "scene": scene,
        "grid": grid,
        "samples": samples,
        "edges": roadmap.edge_count,
        "build_s": build_s,
        "integrate_s": integrate_s,
        "baseline_mb": baseline,
        "peak_after_build_mb": after_build,
        "peak_mb": peak,
        "peak_above_baseline_mb": peak - baseline,
        "retained_mb": (roadmap.nbytes + arcs.nbytes) / 1e6,
    }


def child_memory(scene: str, grid: int, samples: int) -> Row:
    """In a fresh process: peak RSS after imports, after build_roadmap, after integrate_arcs."""
    row = measure_build(scene, grid, samples, make_field(scene, grid))
    return {**row, "vm_hwm_mb": high_water_mb(), "resident_after_mb": current_rss_mb()}


def bench_memory(cfg: Config, log: Callable[[str], None]) -> list[Row]:
    """Peak memory of building each size, each in its own subprocess."""
    rows: list[Row] = []
    for grid in cfg.build_grids:
        for samples in cfg.build_sizes:
            status, result, tail = run_child(
                ["memory", "--scene", "blob", "--grid", str(grid), "--samples", str(samples)],
                timeout=600,
            )
            row: Row = result or {"grid": grid, "samples": samples}
            row["status"] = status
            if status != "ok":
                row["stderr"] = tail
            row["target_peak_mb"] = TARGET_PEAK_MB.get(samples)
            row["pass"] = (
                None
                if row["target_peak_mb"] is None or "peak_mb" not in row
                else row["peak_mb"] <= row["target_peak_mb"]
            )
            rows.append(row)
            if "peak_mb" in row:
                log(
                    f"  memory grid {grid} n={samples}: peak {row['peak_mb']:.0f} MB "
                    f"(+{row['peak_above_baseline_mb']:.0f} MB over {row['baseline_mb']:.0f})"
                )
            else:
                log(f"  memory grid {grid} n={samples}: {status}")
    return rows


def child_scaling(scene: str, grid: int, samples: int) -> Row:
    """In a fresh process: build + arc costs of ``samples`` vertices, timed, and peak RSS.

    A 500-sample build on the same field comes first and is not timed: it loads the compiled
    kernels, a one-off cost of a process (about 1 s here), which a service pays at start-up
    and not per roadmap. Its arrays are freed before the baseline is read.
    """
    field = make_field(scene, grid)
    began = time.perf_counter()
    integrate_arcs(build_roadmap(field, RoadmapParams(500)), field, MODEL, 2)
    warm_up_s = time.perf_counter() - began
    gc.collect()
    row = measure_build(scene, grid, samples, field)
    return {**row, "warm_up_s": warm_up_s, "total_s": row["build_s"] + row["integrate_s"]}


def bench_scaling(cfg: Config, log: Callable[[str], None]) -> Row:
    """Build + arc costs time and peak RSS per size (blob, grid 200), fresh process each.

    Per size: medians over ``cfg.scaling_repeats`` processes of the build, integration and
    total seconds, the largest peak RSS, and the total's ratio to the 20k total.
    """
    loop_s = python_loop_s()
    log(f"  a 10M-iteration Python loop takes {loop_s:.2f} s here")
    rows: list[Row] = []
    for samples in cfg.scaling_sizes:
        runs: list[Row] = []
        failures: list[str] = []
        for _ in range(cfg.repeats(samples, cfg.scaling_repeats)):
            status, result, tail = run_child(
                ["scaling", "--scene", "blob", "--grid", "200", "--samples", str(samples)],
                timeout=900,
            )
            if status == "ok" and result is not None:
                runs.append(result)
            else:
                failures.append(f"{status}: {tail}")
        row: Row = {"samples": samples, "processes": len(runs), "failures": failures,
                    "target_total_s": TARGET_SCALING_S.get(samples),
                    "target_peak_mb": TARGET_SCALING_PEAK_MB.get(samples)}
        if runs:
            row.update({
                "edges": runs[0]["edges"],
                "build_s": summary([r["build_s"] for r in runs]),
                "integrate_s": summary([r["integrate_s"] for r in runs]),
                "total_s": summary([r["total_s"] for r in runs]),
                "warm_up_s": summary([r["warm_up_s"] for r in runs]),
                "baseline_mb": float(np.median([r["baseline_mb"] for r in runs])),
                "peak_mb": max(r["peak_mb"] for r in runs),
                "peak_above_baseline_mb": max(r["peak_above_baseline_mb"] for r in runs),
                "retained_mb": runs[0]["retained_mb"],
            })
            log(f"  scaling n={samples}: total median {row['total_s']['median']:.2f} s "
                f"(build {row['build_s']['median']:.2f}, integrate "
                f"{row['integrate_s']['median']:.2f}), peak {row['peak_mb']:.0f} MB, "
                f"{len(runs)} processes")
        else:
            log(f"  scaling n={samples}: every process failed: {failures[-1]}")
        rows.append(row)
    reference = next((r for r in rows if r["samples"] == 20_000 and "total_s" in r), None)
    for row in rows:
        row["ratio_to_20k"] = (row["total_s"]["median"] / reference["total_s"]["median"]
                               if reference and "total_s" in row else None)
        checks = []
        if row["target_total_s"] is not None and "total_s" in row:
            checks.append(row["total_s"]["median"] <= row["target_total_s"])
        if row["target_peak_mb"] is not None and "peak_mb" in row:
            checks.append(row["peak_mb"] <= row["target_peak_mb"])
        row["pass"] = all(checks) if checks else None
    return {"python_loop_s": loop_s, "load_after": load_average(), "rows": rows}


# ---------------------------------------------------------------------------------------------
# 2. Plan latency


def bench_latency(cfg: Config, log: Callable[[str], None]) -> list[Row]:
    """Cold (new goal: two Dijkstra trees) and warm (cached goal tree) latency of roadmap
    plans (unrefined), and of refined (default) warm plans."""
    rows: list[Row] = []
    for scene in cfg.latency_scenes:
        field = make_field(scene, 200)
        planner = Planner(field)
        params = RoadmapParams(samples=cfg.latency_samples)
        _, prepare_s = timed(planner.arc_costs, params, MODEL)
        free = planner.roadmap(params).free
        rng = np.random.default_rng(7)
        # One untimed plan first, so that one-off first-call costs are not charged to a goal.
        warmup_goal = random_free_points(free, rng, 1)[0]
        planner.plan(random_start(free, rng, warmup_goal), warmup_goal, roadmap=params)
        goals = random_free_points(free, rng, cfg.cold_goals)
        cold: list[float] = []
        warm: list[float] = []
        refined: list[float] = []
        failures = 0
        planned_goals: list[Point] = []  # goals whose trees are cached
        for goal in goals:
            start = random_start(free, rng, goal)
            try:
                cold.append(timed(planner.plan, start, goal, roadmap=params,
                                  refine=False)[1])
                planned_goals.append(goal)
            except PlanningError:
                failures += 1
        for goal in planned_goals:
            for _ in range(cfg.warm_starts_per_goal):
                start = random_start(free, rng, goal)
                try:
                    warm.append(timed(planner.plan, start, goal, roadmap=params,
                                      refine=False)[1])
                except PlanningError:
                    failures += 1
        for index in range(cfg.refine_plans):
            goal = planned_goals[index % len(planned_goals)]
            start = random_start(free, rng, goal)
            try:
                refined.append(timed(planner.plan, start, goal, roadmap=params, refine=True)[1])
            except PlanningError:
                failures += 1
        for kind, values, target in (
            ("cold", cold, TARGET_COLD_MS),
            ("warm", warm, TARGET_WARM_MS),
            ("warm, refine=True", refined, None),
        ):
            stats = summary(values, scale=1e3)
            rows.append(
                {
                    "scene": scene,
                    "samples": cfg.latency_samples,
                    "kind": kind,
                    "ms": stats,
                    "target_ms": target,
                    "pass": None if target is None else stats["median"] <= target,
                    "prepare_s": prepare_s,
                    "failures": failures,
                }
            )
        log(
            f"  latency {scene}: cold median {np.median(cold) * 1e3:.1f} ms, warm "
            f"{np.median(warm) * 1e3:.2f} ms, refine {np.median(refined) * 1e3:.0f} ms"
        )
    return rows


# ---------------------------------------------------------------------------------------------
# 3. Plan quality


def reference_params(free: FreeSpace, cfg: Config) -> RoadmapParams:
    """Lattice roadmap whose connection radius spans ``cfg.reference_spacings`` spacings."""
    spacing = math.sqrt(free.area / cfg.reference_samples)
    unit = prm_radius(cfg.reference_samples, free.area, 1.0)
    factor = max(cfg.reference_spacings * spacing / unit, 1.001)  # PRM* needs gamma/gamma* > 1
    return RoadmapParams(
        samples=cfg.reference_samples, sampler=Sampler.LATTICE, radius_factor=factor
    )


#: Seed of the dense PRM* roadmap that seeds the second reference candidate; it differs from
#: every seed whose plans are scored.
REFERENCE_SEED = 9001


def refine_schedule(
    field: CrowdField, free: FreeSpace, path: np.ndarray, max_segments: Sequence[float]
) -> np.ndarray:
    """refine_path under the social cost, once per max_segment (coarse to fine)."""
    cost = social_cost(field, MODEL)
    for max_segment in max_segments:
        path = refine_path(field, free, path, cost, max_segment)
    return path


def reference_plans(
    field: CrowdField, pairs: Sequence[tuple[Point, Point]], cfg: Config
) -> list[Row]:
    """Near-optimal invasiveness for each pair, the best of two refined candidates.

    1. ``lattice``: the plan on a dense lattice roadmap with a wide neighbourhood;
    2. ``dense_prm``: the plan on a dense PRM* roadmap (a seed no scored plan uses).

    Each is refined with :func:`refine_path` under the social cost at
    ``cfg.reference_max_segment`` and then at half of it. Refinement is local and can stall
    against an obstacle corner (seen on ``walled``), so starting from two different roadmap
    paths makes the reference less dependent on where one of them touches the walls.
    """
    free = FreeSpace(field)
    schedule = (cfg.reference_max_segment, cfg.reference_max_segment / 2)
    spacing = math.sqrt(free.area / cfg.reference_samples)
    out: list[Row] = [{"start": start, "goal": goal} for start, goal in pairs]
    candidates = (
        ("lattice", reference_params(free, cfg)),
        ("dense_prm", RoadmapParams(samples=cfg.reference_prm_samples, seed=REFERENCE_SEED)),
    )
    for name, params in candidates:
        planner = Planner(field)
        began = time.perf_counter()
        roadmap = planner.roadmap(params)
        planner.arc_costs(params, MODEL)
        prepare_s = time.perf_counter() - began
        for row, (start, goal) in zip(out, pairs):
            began = time.perf_counter()
            result = planner.plan(start, goal, roadmap=params, refine=False)
            path = refine_schedule(field, roadmap.free, result.path, schedule)
            refined = evaluate_path(field, path, MODEL)[1].invasiveness
            row[f"{name}_unrefined"] = result.totals.invasiveness
            row[f"{name}_refined"] = refined
            row[f"{name}_seconds"] = time.perf_counter() - began
        for row in out:
            row[f"{name}_vertices"] = roadmap.vertex_count
            row[f"{name}_edges"] = roadmap.edge_count
            row[f"{name}_prepare_s"] = prepare_s
        if name == "lattice":
            for row in out:
                row["radius_spacings"] = roadmap.radius / spacing
                row["radius_factor"] = params.radius_factor
        del planner, roadmap
        gc.collect()
    for row in out:
        values = {
            name: min(row[f"{name}_unrefined"], row[f"{name}_refined"]) for name, _ in candidates
        }
        row["best"] = min(values, key=values.__getitem__)
        row["invasiveness"] = values[row["best"]]
        # How far apart the two local optima are: a rough size of the reference's own error.
        row["candidate_spread_pct"] = excess_pct(max(values.values()), row["invasiveness"])
    return out


def bench_quality(
    cfg: Config, log: Callable[[str], None]
) -> tuple[list[Row], list[Row], list[Row]]:
    """Invasiveness of social plans (raw and refined) at n = quality_samples vs the reference.

    Returns (one row per scene, pair and seed; one summary row per scene and overall; one
    reference row per scene and pair).
    """
    details: list[Row] = []
    all_references: list[Row] = []
    for name, scene in SCENES.items():
        field = make_field(name, 200)
        pairs = scene.pairs[: cfg.quality_pairs]
        free = FreeSpace(field)
        for start, goal in pairs:
            if not (free.contains(np.array(start))[0] and free.contains(np.array(goal))[0]):
                raise ValueError(f"scene {name}: {start} -> {goal} is not in free space")
        references, reference_s = timed(reference_plans, field, pairs, cfg)
        for reference in references:
            reference["scene"] = name
        all_references.extend(references)
        first = references[0]
        log(
            f"  reference {name}: lattice {first['lattice_vertices']} vertices, "
            f"{first['lattice_edges']} edges, radius {first['radius_spacings']:.1f} spacings; "
            f"dense PRM* {first['dense_prm_vertices']} vertices; best: "
            f"{', '.join(r['best'] for r in references)}; {reference_s:.1f} s"
        )
        for seed in cfg.quality_seeds:
            planner = Planner(field)
            params = RoadmapParams(samples=cfg.quality_samples, seed=seed)
            for (start, goal), reference in zip(pairs, references):
                raw = planner.plan(start, goal, roadmap=params, refine=False)
                refined, refine_s = timed(planner.plan, start, goal, roadmap=params, refine=True)
                ref = reference["invasiveness"]
                details.append(
                    {
                        "scene": name,
                        "seed": seed,
                        "start": start,
                        "goal": goal,
                        "reference": ref,
                        "raw": raw.totals.invasiveness,
                        "refined": refined.totals.invasiveness,
                        "naive": raw.baseline.invasiveness,
                        "raw_excess_pct": excess_pct(raw.totals.invasiveness, ref),
                        "refined_excess_pct": excess_pct(refined.totals.invasiveness, ref),
                        "naive_excess_pct": excess_pct(raw.baseline.invasiveness, ref),
                        "refine_plan_s": refine_s,
                    }
                )
        scene_rows = [d for d in details if d["scene"] == name]
        log(
            f"  quality {name}: raw mean {np.mean([d['raw_excess_pct'] for d in scene_rows]):.3f}"
            f" %, refined mean {np.mean([d['refined_excess_pct'] for d in scene_rows]):.3f} %"
        )
    summaries = [
        _quality_summary(name, [d for d in details if d["scene"] == name]) for name in SCENES
    ]
    summaries.append(_quality_summary("all", details))
    return details, summaries, all_references


def _quality_summary(scene: str, rows: list[Row]) -> Row:
    """Mean and max excess per plan kind over some quality rows."""
    out: Row = {"scene": scene, "plans": len(rows), "target_pct": TARGET_EXCESS_PCT}
    for kind in ("raw", "refined", "naive"):
        values = np.array([r[f"{kind}_excess_pct"] for r in rows])
        out[kind] = {
            "mean_pct": float(values.mean()),
            "max_pct": float(values.max()),
            "min_pct": float(values.min()),
        }
    out["pass_raw"] = out["raw"]["max_pct"] <= TARGET_EXCESS_PCT
    out["pass_refined"] = out["refined"]["max_pct"] <= TARGET_EXCESS_PCT
    return out


# ---------------------------------------------------------------------------------------------
# 3b. Refinement modes: raw, refine_path and quick_refine on the same plans (``--quality``)

#: Extra roadmap seeds the refinement comparison scores in a full run, beyond quality_seeds.
REFINEMENT_EXTRA_SEEDS = (3, 4, 5)

#: Timed repeats of each refinement of one plan (the median is kept); the old one is slow.
QUICK_REFINE_REPEATS = 5
OLD_REFINE_REPEATS = 1


def refine_plan_pair(
    planner: Planner, params: RoadmapParams, raw: PlanResult, quick: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The social and naive roadmap paths of an unrefined plan refined as the planner would
    refine them: both at max_segment = half the connection radius, the social one under the
    social search weight, the naive one by length."""
    rm = raw.roadmap
    max_segment = 0.5 * rm.radius
    arcs = planner.arc_costs(params, MODEL)
    social = arcs.weighting(Objective.SOCIAL)
    naive = arcs.weighting(Objective.NAIVE)
    if quick:  # with the planner's cached refinement table, as its plans are refined
        table = planner.refinement_table(MODEL)
        return (quick_refine_scored(planner.field, rm.free, raw.path, MODEL, social,
                                    max_segment, table=table)[0],
                quick_refine(planner.field, rm.free, raw.baseline_path, MODEL, naive,
                             max_segment))
    return (refine_path(planner.field, rm.free, raw.path,
                        social_cost(planner.field, MODEL, social.tie), max_segment),
            refine_path(planner.field, rm.free, raw.baseline_path, length_cost, max_segment))


def _chosen(field: CrowdField, planner: Planner, params: RoadmapParams,
            pair: tuple[np.ndarray, np.ndarray]) -> float:
    """Invasiveness of the plan the planner would answer: the refined social path, or the
    refined naive one where its search weight is lower."""
    social = planner.arc_costs(params, MODEL).weighting(Objective.SOCIAL)
    totals = [evaluate_path(field, path, MODEL)[1] for path in pair]
    weights = [social.combine(t.objective, t.length) for t in totals]
    return totals[int(np.argmin(weights))].invasiveness


def bench_refinement(cfg: Config, log: Callable[[str], None]) -> Row:
    """Gap to the reference of raw, refine_path and quick_refine plans, and the time of each
    refinement per plan (social + naive path, as the planner refines both), in one run."""
    seeds = cfg.quality_seeds + (REFINEMENT_EXTRA_SEEDS if cfg.name == "full" else ())
    details: list[Row] = []
    references_out: list[Row] = []
    for name, scene in SCENES.items():
        field = make_field(name, 200)
        pairs = scene.pairs[: cfg.quality_pairs]
        references, reference_s = timed(reference_plans, field, pairs, cfg)
        log(f"  reference {name}: {reference_s:.1f} s")
        for reference in references:
            reference["scene"] = name
        references_out.extend(references)
        for seed in seeds:
            planner = Planner(field)
            params = RoadmapParams(samples=cfg.quality_samples, seed=seed)
            planner.arc_costs(params, MODEL)
            for (start, goal), reference in zip(pairs, references):
                raw = planner.plan(start, goal, roadmap=params, refine=False)
                ref = reference["invasiveness"]
                row: Row = {"scene": name, "seed": seed, "start": start, "goal": goal,
                            "reference": ref, "raw": raw.totals.invasiveness,
                            "raw_excess_pct": excess_pct(raw.totals.invasiveness, ref)}
                for kind, quick, repeats in (("old", False, OLD_REFINE_REPEATS),
                                             ("quick", True, QUICK_REFINE_REPEATS)):
                    times = []
                    for _ in range(repeats):
                        pair, seconds = timed(refine_plan_pair, planner, params, raw, quick)
                        times.append(seconds)
                    value = _chosen(field, planner, params, pair)
                    row[kind] = value
                    row[f"{kind}_excess_pct"] = excess_pct(value, ref)
                    row[f"{kind}_ms"] = float(np.median(times)) * 1e3
                # The warm unrefined plan, for scale.
                row["plan_ms"] = float(np.median(
                    [timed(planner.plan, start, goal, roadmap=params)[1] for _ in range(5)])
                ) * 1e3
                details.append(row)
        scene_rows = [d for d in details if d["scene"] == name]
        log(f"  refinement {name}: " + ", ".join(
            f"{kind} mean {np.mean([d[f'{kind}_excess_pct'] for d in scene_rows]):.3f} %"
            for kind in ("raw", "old", "quick")))
    summaries = [_refinement_summary(name, [d for d in details if d["scene"] == name])
                 for name in SCENES]
    summaries.append(_refinement_summary("all", details))
    return {"seeds": list(seeds), "details": details, "summary": summaries,
            "references": references_out}


def _refinement_summary(scene: str, rows: list[Row]) -> Row:
    """Mean and max gap per kind and median refinement times over some rows."""
    out: Row = {"scene": scene, "plans": len(rows), "target_pct": TARGET_EXCESS_PCT}
    for kind in ("raw", "old", "quick"):
        values = np.array([r[f"{kind}_excess_pct"] for r in rows])
        out[kind] = {"mean_pct": float(values.mean()), "max_pct": float(values.max())}
        out[f"pass_{kind}"] = bool(values.max() <= TARGET_EXCESS_PCT)
    for kind in ("old", "quick"):
        out[f"{kind}_ms"] = float(np.median([r[f"{kind}_ms"] for r in rows]))
    out["plan_ms"] = float(np.median([r["plan_ms"] for r in rows]))
    out["speedup"] = out["old_ms"] / out["quick_ms"]
    return out


def refinement_markdown(results: Row) -> str:
    """The refinement comparison as a markdown table."""
    meta = results["meta"]
    lines = [
        "# Refinement modes against the near-optimal reference",
        "",
        f"{meta['started']}, {meta['machine']}, config {meta['config']}, core "
        f"{meta['core_digest']}, load {meta['load_before']} -> {meta['load_after']}; "
        f"{results['refinement']['seeds']} roadmap seeds at {meta['samples']} samples. "
        "Gap = invasiveness above the reference (%); ms = median wall time per plan of "
        "refining its social and naive paths (as the planner does); a warm unrefined plan takes "
        f"{results['refinement']['summary'][-1]['plan_ms']:.2f} ms median in the same run.",
        "",
        "| scene | plans | raw mean % | raw max % | refine_path mean % | refine_path max % "
        "| quick mean % | quick max % | refine_path ms | quick ms | speed-up | quick within "
        "1 % |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in results["refinement"]["summary"]:
        lines.append(
            f"| {s['scene']} | {s['plans']} | {s['raw']['mean_pct']:.3f} | "
            f"{s['raw']['max_pct']:.3f} | {s['old']['mean_pct']:.3f} | "
            f"{s['old']['max_pct']:.3f} | {s['quick']['mean_pct']:.3f} | "
            f"{s['quick']['max_pct']:.3f} | {s['old_ms']:.1f} | {s['quick_ms']:.2f} | "
            f"{s['speedup']:.0f}x | {'yes' if s['pass_quick'] else 'NO'} |")
    return "\n".join(lines)


def run_refinement(cfg: Config, out_dir: Path) -> Row:
    """Run the refinement comparison alone; write quality.json and quality.md."""
    began = time.perf_counter()

    def log(message: str) -> None:
        print(f"[{time.perf_counter() - began:6.1f} s] {message}", flush=True)

    results: Row = {"meta": {
        "config": cfg.name,
        "started": time.strftime("%Y-%m-%d %H:%M:%S %z"),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "core_digest": core_digest(),
        "load_before": load_average(),
        "samples": cfg.quality_samples,
    }}
    # Load (or compile) the kernels before anything is timed.
    warm_field = make_field("blob", 200)
    warm = Planner(warm_field)
    warm_params = RoadmapParams(samples=2_000, seed=0)
    refine_plan_pair(warm, warm_params, warm.plan(*SCENES["blob"].pairs[0], refine=False,
                                                  roadmap=warm_params), quick=True)
    results["refinement"] = bench_refinement(cfg, log)
    results["meta"]["load_after"] = load_average()
    results["meta"]["seconds"] = time.perf_counter() - began
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_atomic(out_dir / "quality.json", json.dumps(results, indent=1, default=_jsonable))
    table = refinement_markdown(results)
    _write_atomic(out_dir / "quality.md", table + "\n")
    print()
    print(table)
    log(f"wrote {out_dir / 'quality.json'} and {out_dir / 'quality.md'}")
    return results


# ---------------------------------------------------------------------------------------------
# 4. OMPL side by side


def child_ompl(scene: str, samples: int, seed: int, pairs: int) -> Row:
    """In a fresh process: grow OMPL's PRM* to ``samples`` milestones and plan the pairs."""
    import ompl_prm  # optional dependency: imported only in this child process

    field = make_field(scene, 200)
    roadmap = ompl_prm.grow_prm_star(field, MODEL, samples, seed)
    plans = []
    for start, goal in SCENES[scene].pairs[:pairs]:
        answer = ompl_prm.query(roadmap, start, goal)
        totals = evaluate_path(field, answer.path, MODEL)[1]
        directed = evaluate_path(field, ompl_prm.directed_path(field, MODEL, answer), MODEL)[1]
        plans.append(
            {
                "start": start,
                "goal": goal,
                "invasiveness": totals.invasiveness,
                "ompl_cost": answer.ompl_cost,
                "query_s": answer.seconds,
                "waypoints": len(answer.path),
                "directed_invasiveness": directed.invasiveness,
            }
        )
    return {
        "scene": scene,
        "samples": samples,
        "milestones": roadmap.milestones,
        "connected_vertices": len(roadmap.vertices),
        "edges": len(roadmap.edges),
        "build_s": roadmap.seconds,
        "callbacks": roadmap.callbacks,
        "plans": plans,
        "peak_mb": peak_rss_mb(),
    }


def child_solve_probe(python_objective: bool, milestones: int, seconds: float) -> Row:
    """In a fresh process: does PRM*'s own solve() return? (parent enforces a timeout)."""
    import ompl_prm  # optional dependency: imported only in this child process

    start, goal = SCENES["blob"].pairs[0]
    return ompl_prm.solve_probe(
        make_field("blob", 200), MODEL, python_objective, milestones, seconds, start, goal
    )


def ompl_installed() -> tuple[bool, str]:
    """Whether ``import ompl`` works in this interpreter, and its version or error."""
    check = (
        "import importlib.metadata as m; from ompl import base, geometric; print(m.version('ompl'))"
    )
    done = subprocess.run(
        [sys.executable, "-c", check], capture_output=True, text=True, timeout=120, check=False
    )
    if done.returncode == 0:
        return True, done.stdout.strip()
    return False, _useful_stderr(done.stderr)[-600:]


def ours_at(
    scene: str, samples: int, pairs: Sequence[tuple[Point, Point]], repeats: int = 3
) -> Row:
    """crowdpath at the same n: median build + integrate seconds and raw plan invasiveness."""
    field = make_field(scene, 200)
    totals = []
    for _ in range(repeats):
        gc.collect()
        roadmap, build_s = timed(build_roadmap, field, RoadmapParams(samples))
        _, integrate_s = timed(integrate_arcs, roadmap, field, MODEL, 2)
        totals.append(build_s + integrate_s)
        del roadmap
    planner = Planner(field)
    params = RoadmapParams(samples=samples)
    plans = [planner.plan(s, g, roadmap=params).totals.invasiveness for s, g in pairs]
    return {
        "build_s": float(np.median(totals)),
        "plans": plans,
        "edges": planner.roadmap(params).edge_count,
    }


def solve_probe(cfg: Config, python_objective: bool) -> Row:
    """One bounded child run of PRM*'s own solve(1 s) after growing a small roadmap."""
    arguments = ["solve-probe", "--samples", str(cfg.solve_probe_milestones)]
    arguments += ["--python-objective", str(int(python_objective)), "--seconds", "1.0"]
    status, result, tail = run_child(arguments, timeout=cfg.solve_probe_timeout_s)
    probe: Row = {"status": status, "result": result, "timeout_s": cfg.solve_probe_timeout_s}
    if status != "ok":
        probe["stderr"] = tail
    return probe


def bench_ompl(
    cfg: Config, references: dict[tuple[str, int], float], log: Callable[[str], None]
) -> Row:
    """OMPL PRM* (Python objective) vs crowdpath at equal n: build time and plan quality."""
    installed, version = ompl_installed()
    out: Row = {"installed": installed, "version_or_error": version, "runs": [], "solve_probes": []}
    if not installed:
        log(f"  OMPL not importable: {version}")
        return out
    for python_objective in (True, False):
        label = "python objective" if python_objective else "C++ path-length objective"
        attempts = cfg.solve_probe_attempts if python_objective else 1
        for attempt in range(attempts):
            probe = solve_probe(cfg, python_objective)
            probe.update({"objective": label, "attempt": attempt + 1})
            out["solve_probes"].append(probe)
            result = probe["result"]
            log(
                f"  OMPL solve(1 s) with {label}, attempt {attempt + 1}: {probe['status']}"
                + (f", {result['status']}, {result['seconds']:.2f} s" if result else "")
            )
    for scene, samples in cfg.ompl_runs:
        pairs = SCENES[scene].pairs[: cfg.quality_pairs]
        status, result, tail = run_child(
            ["ompl", "--scene", scene, "--samples", str(samples), "--pairs", str(len(pairs))],
            timeout=cfg.ompl_timeout_s,
        )
        ours = ours_at(scene, samples, pairs)
        run: Row = {
            "scene": scene,
            "samples": samples,
            "status": status,
            "ompl": result,
            "ours": ours,
        }
        if status != "ok":
            run["stderr"] = tail
        if result is not None:
            comparisons = []
            for index, plan in enumerate(result["plans"]):
                reference = references.get((scene, index))
                comparisons.append(
                    {
                        "start": plan["start"],
                        "goal": plan["goal"],
                        "ompl_invasiveness": plan["invasiveness"],
                        "ompl_believed_cost": plan["ompl_cost"],
                        "ompl_graph_directed_invasiveness": plan["directed_invasiveness"],
                        "ours_invasiveness": ours["plans"][index],
                        "reference": reference,
                        "ompl_excess_pct": (
                            None
                            if reference is None
                            else excess_pct(plan["invasiveness"], reference)
                        ),
                        "ours_excess_pct": (
                            None
                            if reference is None
                            else excess_pct(ours["plans"][index], reference)
                        ),
                    }
                )
            run["comparisons"] = comparisons
            callback_s = sum(c["seconds"] for c in result["callbacks"].values())
            run["callback_share"] = callback_s / result["build_s"]
            log(
                f"  OMPL {scene} n={samples}: build {result['build_s']:.1f} s "
                f"({100 * run['callback_share']:.0f} % in Python callbacks) vs ours "
                f"{ours['build_s']:.2f} s"
            )
        else:
            log(f"  OMPL {scene} n={samples}: {status}")
        out["runs"].append(run)
    return out


# ---------------------------------------------------------------------------------------------
# Report


def markdown(results: Row) -> str:
    """The results as markdown tables."""
    lines: list[str] = []
    meta = results["meta"]
    lines += [
        f"# crowdpath core benchmark ({meta['config']})",
        "",
        (
            f"{meta['started']}, {meta['machine']}, Python {meta['python']}, numpy "
            f"{meta['numpy']}, scipy {meta['scipy']}, shapely {meta['shapely']}; core digest "
            f"`{meta['core_digest']}`; load average before {meta['load_before']}, after "
            f"{meta['load_after']}; this run ({', '.join(meta.get('sections', SECTIONS))}) "
            f"took {meta['seconds']:.0f} s. Each section says when it was measured."
        ),
        "",
        (
            "Times are medians over repeats; the machine is shared (2 cores), so expect "
            "noise of tens of percent."
        ),
        "",
    ]

    def mark(value: bool | None) -> str:
        return "" if value is None else ("pass" if value else "**FAIL**")

    if "build" in results:
        lines += [
            "## 1. Roadmap build (blob scene, workers=2)",
            "",
            _provenance(results, "build"),
            "",
            (
                "| grid | n | edges | build_roadmap s | integrate_arcs s | total s (min) "
                "| integrate 1 worker s | target | |"
            ),
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in results["build"]:
            single = r["integrate_1_worker_s"]
            lines.append(
                f"| {r['grid']} | {r['samples']:,} | {r['edges']:,} | "
                f"{r['build_s']['median']:.3f} | {r['integrate_s']['median']:.3f} | "
                f"{r['total_s']['median']:.3f} ({r['total_s']['min']:.3f}) | "
                f"{'' if single is None else format(single['median'], '.3f')} | "
                f"{'' if r['target_total_s'] is None else '<= ' + str(r['target_total_s'])} | "
                f"{mark(r['pass'])} |"
            )
        lines.append("")
    if "memory" in results:
        lines += [
            "## 1b. Peak memory (fresh process per size, build + integrate)",
            "",
            _provenance(results, "memory"),
            "",
            (
                "| grid | n | baseline MB | peak after build MB | peak MB | peak - baseline MB "
                "| retained (cache nbytes) MB | target | |"
            ),
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in results["memory"]:
            if "peak_mb" not in r:
                lines.append(f"| {r['grid']} | {r['samples']:,} | {r['status']} | | | | | | |")
                continue
            lines.append(
                f"| {r['grid']} | {r['samples']:,} | {r['baseline_mb']:.0f} | "
                f"{r['peak_after_build_mb']:.0f} | {r['peak_mb']:.0f} | "
                f"{r['peak_above_baseline_mb']:.0f} | {r['retained_mb']:.0f} | "
                f"{'' if r['target_peak_mb'] is None else '<= ' + str(int(r['target_peak_mb']))}"
                f" | {mark(r['pass'])} |"
            )
        lines.append("")
    if "scaling" in results:
        sc = results["scaling"]
        lines += [
            "## 1c. Scaling curve (blob scene, grid 200, build_roadmap + integrate_arcs)",
            "",
            _provenance(results, "scaling"),
            "",
            (
                "This machine is shared (2 CPUs; load averages above) and slower than a "
                "typical one (about 5x, by issue 10's brief); in this run a 10M-iteration "
                f"empty Python loop took {sc['python_loop_s']:.2f} s. The targets are for this "
                "machine. Each size is "
                "built in fresh processes (after an untimed 500-sample build that loads the "
                "compiled kernels); times are medians, peak RSS (ru_maxrss) the largest, "
                "x 20k the total's ratio to the 20k total."
            ),
            "",
            (
                "| n | edges | processes | build s | arc costs s | total s (min) | x 20k "
                "| peak MB | peak - baseline MB | retained MB | target | |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in sc["rows"]:
            if "total_s" not in r:
                lines.append(f"| {r['samples']:,} | | 0 | failed | | | | | | | | |")
                continue
            target = []
            if r["target_total_s"] is not None:
                target.append(f"<= {r['target_total_s']:g} s")
            if r["target_peak_mb"] is not None:
                target.append(f"<= {r['target_peak_mb']:.0f} MB")
            lines.append(
                f"| {r['samples']:,} | {r['edges']:,} | {r['processes']} | "
                f"{r['build_s']['median']:.2f} | {r['integrate_s']['median']:.2f} | "
                f"{r['total_s']['median']:.2f} ({r['total_s']['min']:.2f}) | "
                f"{'' if r['ratio_to_20k'] is None else format(r['ratio_to_20k'], '.1f')} | "
                f"{r['peak_mb']:.0f} | {r['peak_above_baseline_mb']:.0f} | "
                f"{r['retained_mb']:.0f} | {', '.join(target)} | {mark(r['pass'])} |"
            )
        lines.append("")
    if "latency" in results:
        lines += [
            "## 2. Plan latency (n = 20k, in-process)",
            "",
            _provenance(results, "latency"),
            "",
            "| scene | kind | plans | median ms | p90 ms | max ms | target | |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in results["latency"]:
            ms = r["ms"]
            lines.append(
                f"| {r['scene']} | {r['kind']} | {ms['count']} | {ms['median']:.2f} | "
                f"{ms['p90']:.2f} | {ms['max']:.2f} | "
                f"{'' if r['target_ms'] is None else '<= ' + str(r['target_ms'])} | "
                f"{mark(r['pass'])} |"
            )
        lines += [
            "",
            (
                "cold = first plan to a new goal (links + social and naive Dijkstra "
                "trees); warm = new random start, goal trees cached."
            ),
            "",
        ]
    if "quality" in results:
        q = results["quality"]
        lines += [
            "## 3. Plan quality (n = 20k PRM*, excess invasiveness over the reference)",
            "",
            _provenance(results, "quality"),
            "",
            (
                "| scene | plans | raw mean % | raw max % | refined mean % | refined max % "
                "| naive mean % | target | raw | refined |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for s in q["summary"]:
            lines.append(
                f"| {s['scene']} | {s['plans']} | {s['raw']['mean_pct']:.3f} | "
                f"{s['raw']['max_pct']:.3f} | {s['refined']['mean_pct']:.3f} | "
                f"{s['refined']['max_pct']:.3f} | {s['naive']['mean_pct']:.1f} | "
                f"max <= {s['target_pct']} | {mark(s['pass_raw'])} | {mark(s['pass_refined'])} |"
            )
        first = q["references"][0]
        schedule = results["meta"]["reference_max_segment"]
        lines += [
            "",
            (
                "Reference per pair: the best of two candidates, each planned by Planner and "
                f"refined by refine_path(social_cost) at max_segment {schedule} m then "
                f"{schedule / 2} m: a lattice of {first['lattice_vertices']:,} vertices with "
                f"radius {first['radius_spacings']:.1f} spacings ({first['lattice_edges']:,} "
                f"edges), and a PRM* of {first['dense_prm_vertices']:,} vertices (seed "
                f"{REFERENCE_SEED}, {first['dense_prm_edges']:,} edges). spread = how much "
                "worse the other candidate's local optimum is (a rough size of the reference's "
                "own error). naive = the shortest-length baseline on the same 20k roadmap, "
                "scored socially."
            ),
            "",
            (
                "| scene | start -> goal | lattice | lattice refined | dense PRM* | dense PRM* "
                "refined | reference | from | spread % |"
            ),
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in q["references"]:
            lines.append(
                f"| {r['scene']} | {tuple(r['start'])} -> {tuple(r['goal'])} | "
                f"{r['lattice_unrefined']:.4f} | {r['lattice_refined']:.4f} | "
                f"{r['dense_prm_unrefined']:.4f} | {r['dense_prm_refined']:.4f} | "
                f"{r['invasiveness']:.4f} | {r['best']} | {r['candidate_spread_pct']:.3f} |"
            )
        lines += [
            "",
            "| scene | seed | start -> goal | reference | raw | refined | raw % | refined % |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for d in q["details"]:
            lines.append(
                f"| {d['scene']} | {d['seed']} | {tuple(d['start'])} -> {tuple(d['goal'])} | "
                f"{d['reference']:.4f} | {d['raw']:.4f} | {d['refined']:.4f} | "
                f"{d['raw_excess_pct']:.3f} | {d['refined_excess_pct']:.3f} |"
            )
        lines.append("")
    if "ompl" in results:
        o = results["ompl"]
        lines += ["## 4. OMPL PRM* side by side", "", _provenance(results, "ompl"), ""]
        if not o["installed"]:
            lines += [f"OMPL could not be imported: `{o['version_or_error']}`", ""]
        else:
            lines += [
                (
                    f"ompl {o['version_or_error']} (pip wheel, not a crowdpath dependency). "
                    "Python StateValidityChecker (shapely point test), MotionValidator (exact "
                    "shapely segment test) and OptimizationObjective (motionCost = "
                    "core.integrate_segments)."
                ),
                "",
            ]
            for p in o["solve_probes"]:
                res = p["result"]
                detail = (
                    f"returned '{res['status']}' after {res['seconds']:.2f} s, milestones "
                    f"{res['milestones_before']} -> {res['milestones_after']}"
                    if res
                    else f"did not return within {p['timeout_s']:.0f} s; killed"
                )
                lines.append(
                    f"- PRMstar.solve(1 s) with {p['objective']}, attempt {p['attempt']}: "
                    f"{p['status']}: {detail}"
                )
            lines += [
                "",
                (
                    "OMPL roadmaps are grown with growRoadmap to exactly n milestones; the "
                    "query is PRM::solve's, reproduced in Python (k* nearest links, OMPL's "
                    "undirected edge weights, shortest path), and re-scored with "
                    "core.evaluate_path. 'OMPL believed' is the path's cost by OMPL's "
                    "undirected weights (one direction's cost used both ways); 'OMPL graph "
                    "directed' is the best path on the same OMPL graph with each direction "
                    "costed."
                ),
                "",
                (
                    "| scene | n | OMPL build s | in Python callbacks | OMPL edges | ours "
                    "build+integrate s | ours edges | start -> goal | OMPL believed | OMPL inv "
                    "| OMPL graph directed | ours inv | reference | OMPL % | ours % |"
                ),
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
            ]
            for run in o["runs"]:
                res, ours = run["ompl"], run["ours"]
                if res is None:
                    lines.append(
                        f"| {run['scene']} | {run['samples']:,} | {run['status']} | | |"
                        f" {ours['build_s']:.2f} | {ours['edges']:,} | | | | | | | | |"
                    )
                    continue
                for i, c in enumerate(run["comparisons"]):
                    head = (
                        f"| {run['scene']} | {run['samples']:,} | {res['build_s']:.1f} | "
                        f"{100 * run['callback_share']:.0f} % | {res['edges']:,} | "
                        f"{ours['build_s']:.2f} | {ours['edges']:,} |"
                        if i == 0
                        else "| | | | | | | |"
                    )
                    ref = c["reference"]
                    lines.append(
                        f"{head} {tuple(c['start'])} -> {tuple(c['goal'])} | "
                        f"{c['ompl_believed_cost']:.4f} | {c['ompl_invasiveness']:.4f} | "
                        f"{c['ompl_graph_directed_invasiveness']:.4f} | "
                        f"{c['ours_invasiveness']:.4f} | "
                        f"{'' if ref is None else format(ref, '.4f')} | "
                        f"{'' if ref is None else format(c['ompl_excess_pct'], '.2f')} | "
                        f"{'' if ref is None else format(c['ours_excess_pct'], '.2f')} |"
                    )
            lines.append("")
    if results.get("targets"):
        lines += ["## Targets", "", "| target | measured | |", "|---|---|---|"]
        for t in results["targets"]:
            lines.append(f"| {t['target']} | {t['measured']} | {mark(t['pass'])} |")
        lines.append("")
    return "\n".join(lines)


def collect_targets(results: Row) -> list[Row]:
    """One line per target of the brief, with the measured value."""
    out: list[Row] = []
    for r in results.get("build", []):
        if r["target_total_s"] is not None and r["grid"] == 200:
            out.append(
                {
                    "target": f"build+integrate n={r['samples']:,} <= "
                    f"{r['target_total_s']} s (grid 200)",
                    "measured": f"{r['total_s']['median']:.2f} s",
                    "pass": r["pass"],
                }
            )
    for r in results.get("memory", []):
        if r.get("target_peak_mb") is not None and r["grid"] == 200 and "peak_mb" in r:
            out.append(
                {
                    "target": f"peak RSS n={r['samples']:,} <= {r['target_peak_mb']:.0f} MB "
                    "(grid 200)",
                    "measured": f"{r['peak_mb']:.0f} MB "
                    f"(+{r['peak_above_baseline_mb']:.0f} over baseline)",
                    "pass": r["pass"],
                }
            )
    for r in results.get("scaling", {}).get("rows", []):
        if r.get("target_total_s") is not None and "total_s" in r:
            out.append({
                "target": f"scaling: build + arc costs n={r['samples']:,} <= "
                          f"{r['target_total_s']:g} s (this machine)",
                "measured": f"{r['total_s']['median']:.2f} s",
                "pass": r["total_s"]["median"] <= r["target_total_s"]})
        if r.get("target_peak_mb") is not None and "peak_mb" in r:
            out.append({
                "target": f"scaling: peak RSS n={r['samples']:,} <= {r['target_peak_mb']:.0f} MB",
                "measured": f"{r['peak_mb']:.0f} MB",
                "pass": r["peak_mb"] <= r["target_peak_mb"]})
    for r in results.get("latency", []):
        if r["target_ms"] is not None:
            out.append(
                {
                    "target": f"{r['kind']} plan {r['scene']} median <= {r['target_ms']} ms",
                    "measured": f"{r['ms']['median']:.2f} ms (p90 {r['ms']['p90']:.2f})",
                    "pass": r["pass"],
                }
            )
    for s in results.get("quality", {}).get("summary", []):
        if s["scene"] == "all":
            for kind in ("raw", "refined"):
                out.append(
                    {
                        "target": f"{kind} plans within {s['target_pct']} % of reference "
                        "(max over all)",
                        "measured": f"mean {s[kind]['mean_pct']:.3f} %, max "
                        f"{s[kind]['max_pct']:.3f} %",
                        "pass": s[f"pass_{kind}"],
                    }
                )
    return out


# ---------------------------------------------------------------------------------------------
# Entry points


SECTIONS = ("build", "memory", "scaling", "latency", "quality", "ompl")


def _provenance(results: Row, section: str) -> str:
    """When and on which core digest ``section`` was measured (sections of a partial run
    sit beside older ones in one file)."""
    p = results.get("provenance", {}).get(section) or results["meta"]
    return (f"Measured {p['started']}, core digest `{p['core_digest']}`, {p['config']} "
            f"config, load average before {p['load_before']}.")


def run(cfg: Config, sections: Iterable[str], out_dir: Path) -> Row:
    """Run the selected sections, write core.json and core.md, return the results."""
    wanted = set(sections)
    began = time.perf_counter()

    def log(message: str) -> None:
        print(f"[{time.perf_counter() - began:6.1f} s] {message}", flush=True)

    results: Row = {
        "meta": {
            "config": cfg.name,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %z"),
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}",
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "shapely": shapely.__version__,
            "core_digest": core_digest(),
            "load_before": load_average(),
            "model": asdict(MODEL),
            "scenes": {n: s.description for n, s in SCENES.items()},
            "reference_max_segment": cfg.reference_max_segment,
            "settings": asdict(cfg),
        }
    }
    if "build" in wanted:
        log("1. roadmap build times")
        results["build"] = bench_build(cfg, log)
    if "memory" in wanted:
        log("1b. peak memory (subprocesses)")
        results["memory"] = bench_memory(cfg, log)
    if "scaling" in wanted:
        log("1c. scaling curve (subprocesses)")
        results["scaling"] = bench_scaling(cfg, log)
    if "latency" in wanted:
        log("2. plan latency")
        results["latency"] = bench_latency(cfg, log)
    references: dict[tuple[str, int], float] = {}
    if "quality" in wanted or "ompl" in wanted:
        log("3. plan quality")
        details, summaries, reference_rows = bench_quality(cfg, log)
        results["quality"] = {
            "details": details,
            "summary": summaries,
            "references": reference_rows,
        }
        for name, scene in SCENES.items():
            for index, (start, goal) in enumerate(scene.pairs[: cfg.quality_pairs]):
                match = next(
                    d
                    for d in details
                    if d["scene"] == name
                    and tuple(d["start"]) == start
                    and tuple(d["goal"]) == goal
                )
                references[(name, index)] = match["reference"]
    if "ompl" in wanted:
        log("4. OMPL side by side")
        results["ompl"] = bench_ompl(cfg, references, log)
    results["meta"]["load_after"] = load_average()
    results["meta"]["sections"] = [section for section in SECTIONS if section in wanted]
    results["meta"]["seconds"] = time.perf_counter() - began
    stamp = {k: results["meta"][k] for k in ("started", "core_digest", "config", "load_before")}
    results["provenance"] = {section: stamp for section in SECTIONS if section in results}
    results = _merge_previous(results, out_dir / "core.json")
    results["targets"] = collect_targets(results)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_atomic(out_dir / "core.json", json.dumps(results, indent=1, default=_jsonable))
    table = markdown(results)
    _write_atomic(out_dir / "core.md", table + "\n")
    print()
    print(table)
    log(f"wrote {out_dir / 'core.json'} and {out_dir / 'core.md'}")
    return results


def _merge_previous(results: Row, path: Path) -> Row:
    """``results`` plus the sections of the previous ``path`` that this run did not measure,
    with their own provenance (the previous run's meta when it had none)."""
    if not path.exists():
        return results
    try:
        previous = json.loads(path.read_text())
    except (OSError, ValueError):
        return results
    old_meta = previous.get("meta", {})
    fallback = {k: old_meta.get(k) for k in ("started", "core_digest", "config", "load_before")}
    for section in SECTIONS:
        if section in results or section not in previous:
            continue
        results[section] = previous[section]
        results["provenance"][section] = previous.get("provenance", {}).get(section, fallback)
    return results


def _jsonable(value: object) -> object:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _write_atomic(path: Path, text: str) -> None:
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(text)
    temporary.replace(path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick", action="store_true", help="smaller sizes and fewer repeats (under 2 minutes)"
    )
    parser.add_argument(
        "--only",
        default=",".join(SECTIONS),
        help=f"comma-separated sections to run, of {', '.join(SECTIONS)}",
    )
    parser.add_argument(
        "--scaling", action="store_true",
        help="only the scaling curve (same as --only scaling), merged into core.json",
    )
    parser.add_argument(
        "--out-dir",
        type=Path,
        default=BENCH_DIR / "results",
        help="where core.json and core.md are written",
    )
    parser.add_argument(
        "--quality", action="store_true",
        help="only compare the refinement modes (raw, refine_path, quick_refine) against the "
             "reference; writes quality.json and quality.md")
    # Internal: what a child process measures.
    parser.add_argument(
        "--child", choices=("memory", "scaling", "ompl", "solve-probe"), help=argparse.SUPPRESS
    )
    parser.add_argument("--scene", default="blob", help=argparse.SUPPRESS)
    parser.add_argument("--grid", type=int, default=200, help=argparse.SUPPRESS)
    parser.add_argument("--samples", type=int, default=20_000, help=argparse.SUPPRESS)
    parser.add_argument("--pairs", type=int, default=3, help=argparse.SUPPRESS)
    parser.add_argument("--python-objective", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=float, default=1.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child == "memory":
        emit(child_memory(args.scene, args.grid, args.samples))
        return 0
    if args.child == "scaling":
        emit(child_scaling(args.scene, args.grid, args.samples))
        return 0
    if args.child == "ompl":
        emit(child_ompl(args.scene, args.samples, 0, args.pairs))
        return 0
    if args.child == "solve-probe":
        emit(child_solve_probe(bool(args.python_objective), args.samples, args.seconds))
        return 0
    if args.quality:
        run_refinement(QUICK if args.quick else FULL, args.out_dir)
        return 0
    sections = ["scaling"] if args.scaling else [s.strip() for s in args.only.split(",")
                                                  if s.strip()]
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        parser.error(f"unknown sections: {', '.join(sorted(unknown))}")
    run(QUICK if args.quick else FULL, sections, args.out_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
