"""The ``crowdpath`` command: serve the API, plan from a field file, write the OpenAPI spec."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

import orjson

SPEC_PATH = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def spec_text() -> str:
    """The OpenAPI document of the app, as committed under openapi/ (stable formatting)."""
    import tempfile

    from service.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as scratch:
        app = create_app(Settings(data_dir=Path(scratch)))
        spec = app.openapi()
        app.state.runtime.close()
    return json.dumps(spec, indent=2, sort_keys=True) + "\n"


def _point(text: str) -> list[float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    return [x, y]


def _progress_bar(stage: str, done: float) -> None:
    width = 30
    filled = int(round(done * width))
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done * 100:5.1f}% {stage:<18}")
    if done >= 1.0:
        sys.stderr.write("\n")
    sys.stderr.flush()


def cmd_serve(args: argparse.Namespace) -> int:
    import os

    import uvicorn

    if args.data_dir:
        os.environ["CROWDPATH_DATA_DIR"] = str(args.data_dir)
    if args.demo:
        os.environ["CROWDPATH_DEMO"] = "true"
    from service.settings import Settings

    try:
        settings = Settings()
    except ValueError as exc:  # e.g. CROWDPATH_REQUIRE_AUTH without keys: refuse to start
        print(f"crowdpath: invalid configuration: {exc}", file=sys.stderr)
        return 2
    workers = args.workers or settings.workers
    from core import kernel_cache

    print(f"crowdpath: serving on http://{args.host}:{args.port} (store {settings.data_dir}, "
          f"{workers} worker(s)); docs at /docs", file=sys.stderr)
    # Where the compiled kernels are cached (a read-only install without NUMBA_CACHE_DIR has
    # none, and compiles them in every process); /readyz is 503 while they load.
    print(f"crowdpath: compiled kernels cached: {kernel_cache().describe()}", file=sys.stderr)
    # The edge protocol bounds header bytes and time (slowloris); limit_concurrency answers
    # 503 beyond CROWDPATH_MAX_CONNECTIONS connections or running requests per worker.
    uvicorn.run("service.main:app", host=args.host, port=args.port, workers=workers,
                log_level=args.log_level or settings.log_level, access_log=False,
                http="service.edge_protocol:EdgeHttpToolsProtocol",
                limit_concurrency=settings.max_connections)
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from core import Planner, PlanningError
    from service.convert import parse_json_field, plan_arguments, plan_json, profile_request
    from service.schemas import PlanRequest
    from service.settings import Settings

    settings = Settings()
    try:
        field, _, _ = parse_json_field(Path(args.field).read_bytes(), settings)
        request = PlanRequest(start=args.start, goal=args.goal,
                              planner=args.planner, refine=args.refine,
                              roadmap={"samples": args.samples, "seed": args.seed},
                              depart_at=args.depart_at)
        options = plan_arguments(request, settings)
        planner = Planner(field)
        began = time.perf_counter()
        planner.roadmap(options["roadmap"], progress=_progress_bar if sys.stderr.isatty() or
                        args.progress else None)
        result = planner.plan(args.start, args.goal, **options)
    except PlanningError as exc:
        print(f"crowdpath: {exc.message}", file=sys.stderr)
        return 2
    except Exception as exc:  # service-level problems (bad JSON, limits) carry a detail
        detail = getattr(exc, "detail", None)
        if detail is None:
            raise
        print(f"crowdpath: {detail}", file=sys.stderr)
        return 2
    body = plan_json(result, profile_request(args.profile))
    body["seconds"] = time.perf_counter() - began
    sys.stdout.write(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY |
                                  orjson.OPT_INDENT_2, default=lambda a: a.tolist()).decode())
    sys.stdout.write("\n")
    return 0


def cmd_experiments(args: argparse.Namespace) -> int:
    from core.paper.experiments import markdown_table, run_experiments

    def report(name: str, seed: int) -> None:
        print(f"  {name}: seed {seed + 1}/{args.seeds}", file=sys.stderr)

    began = time.perf_counter()
    results = run_experiments(args.scenario or None, seeds=args.seeds, samples=args.samples,
                              refine=not args.no_refine, progress=report)
    table = markdown_table(results)
    header = (f"Social vs naive invasiveness (Kiss et al., ACRA 2019, Table I), "
              f"{args.samples} samples, refine={not args.no_refine}, "
              f"{time.perf_counter() - began:.0f} s.\n\n")
    sys.stdout.write(header + table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(header + table)
    out.with_suffix(".json").write_text(json.dumps(
        [r.__dict__ for r in results], indent=2) + "\n")
    print(f"wrote {out} and {out.with_suffix('.json')}", file=sys.stderr)
    return 0


def cmd_figures(args: argparse.Namespace) -> int:
    from core import Planner, RoadmapParams, TreeDirection
    from core.paper.figures import plan_figure, png_bytes, tree_figure
    from core.paper.scenarios import SCENARIOS

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.scenario or list(SCENARIOS):
        scene = SCENARIOS[name]()
        planner = Planner(scene.field)
        params = RoadmapParams(samples=args.samples)
        result = planner.plan(scene.start, scene.goal, roadmap=params, refine=True)
        title = (f"{scene.title}\nsocial {result.totals.invasiveness:.1f}, naive "
                 f"{result.baseline.invasiveness:.1f}")
        (out / f"{name}_plan.png").write_bytes(png_bytes(plan_figure(
            scene.field, result.path, result.baseline_path, scene.start, scene.goal,
            title=title)))
        tree = planner.tree(scene.start, TreeDirection.FROM_ROOT, params)
        (out / f"{name}_tree.png").write_bytes(png_bytes(tree_figure(
            scene.field, tree, title=f"{scene.title}\nminimally invasive tree from the start")))
        print(f"wrote {out / (name + '_plan.png')} and {out / (name + '_tree.png')}")
    return 0


def cmd_estimate(args: argparse.Namespace) -> int:
    import numpy as np
    import shapely.geometry

    from core import PlanningError
    from core.estimate.timed import estimate_over_time
    from core.estimate.tracks import estimate_field, read_csv, read_frames, tracks_from_records

    path = Path(args.tracks)
    layout = args.format or {".csv": "csv", ".json": "json"}.get(path.suffix.lower(), "frames")
    try:
        text = path.read_text()
        if layout == "frames":
            if args.frame_interval is None:
                print("crowdpath: an ETH/UCY file needs --frame-interval (e.g. 0.4)",
                      file=sys.stderr)
                return 2
            tracks = read_frames(text, args.frame_interval)
        elif layout == "csv":
            tracks = read_csv(text, header=not args.no_header)
        else:
            data = json.loads(text)
            tracks = tracks_from_records(data["tracks"] if isinstance(data, dict) else data)
        options = dict(cell_size=args.cell_size, bandwidth=args.bandwidth,
                       window=(args.window_from, args.window_to), block_below=args.block_below)
        if args.period is not None and args.slice is None:
            print("crowdpath: --period needs --slice (seconds per slice)", file=sys.stderr)
            return 2
        if args.slice is not None:
            timed = estimate_over_time(tracks, args.slice, args.period, **options)
            est = timed.static
        else:
            timed, est = None, estimate_field(tracks, **options)
    except (PlanningError, OSError, ValueError, KeyError) as exc:
        print(f"crowdpath: {getattr(exc, 'message', exc)}", file=sys.stderr)
        return 2
    f = est.field
    body: dict = {"name": args.name or path.stem, "bounds": list(f.bounds)}
    if timed is None:
        body |= {name: getattr(f, name) for name in
                 ("density", "velocity_x", "velocity_y", "variance")}
    else:
        body["times"] = timed.times
        if timed.period is not None:
            body["period"] = timed.period
        body |= {name: np.stack([getattr(s, name) for s in timed.slices]) for name in
                 ("density", "velocity_x", "velocity_y", "variance")}
    body["obstacles"] = [shapely.geometry.mapping(p) for p in f.obstacles]
    Path(args.out).write_bytes(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY))
    if timed is None:
        print(f"wrote {args.out}: {f.shape[1]} x {f.shape[0]} nodes, bandwidth "
              f"{est.bandwidth:.2f} m, {est.tracks} tracks, {est.velocity_samples} velocities, "
              f"max density {f.density.max():.3f} people/m^2", file=sys.stderr)
    else:
        print(f"wrote {args.out}: {len(timed.slices)} slices of {timed.slice:g} s "
              f"(times {timed.times[0]:g} .. {timed.times[-1]:g} s"
              + (f", period {timed.period:g} s" if timed.period is not None else "")
              + f"), {f.shape[1]} x {f.shape[0]} nodes, bandwidth {timed.bandwidth:.2f} m, "
              f"{est.tracks} tracks, {len(timed.fallback)} slices falling back to the static "
              "estimate", file=sys.stderr)
    return 0


def cmd_hash_key(args: argparse.Namespace) -> int:
    from service.auth import key_digest

    digest = key_digest(args.key)
    print(json.dumps({digest: {"tenant": args.tenant, "role": args.role}}))
    return 0


def cmd_openapi(args: argparse.Namespace) -> int:
    text = spec_text()
    target = Path(args.out)
    if args.check:
        if not target.exists() or target.read_text() != text:
            print(f"crowdpath: {target} is out of date; run `crowdpath openapi`", file=sys.stderr)
            return 1
        print(f"{target} is up to date")
        return 0
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(text)
    print(f"wrote {target}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crowdpath", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the HTTP API (uvicorn)")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--workers", type=int, default=None,
                       help="uvicorn worker processes (default CROWDPATH_WORKERS or 1)")
    serve.add_argument("--data-dir", type=Path, default=None, help="store directory")
    serve.add_argument("--log-level", default=None)
    serve.add_argument("--demo", action="store_true",
                       help="preload the paper's four scenarios and the time-dependent "
                       "swapping_lanes demo as fields")
    serve.set_defaults(run=cmd_serve)

    plan = sub.add_parser("plan", help="plan on a field file (JSON as uploaded to the API)")
    plan.add_argument("field", help="FIELD.json")
    plan.add_argument("--start", type=_point, required=True, help="X,Y in metres")
    plan.add_argument("--goal", type=_point, required=True, help="X,Y in metres")
    plan.add_argument("--samples", type=int, default=5000)
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument("--planner", choices=["social", "naive"], default="social")
    plan.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                      help="refine the path locally (default; --no-refine: the roadmap path)")
    plan.add_argument("--profile", action="store_true",
                      help="include the speed profile (at most 200 samples)")
    plan.add_argument("--progress", action="store_true", help="progress bar even if not a tty")
    plan.add_argument("--depart-at", type=float, default=None,
                      help="departure (s, the field's clock) on a field with a time axis; "
                           "default its first time")
    plan.set_defaults(run=cmd_plan)

    from core.paper.scenarios import SCENARIOS

    experiments = sub.add_parser("experiments", help="reproduce the paper's Table I")
    experiments.add_argument("--seeds", type=int, default=5)
    experiments.add_argument("--samples", type=int, default=20000)
    experiments.add_argument("--no-refine", action="store_true")
    experiments.add_argument("--scenario", action="append", choices=list(SCENARIOS))
    experiments.add_argument("--out", default="docs/experiments.md")
    experiments.set_defaults(run=cmd_experiments)

    figures = sub.add_parser("figures", help="draw each scenario's plans and tree as PNGs")
    figures.add_argument("--samples", type=int, default=20000)
    figures.add_argument("--scenario", action="append", choices=list(SCENARIOS))
    figures.add_argument("--out", default="docs")
    figures.set_defaults(run=cmd_figures)

    est = sub.add_parser("estimate", help="estimate a field from pedestrian tracks")
    est.add_argument("tracks", help="ETH/UCY frames file, CSV, or JSON ({tracks: [...]})")
    est.add_argument("--out", required=True, help="FIELD.json (the upload format)")
    est.add_argument("--format", choices=["frames", "csv", "json"], default=None,
                     help="default: by file extension (.csv, .json; else frames)")
    est.add_argument("--frame-interval", type=float, default=None,
                     help="frames files: seconds between annotated frames")
    est.add_argument("--no-header", action="store_true", help="CSV without header: t,id,x,y")
    est.add_argument("--cell-size", type=float, default=0.5, help="grid spacing, m")
    est.add_argument("--bandwidth", type=float, default=None, help="kernel bandwidth, m")
    est.add_argument("--from", dest="window_from", type=float, default=None, help="start, s")
    est.add_argument("--to", dest="window_to", type=float, default=None, help="end, s")
    est.add_argument("--name", default=None)
    est.add_argument("--block-below", type=float, default=None,
                     help="make cells with less support (samples) into obstacles")
    est.add_argument("--slice", type=float, default=None,
                     help="a time-dependent field: seconds per slice (window width)")
    est.add_argument("--period", type=float, default=None,
                     help="with --slice: times wrap around this period, s (86400: daily)")
    est.set_defaults(run=cmd_estimate)

    hashing = sub.add_parser("hash-key", help="print the CROWDPATH_API_KEYS entry for a key")
    hashing.add_argument("key")
    hashing.add_argument("--tenant", required=True)
    hashing.add_argument("--role", choices=["read", "read-write", "metrics"],
                         default="read-write", help="metrics: a scraper's key, for /metrics "
                         "only")
    hashing.set_defaults(run=cmd_hash_key)

    spec = sub.add_parser("openapi", help="write (or --check) the committed OpenAPI spec")
    spec.add_argument("--out", default=str(SPEC_PATH))
    spec.add_argument("--check", action="store_true")
    spec.set_defaults(run=cmd_openapi)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
