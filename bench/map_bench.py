"""Occupancy maps: upload cost and a field on the map (issue 36).

Run from the repository root::

    .venv/bin/python bench/map_bench.py                 # the warehouse map, 5 rounds
    .venv/bin/python bench/map_bench.py --map depot --samples 20000

For the chosen Nav2 map (from ../shared/data/maps/nav2 beside the project, or --data), it times what an
upload does (``read_map``: decoding the image by map_server's rules; ``blocked_polygons``:
the blocked pixels as merged polygons; and the same with ``simplify``), the median of
``--rounds`` runs; then a uniform crowd field on the map (its bounds, its walls as
obstacles; the field's own validation timed) and one cold plan at ``--samples`` roadmap
samples between two free points far apart (the roadmap built from nothing: free space,
sampling, neighbours, collision checks, arc costs, then the search and refinement), as
``Planner.plan`` does for a field's first request. Issue targets: upload <= 2 s, field +
cold plan at 20k samples <= 1 s. Times are perf_counter seconds of one run on a shared
machine: read them to a factor, not a digit.

Writes ``bench/results/map_bench.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core import Planner, RoadmapParams
from core.field.crowd import uniform_field
from core.site import blocked_polygons, read_map

RESULTS = ROOT / "bench" / "results"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "maps" / "nav2"  # ../shared


def timed(call, rounds: int) -> tuple[float, Any]:
    """The median seconds of ``rounds`` calls, and the last call's value."""
    seconds, value = [], None
    for _ in range(rounds):
        began = time.perf_counter()
        value = call()
        seconds.append(time.perf_counter() - began)
    return statistics.median(seconds), value


def far_free_points(occupancy, rng: np.random.Generator) -> tuple[tuple, tuple]:
    """Two free pixel centres far apart (the farthest of 200 random free pairs), m."""
    rows, cols = np.nonzero(~occupancy.blocked)
    picks = rng.choice(rows.size, (200, 2))
    x0, y0 = occupancy.origin
    points = np.stack([x0 + (cols[picks] + 0.5) * occupancy.resolution,
                       y0 + (rows[picks] + 0.5) * occupancy.resolution], axis=-1)
    best = np.argmax(np.linalg.norm(points[:, 0] - points[:, 1], axis=1))
    return tuple(points[best, 0]), tuple(points[best, 1])


def http_upload_seconds(yaml_bytes: bytes, image: bytes, rounds: int) -> float:
    """Median seconds of a first POST /v1/maps (multipart) to an in-process app on a fresh
    SQLite store: the body read, the map read and polygonised on the heavy pool, the
    record stored, the answer; a new frame_id each round makes each upload new."""
    import tempfile

    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    seconds = []
    with tempfile.TemporaryDirectory() as store:
        with TestClient(create_app(Settings(data_dir=Path(store)))) as client:
            for k in range(rounds):
                began = time.perf_counter()
                r = client.post("/v1/maps", files={"yaml": ("m.yaml", yaml_bytes),
                                                   "image": ("m.pgm", image)},
                                data={"frame_id": f"bench-{k}"})
                seconds.append(time.perf_counter() - began)
                assert r.status_code == 201, r.text
    return statistics.median(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="warehouse")
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--samples", type=int, default=20_000)
    parser.add_argument("--simplify", type=float, default=0.05, help="metres")
    args = parser.parse_args()
    yaml_bytes = (args.data / f"{args.map}.yaml").read_bytes()
    image = (args.data / f"{args.map}.pgm").read_bytes()

    warm = uniform_field((0, 0, 10, 10), 1.0, obstacles=[shapely.box(4, 4, 6, 6)])
    Planner(warm).plan((1, 1), (9, 9), roadmap=RoadmapParams(samples=200))  # kernels first

    read_s, occupancy = timed(lambda: read_map(yaml_bytes, image), args.rounds)
    polygons_s, polygons = timed(lambda: blocked_polygons(
        occupancy.blocked, occupancy.resolution, occupancy.origin), args.rounds)
    simplified_s, simplified = timed(lambda: blocked_polygons(
        occupancy.blocked, occupancy.resolution, occupancy.origin, args.simplify),
        args.rounds)
    upload_s = read_s + polygons_s
    http_s = http_upload_seconds(yaml_bytes, image, args.rounds)

    rows: list[dict[str, Any]] = []
    start, goal = far_free_points(occupancy, np.random.default_rng(0))
    for label, obstacles in (("exact", polygons), (f"simplify {args.simplify:g} m", simplified)):
        began = time.perf_counter()
        field = uniform_field(occupancy.bounds, 0.3, (0.4, 0.0), 0.25, (33, 33), obstacles)
        field_s = time.perf_counter() - began
        began = time.perf_counter()
        result = Planner(field).plan(start, goal, roadmap=RoadmapParams(samples=args.samples))
        plan_s = time.perf_counter() - began
        rows.append({"obstacles": label, "polygons": len(obstacles),
                     "vertices": int(shapely.get_num_coordinates(obstacles).sum()),
                     "field_s": field_s, "cold_plan_s": plan_s,
                     "field_and_plan_s": field_s + plan_s,
                     "path_length_m": float(result.totals.length)
                     if hasattr(result.totals, "length") else None})

    out = {"map": args.map, "width": occupancy.width, "height": occupancy.height,
           "resolution": occupancy.resolution, "rounds": args.rounds,
           "samples": args.samples, "read_s": read_s, "polygonise_s": polygons_s,
           "polygonise_simplified_s": simplified_s, "upload_s": upload_s,
           "http_upload_s": http_s,
           "upload_target_s": 2.0, "field_and_plan_target_s": 1.0, "start": start,
           "goal": goal, "fields": rows, "python": platform.python_version(),
           "machine": platform.machine()}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "map_bench.json").write_text(json.dumps(out, indent=2) + "\n")

    print(f"{args.map}: {occupancy.width} x {occupancy.height} px at {occupancy.resolution} m, "
          f"median of {args.rounds}")
    print(f"  read_map          {read_s:7.3f} s")
    print(f"  blocked_polygons  {polygons_s:7.3f} s  ({len(polygons)} polygons)")
    print(f"  upload total      {upload_s:7.3f} s  (target <= 2 s)")
    print(f"  POST /v1/maps     {http_s:7.3f} s  (in-process app, SQLite, first upload)")
    print(f"  with simplify     {simplified_s:7.3f} s  ({len(simplified)} polygons)")
    print(f"\n  {'obstacles':<18}{'polygons':>9}{'vertices':>10}{'field s':>9}"
          f"{'cold plan s':>13}{'total s':>9}   (target <= 1 s at {args.samples} samples)")
    for row in rows:
        print(f"  {row['obstacles']:<18}{row['polygons']:>9}{row['vertices']:>10}"
              f"{row['field_s']:>9.3f}{row['cold_plan_s']:>13.3f}"
              f"{row['field_and_plan_s']:>9.3f}")


if __name__ == "__main__":
    main()
