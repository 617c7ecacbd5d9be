"""Scoring Nav2's warehouse route graph with a crowd, through the service in-process (issue 36,
item 4: at most 100 ms warm).

Scene: the route graph of Nav2's warehouse map (``warehouse_graph.geojson`` read from
``--data``, default ``../shared/data/maps/nav2`` beside the project, nothing copied into the repository:
96 nodes, 172 directed edges) over a field covering the map's bounds (origin (-15.1, -25),
30 m x 50 m) on a 0.25 m grid (121 x 201 nodes): a crowd circling the middle at up to
1.2 m/s with a denser band across it, and ``--obstacles`` small pillars at seeded random
places (some edges then cross one and come back blocked).

Measured, through an in-process app (FastAPI's TestClient, the body sent as ready bytes,
the answer read and parsed), on a fresh app per option set:

* cold: the first request after the upload (the field decoded, its free space made);
* warm: the same request repeated ``--repeats`` times (median, p90, max);
* core: parse, score and annotate alone (``core.site``), without HTTP and without the
  service's free-space cache (each call makes the field's free space anew), for the split.

Option sets: the defaults; ``time_weight=0.5&max_speed=1.5``; ``clearance=0.3``.

Run from the repository root::

    .venv/bin/python bench/route_graph_bench.py            # about half a minute

Writes ``bench/results/route_graph_bench.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "maps" / "nav2"  # ../shared beside the project

from fastapi.testclient import TestClient  # noqa: E402

from core import CostModel, CrowdField  # noqa: E402
from core.site import annotate_route_graph, parse_route_graph, score_route_graph  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402

BOUNDS = (-15.1, -25.0, 14.9, 25.0)
SPACING = 0.25
OPTIONS: list[dict[str, Any]] = [{}, {"time_weight": 0.5, "max_speed": 1.5},
                                 {"clearance": 0.3}]


def field_body(obstacles: int, seed: int) -> dict[str, Any]:
    """The upload body of the crowd over the warehouse (see the module's docstring)."""
    xmin, ymin, xmax, ymax = BOUNDS
    nx = int(round((xmax - xmin) / SPACING)) + 1
    ny = int(round((ymax - ymin) / SPACING)) + 1
    x, y = np.meshgrid(np.linspace(xmin, xmax, nx), np.linspace(ymin, ymax, ny))
    dx, dy = x - (xmin + xmax) / 2, y - (ymin + ymax) / 2
    r = np.hypot(dx, dy)
    speed = 1.2 * np.tanh(r / 4)
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = np.where(r > 0, -dy / np.where(r > 0, r, 1), 0.0)
        uy = np.where(r > 0, dx / np.where(r > 0, r, 1), 0.0)
    density = 0.2 + 0.8 * np.exp(-(y / 6.0) ** 2)
    rng = np.random.default_rng(seed)
    pillars = []
    for cx, cy in zip(rng.uniform(xmin + 1, xmax - 1, obstacles),
                      rng.uniform(ymin + 1, ymax - 1, obstacles)):
        ring = [[cx - 0.2, cy - 0.2], [cx + 0.2, cy - 0.2], [cx + 0.2, cy + 0.2],
                [cx - 0.2, cy + 0.2], [cx - 0.2, cy - 0.2]]
        pillars.append({"type": "Polygon", "coordinates": [ring]})
    return {"bounds": list(BOUNDS), "density": density.tolist(),
            "velocity_x": (speed * ux).tolist(), "velocity_y": (speed * uy).tolist(),
            "variance": (0.1 + 0.0 * x).tolist(), "obstacles": pillars,
            "name": "warehouse crowd"}


def timed(call) -> tuple[float, Any]:
    began = time.perf_counter()
    value = call()
    return (time.perf_counter() - began) * 1e3, value


def summary(values: list[float]) -> dict[str, float]:
    ordered = sorted(values)
    return {"median_ms": round(statistics.median(ordered), 2),
            "p90_ms": round(ordered[int(0.9 * (len(ordered) - 1))], 2),
            "max_ms": round(ordered[-1], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(DATA))
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--obstacles", type=int, default=40)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    graph_bytes = (Path(args.data) / "warehouse_graph.geojson").read_bytes()
    body = field_body(args.obstacles, args.seed)
    rows = []
    for options in OPTIONS:
        with tempfile.TemporaryDirectory() as tmp, TestClient(create_app(Settings(
                data_dir=Path(tmp) / "store", build_processes=0, parse_processes=0))) as client:
            field_id = client.post("/v1/fields", json=body).json()["id"]
            url = f"/v1/fields/{field_id}/route_graph"

            def post():
                r = client.post(url, params=options, content=graph_bytes,
                                headers={"content-type": "application/geo+json"})
                assert r.status_code == 200, r.text
                return r.json()

            cold, out = timed(post)
            warm = [timed(post)[0] for _ in range(args.repeats)]
            field_: CrowdField = client.app.state.runtime.view("public").field(field_id)
        model = CostModel(min_speed=0.05, max_speed=options.get("max_speed"),
                          time_weight=options.get("time_weight", 0.0))

        def core_only():
            document = orjson.loads(graph_bytes)
            graph = parse_route_graph(document)
            scores = score_route_graph(field_, model, graph, options.get("clearance", 0.0))
            return orjson.dumps(annotate_route_graph(document, graph, scores))

        core_only()
        core = [timed(core_only)[0] for _ in range(args.repeats)]
        edges = [f for f in out["features"] if f["geometry"]["type"] != "Point"]
        rows.append({"options": options, "edges": len(edges),
                     "blocked": sum(e["properties"]["metadata"]["blocked"] for e in edges),
                     "cold_ms": round(cold, 2), "warm": summary(warm), "core_uncached": summary(core)})
    result = {"bench": "route_graph", "graph": "warehouse_graph.geojson",
              "graph_bytes": len(graph_bytes), "bounds": list(BOUNDS), "spacing_m": SPACING,
              "obstacles": args.obstacles, "repeats": args.repeats,
              "python": platform.python_version(), "machine": platform.machine(),
              "rows": rows}
    out_path = ROOT / "bench" / "results" / "route_graph_bench.json"
    out_path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"warehouse route graph ({len(graph_bytes)} bytes), field {BOUNDS} at {SPACING} m, "
          f"{args.obstacles} pillars, {args.repeats} repeats")
    print(f"{'options':<34} {'edges':>5} {'blocked':>7} {'cold ms':>8} {'warm med':>8} "
          f"{'warm p90':>8} {'warm max':>8} {'core*':>8}")
    for row in rows:
        name = "&".join(f"{k}={v}" for k, v in row["options"].items()) or "(defaults)"
        print(f"{name:<34} {row['edges']:>5} {row['blocked']:>7} {row['cold_ms']:>8.1f} "
              f"{row['warm']['median_ms']:>8.1f} {row['warm']['p90_ms']:>8.1f} "
              f"{row['warm']['max_ms']:>8.1f} {row['core_uncached']['median_ms']:>8.1f}")
    print("core*: median of parse + score + annotate in-process, making the free space each "
          "time (the service keeps it)")
    print(f"wrote {out_path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
