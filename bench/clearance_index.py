"""Clearance with an obstacle index against the plain scan (issue 42).

Run from the repository root::

    .venv/bin/python bench/clearance_index.py               # 10k samples, old and new
    .venv/bin/python bench/clearance_index.py --big         # also 100k samples, new only
    .venv/bin/python bench/clearance_index.py --old-samples 2000   # a cheaper old build

Two scenes: ``many`` (39,000 pentagons of 0.15 m circumradius scattered over 200 m x 200 m,
the field of issue 42, about 228k coordinates after the union) and ``concert_hall`` (the
paper's scene, a few walls). For each, the free space is made and a roadmap built (halton,
radius rule, clearance 0 and 0.1 m) once through the index and the clustered union ("new")
and once with both thresholds set out of reach ("old": one union of all obstacles and one
GEOS distance against it per point, today's code before the index). Per-sample clearance is
the time of ``distance_to_obstacles`` on 2,000 random free points (200 for the old path on
``many``, 30 ms a point), after a first call (timed apart) that builds the index. Times are
perf_counter seconds of one run on a shared machine: read them to a factor, not a digit.

Writes ``bench/results/clearance_index.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import core.roadmap.free_space
from core import FreeSpace, RoadmapParams, build_roadmap
from core.field.crowd import CrowdField, uniform_field
from core.paper.scenarios import scenario

RESULTS = ROOT / "bench" / "results"


def many_obstacles(count: int = 39_000, size: float = 200.0, seed: int = 1) -> CrowdField:
    """The issue's field: ``count`` regular pentagons (0.15 m circumradius) at random."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(1.0, size - 1.0, (count, 2))
    angles = np.linspace(0.0, 2.0 * np.pi, 6)[:-1]
    ring = 0.15 * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    obstacles = list(shapely.polygons(centres[:, None, :] + ring[None]))
    return uniform_field((0.0, 0.0, size, size), 1.0, obstacles=obstacles)


@contextmanager
def thresholds(value: int | None):
    """Both thresholds set to ``value`` (10**15: the plain scan, the code before the index;
    0: the index and the clustered union whatever the field; None: as shipped)."""
    saved = core.roadmap.free_space.INDEX_COORDINATES, core.roadmap.free_space.CLUSTER_UNION_OBSTACLES
    if value is not None:
        core.roadmap.free_space.INDEX_COORDINATES = core.roadmap.free_space.CLUSTER_UNION_OBSTACLES = value
    try:
        yield
    finally:
        core.roadmap.free_space.INDEX_COORDINATES, core.roadmap.free_space.CLUSTER_UNION_OBSTACLES = saved


#: The three ways a scene is measured.
MODES = {"new": None, "old": 10**15, "forced_index": 0}


def measure(field: CrowdField, clearance: float, samples: int | None, probes: int,
            seed: int = 0) -> dict[str, Any]:
    """Free space, per-point clearance and (if ``samples``) one build, in seconds."""
    began = time.perf_counter()
    free = FreeSpace(field, clearance)
    out: dict[str, Any] = {"free_space_s": time.perf_counter() - began,
                           "coordinates": int(shapely.get_num_coordinates(free._shape)),
                           "indexed": free.indexed}
    rng = np.random.default_rng(seed)
    b = field.bounds
    points = rng.uniform((b.xmin, b.ymin), (b.xmax, b.ymax), (4 * probes, 2))
    began = time.perf_counter()
    free.contains(points[:1])  # builds this thread's index, if any
    out["first_call_s"] = time.perf_counter() - began
    points = points[free.contains(points)][:probes]
    began = time.perf_counter()
    free.distance_to_obstacles(points)
    out["clearance_us_per_point"] = (time.perf_counter() - began) / len(points) * 1e6
    if samples:
        began = time.perf_counter()
        rm = build_roadmap(field, RoadmapParams(samples=samples, clearance=clearance))
        out["build_s"] = time.perf_counter() - began
        out["samples"] = samples
        out["edges"] = len(rm.edges)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument("--old-samples", type=int, default=10_000,
                        help="samples of the old build on the many-obstacle field (0: skip)")
    parser.add_argument("--big", action="store_true", help="also a 100k build, new only")
    parser.add_argument("--clearances", type=float, nargs="+", default=[0.0, 0.1],
                        help="clearances (m); the old build runs at the first only")
    args = parser.parse_args()
    build_roadmap(uniform_field((0, 0, 10, 10), 1.0, obstacles=[shapely.box(4, 4, 6, 6)]),
                  RoadmapParams(samples=200))  # compiles (or loads) the kernels first
    scenes = {"many": many_obstacles(), "concert_hall": scenario("concert_hall").field}
    rows: list[dict[str, Any]] = []
    for name, field in scenes.items():
        many = name == "many"
        for clearance in args.clearances:
            row: dict[str, Any] = {"scene": name, "clearance": clearance}
            for mode, value in MODES.items():
                if many and mode == "forced_index":
                    continue  # the same as "new" on this field
                samples = args.samples
                if many and mode == "old":
                    samples = args.old_samples if clearance == args.clearances[0] else 0
                with thresholds(value):
                    row[mode] = measure(field, clearance, samples,
                                        200 if many and mode == "old" else 2000)
                print(f"{name} clearance {clearance} {mode}: {row[mode]}", flush=True)
            if many and args.big:
                row["new_100k"] = measure(field, clearance, 100_000, 2000)
                print(f"{name} clearance {clearance} 100k: {row['new_100k']}", flush=True)
            rows.append(row)
    result = {"when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "machine": {"python": platform.python_version(), "cpu": platform.processor(),
                          "shapely": shapely.__version__, "geos": shapely.geos_version_string},
              "thresholds": {"INDEX_COORDINATES": core.roadmap.free_space.INDEX_COORDINATES,
                             "CLUSTER_UNION_OBSTACLES": core.roadmap.free_space.CLUSTER_UNION_OBSTACLES,
                             "PIECE_EDGES": core.roadmap.free_space.PIECE_EDGES},
              "rows": rows}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "clearance_index.json").write_text(json.dumps(result, indent=2) + "\n")
    print(table(rows))


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one line a scene, clearance and mode."""
    header = ("| scene | clearance m | mode | coords | indexed | free space s | "
              "clearance us/pt | build s (samples) |")
    lines = [header, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for mode in ("old", "new", "forced_index", "new_100k"):
            m = r.get(mode)
            if m is None:
                continue
            build = f"{m['build_s']:.2f} ({m['samples']})" if "build_s" in m else "-"
            lines.append(f"| {r['scene']} | {r['clearance']:g} | {mode} | {m['coordinates']} "
                         f"| {m['indexed']} | {m['free_space_s']:.3f} | "
                         f"{m['clearance_us_per_point']:.1f} | {build} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
