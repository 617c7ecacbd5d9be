"""Translations between wire formats (JSON bodies, .npz uploads) and core values."""

from __future__ import annotations

import io
import json
import re
import zipfile
import zlib
from typing import Any, Callable, Optional, TypeVar

import numpy as np
import orjson
import shapely
import shapely.geometry
from pydantic import BaseModel, TypeAdapter, ValidationError

from core import (
    CostMatrix,
    CostModel,
    CrowdField,
    FlowComponent,
    InvalidObstacleError,
    Objective,
    PlanResult,
    Roadmap,
    RoadmapParams,
)
from core.field.crowd import GRID_NAMES
from core.field.timed import TimeDependentField
from service.codec import geojson_positions
from service.decoding import check_decodable
from service.problems import ServiceError, core_problem, limit_exceeded, validation_problem
from service.schemas import FieldUpload, Obstacles, PlanOptions, ProfileSpec, RoadmapSpec, RobotSpec
from service.settings import Settings
from service.sites import Site, require_site
from service.store import FieldRecord, now
from service.store.base import decoded_nbytes

OBSTACLES = TypeAdapter(Optional[Obstacles])


def geometries_to_polygons(obstacles: Any) -> list:
    """GeoJSON geometry, list of them, or None -> shapely geometries (validated by core).

    Raw JSON (from a .npz or the store) is validated against the GeoJSON models first.
    """
    if obstacles is None:
        return []
    if not isinstance(obstacles, BaseModel) and not (
            isinstance(obstacles, list) and all(isinstance(o, BaseModel) for o in obstacles)):
        obstacles = validated(OBSTACLES.validate_python, obstacles, "invalid_obstacle",
                              "Invalid obstacle", ("obstacles",))
        if obstacles is None:
            return []
    single = not isinstance(obstacles, list)
    out = []
    for index, item in enumerate([obstacles] if single else obstacles):
        pointer = "/obstacles" if single else f"/obstacles/{index}"
        for r, ring in enumerate(_rings(item)):
            if list(ring[0]) != list(ring[-1]):
                raise ServiceError(422, "invalid_obstacle", "Invalid obstacle",
                                   f"{pointer}: ring {r} is not closed (GeoJSON rings end at "
                                   "their first position); repeat the first position last",
                                   pointer)
        try:
            out.append(shapely.geometry.shape(item.model_dump()))
        except (ValueError, TypeError, AttributeError, shapely.errors.GEOSException) as exc:
            raise ServiceError(422, "invalid_obstacle", "Invalid obstacle",
                               f"{pointer} is not a usable polygon: {exc}", pointer) from None
    return out


def _rings(geometry: Any) -> list:
    if geometry.type == "Polygon":
        return list(geometry.coordinates)
    return [ring for polygon in geometry.coordinates for ring in polygon]


def check_size(settings: Settings, shape: tuple[int, ...], obstacles: list,
               grid_pointer: str = "/density") -> None:
    cells = int(np.prod(shape)) if shape else 0
    if cells > settings.max_grid_cells:
        raise limit_exceeded("grid cells (nx * ny)", settings.max_grid_cells, cells,
                             grid_pointer)
    vertices = sum(int(shapely.get_num_coordinates(g)) for g in obstacles)
    if vertices > settings.max_obstacle_vertices:
        raise limit_exceeded("obstacle vertices", settings.max_obstacle_vertices, vertices,
                             "/obstacles")
    # Before the field is built (which takes about what decoding it does): a field the
    # field cache cannot hold would be decoded anew by every request.
    polygons = sum(int(shapely.get_num_geometries(g)) for g in obstacles)
    check_decodable(settings, decoded_nbytes(tuple(shape), vertices, polygons), grid_pointer)


def field_from_upload(upload: FieldUpload, settings: Settings, site: Site | None = None
                      ) -> CrowdField | TimeDependentField:
    """Build (and so validate) the core field of a JSON upload; on a map's ``site`` (the
    upload's map_id), over the map's bounds with its walls among the obstacles."""
    try:
        return _field_from_upload(upload, settings, site)
    except InvalidObstacleError as exc:
        if upload.obstacles is not None and not isinstance(upload.obstacles, list):
            exc.parameter = "obstacles"  # one geometry, not a list: no index in the pointer
        raise


def _grid_shape(grid: list, timed: bool) -> tuple[int, ...]:
    """The (ny, nx) of a nested-list grid, times K for a time axis (for the size limit)."""
    if timed:
        return (len(grid), *_grid_shape(grid[0], False)) if grid and isinstance(
            grid[0], list) and grid[0] and isinstance(grid[0][0], list) else (len(grid),)
    return (len(grid), max((len(r) if isinstance(r, list) else 1) for r in grid))


def upload_site(upload: Any, sites: dict[str, Site] | None) -> Site | None:
    """The map an upload (of fields or an estimate) is made on, or None; 422 naming
    /map_id when it gives bounds too, naming /bounds when it gives neither, 404 for a map
    the tenant does not have."""
    if upload.map_id is None:
        return None
    if upload.bounds is not None:
        raise ServiceError(422, "validation_error", "Invalid request",
                           "/map_id: give map_id or bounds, not both (a field on a map "
                           "spans the map's bounds)", "/map_id",
                           errors=[{"pointer": "/map_id", "detail": "map_id and bounds "
                                    "both given"}])
    return require_site(sites, upload.map_id)


def _field_from_upload(upload: FieldUpload, settings: Settings, site: Site | None
                       ) -> CrowdField | TimeDependentField:
    obstacles = geometries_to_polygons(upload.obstacles)
    bounds = upload.bounds
    if site is not None:
        bounds = list(site.bounds)
        obstacles = obstacles + site.polygons()  # the given ones first: errors keep indices
    elif bounds is None:
        raise ServiceError(422, "validation_error", "Invalid request",
                           "/bounds: give bounds ([xmin, ymin, xmax, ymax] m) or map_id",
                           "/bounds", errors=[{"pointer": "/bounds",
                                               "detail": "bounds or map_id is required"}])
    grids = [getattr(upload, name) for name in GRID_NAMES]
    timed = upload.times is not None
    if upload.period is not None and not timed:
        raise ServiceError(422, "invalid_field", "Invalid crowd flow field",
                           "period needs times: a static field has no clock to wrap",
                           "/period")
    if upload.components is not None:
        if any(g is not None for g in grids):
            raise ServiceError(422, "validation_error", "Invalid request",
                               "give either the four grids or components, not both",
                               "/components")
        first = upload.components[0].density
        check_size(settings, _grid_shape(first, timed), obstacles, "/components/0/density")
        components = [FlowComponent(c.density, c.velocity_x, c.velocity_y, c.variance)
                      for c in upload.components]
        if timed:
            return TimeDependentField.superpose(bounds, upload.times, components,
                                                obstacles, upload.period)
        return CrowdField.superpose(bounds, components, obstacles)
    missing = [n for n, g in zip(GRID_NAMES, grids) if g is None]
    if missing:
        raise ServiceError(422, "validation_error", "Invalid request",
                           f"missing grid(s) {', '.join(missing)}: give density, velocity_x, "
                           "velocity_y and variance (or components)", f"/{missing[0]}")
    check_size(settings, _grid_shape(grids[0], timed), obstacles)
    if timed:
        return TimeDependentField.from_grids(bounds, upload.times, *grids,
                                             obstacles=obstacles, period=upload.period)
    return CrowdField.from_grids(bounds, *grids, obstacles=obstacles)


def load_json(body: bytes) -> Any:
    """Parse a JSON body; NaN, Infinity and out-of-range numbers parse (as nan or inf) so
    that validation can point at the offending value instead of calling the body malformed.
    A malformed body is a 400 problem saying where (position, line, column)."""
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        try:
            return json.loads(body)
        except (ValueError, RecursionError):
            raise ServiceError(400, "malformed_json", "Malformed JSON",
                               f"the body is not valid JSON at position {exc.pos}: {exc}",
                               "/") from None


M = TypeVar("M", bound=BaseModel)


def validated(validate: Callable[[Any], Any], data: Any, code: str = "validation_error",
              title: str = "Invalid request", prefix: tuple[str, ...] = ()) -> Any:
    """``validate(data)``, or a 422 problem listing every error with its pointer (locations
    under ``prefix`` in the body)."""
    try:
        return validate(data)
    except ValidationError as exc:
        problem = validation_problem([{**e, "loc": (*prefix, *e["loc"])} for e in exc.errors()])
        raise ServiceError(422, code, title, problem["detail"], problem["pointer"],
                           errors=problem["errors"]) from None


def parse_body(body: bytes, model: type[M],
               precheck: Callable[[Any], None] | None = None) -> M:
    """A JSON body validated as ``model``, or the 400 / 422 problem saying what is wrong
    (for routes that read their body themselves). ``precheck`` sees the parsed JSON before
    validation, to refuse lists over a limit without validating every item."""
    data = load_json(body)
    if precheck is not None:
        precheck(data)
    try:
        return model.model_validate(data)
    except ValidationError:
        if LONG_INTEGER.search(body) is not None:
            data = _exact_integers(body, data)
    return validated(model.model_validate, data)


#: A run of 20 or more digits: maybe an integer beyond 64 bits, which orjson reads as a float.
LONG_INTEGER = re.compile(rb"\d{20,}")


def _exact_integers(body: bytes, data: Any) -> Any:
    """``body`` parsed again by the standard library, whose integers are exact, so that
    validation and limits name the number the client sent (``data`` if that fails)."""
    try:
        return json.loads(body)
    except (ValueError, RecursionError):
        return data


def list_length(data: Any, key: str) -> int:
    """How many items the list at ``data[key]`` of a parsed body holds (0 if it is not a
    list: validation will say what is wrong with it)."""
    value = data.get(key) if isinstance(data, dict) else None
    return len(value) if isinstance(value, list) else 0


def check_length(data: Any, key: str, limit: int, name: str) -> None:
    """A 413 problem if the list ``data[key]`` holds more than ``limit`` items."""
    count = list_length(data, key)
    if count > limit:
        raise limit_exceeded(name, limit, count, f"/{key}")




def parse_json_field(body: bytes, settings: Settings, sites: dict[str, Site] | None = None
                     ) -> tuple[CrowdField, str | None, Site | None]:
    """A field from a JSON upload body (see :class:`FieldUpload`), its name and the map it
    is on (one of ``sites``, the maps its map_id may name, looked up beforehand)."""
    data = load_json(body)
    if isinstance(data, dict) and data.get("obstacles") is not None:
        # Count vertices on the raw JSON: validating a huge polygon first costs too much.
        limit = settings.max_obstacle_vertices
        count = geojson_positions(data["obstacles"])
        if count > limit:
            raise limit_exceeded("obstacle vertices", limit, count, "/obstacles")
    upload = validated(FieldUpload.model_validate, data)
    site = upload_site(upload, sites)
    return field_from_upload(upload, settings, site), upload.name, site


#: Characters of GeoJSON text an obstacle vertex may take in a .npz upload: ``[-1234.5678901,
#: 1234.5678901], `` is 30; 48 leaves room for more digits and indentation.
OBSTACLE_TEXT_CHARS_PER_VERTEX = 48
#: Characters of obstacle text allowed besides the vertices (type names, brackets).
OBSTACLE_TEXT_SLACK = 4096


def obstacle_text_limit(settings: Settings) -> int:
    """Most characters of obstacle GeoJSON text a .npz upload may hold."""
    return OBSTACLE_TEXT_CHARS_PER_VERTEX * settings.max_obstacle_vertices + OBSTACLE_TEXT_SLACK


def parse_npz_field(body: bytes, settings: Settings, sites: dict[str, Site] | None = None
                    ) -> tuple[CrowdField, str | None, None]:
    """A field as a .npz archive: arrays ``bounds`` (4,), ``density``, ``velocity_x``,
    ``velocity_y``, ``variance`` (ny, nx), optional 0-d string arrays ``name`` and
    ``obstacles`` (GeoJSON geometry or list, as JSON text)."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(body))
        infos = archive.infolist()
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise ServiceError(400, "malformed_npz", "Malformed .npz upload",
                           f"the body is not a readable .npz (zip) archive: {exc}") from None
    # Declared sizes guard against decompression bombs before anything is inflated: five
    # float64 grids, a MiB for small arrays, and the obstacle text (numpy stores text as
    # UTF-32, 4 bytes a character).
    declared = sum(i.file_size for i in infos)
    text_limit = obstacle_text_limit(settings)
    limit = 8 * 5 * settings.max_grid_cells + (1 << 20) + 4 * text_limit
    if declared > limit:
        raise limit_exceeded("uncompressed .npz bytes", limit, declared)
    for info in infos:  # the .npy headers say each array's shape: check before reading
        if not info.filename.endswith(".npy"):
            continue
        try:
            with archive.open(info) as member:
                version = np.lib.format.read_magic(member)
                read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                        else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read(member)
        except (ValueError, OSError, zipfile.BadZipFile, EOFError, zlib.error) as exc:
            raise ServiceError(400, "malformed_npz", "Malformed .npz upload",
                               f"{info.filename} cannot be read: {exc}") from None
        if info.filename == "obstacles.npy":
            _check_obstacle_header(shape, dtype, text_limit)
        cells = int(np.prod(shape, dtype=object)) if shape else 1
        if cells > settings.max_grid_cells:
            array = info.filename[:-len(".npy")]
            raise ServiceError(413, "limit_exceeded", "Request exceeds a limit",
                               f"{array} holds {cells} values; grid cells (nx * ny) are "
                               f"limited to {settings.max_grid_cells}: split the request or "
                               "ask the operator to raise the limit", "/" + array,
                               limit="grid cells (nx * ny)", maximum=settings.max_grid_cells,
                               actual=cells)
    try:
        with np.load(io.BytesIO(body), allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, zlib.error) as exc:
        raise ServiceError(400, "malformed_npz", "Malformed .npz upload",
                           f"an array in the archive cannot be read: {exc}") from None
    except MemoryError:
        raise limit_exceeded("uncompressed .npz bytes", limit, declared) from None
    missing = [n for n in ("bounds", *GRID_NAMES) if n not in arrays]
    if missing:
        raise ServiceError(422, "invalid_field", "Invalid crowd flow field",
                           f"the archive lacks array(s) {', '.join(missing)}", f"/{missing[0]}")
    for name in ("bounds", *GRID_NAMES):
        if arrays[name].dtype.kind not in "fiu":
            raise ServiceError(422, "invalid_field", "Invalid crowd flow field",
                               f"array {name} must be numeric, got dtype {arrays[name].dtype}",
                               f"/{name}")
    obstacles = []
    if "obstacles" in arrays:
        obstacles = geometries_to_polygons(_obstacle_json(arrays["obstacles"], settings))
    check_size(settings, arrays["density"].shape, obstacles)
    name = str(arrays["name"][()]) if "name" in arrays else None
    bounds = arrays["bounds"].reshape(-1).tolist()
    field = _npz_field(arrays, bounds, obstacles)
    return field, name, None  # (an archive names no map)


def _npz_field(arrays: dict[str, np.ndarray], bounds: list,
               obstacles: list) -> CrowdField | TimeDependentField:
    """A static field, or with an array ``times`` (K,) (and optional ``period``, one
    number) a time-dependent one whose grids are (K, ny, nx)."""
    for name in ("times", "period"):
        if name in arrays and arrays[name].dtype.kind not in "fiu":
            raise ServiceError(422, "invalid_field", "Invalid crowd flow field",
                               f"array {name} must be numeric, got dtype {arrays[name].dtype}",
                               f"/{name}")
    period = None
    if "period" in arrays:
        if arrays["period"].size != 1:
            raise ServiceError(422, "invalid_field", "Invalid crowd flow field",
                               "period must be one number (seconds)", "/period")
        period = float(arrays["period"].reshape(-1)[0])
    if "times" not in arrays:
        if period is not None:
            raise ServiceError(422, "invalid_field", "Invalid crowd flow field",
                               "period needs times: a static field has no clock to wrap",
                               "/period")
        return CrowdField.from_grids(bounds, *(arrays[n] for n in GRID_NAMES),
                                     obstacles=obstacles)
    return TimeDependentField.from_grids(bounds, arrays["times"],
                                         *(arrays[n] for n in GRID_NAMES),
                                         obstacles=obstacles, period=period)


def _check_obstacle_header(shape: tuple[int, ...], dtype: np.dtype, text_limit: int) -> None:
    """Refuse an obstacles member that is not one string, or longer than ``text_limit``
    characters, from its .npy header (before it is inflated)."""
    if shape != () or dtype.kind not in "US":
        raise ServiceError(422, "invalid_obstacle", "Invalid obstacle",
                           "obstacles must be one string (a 0-d str array) of GeoJSON text, "
                           f"not an array of shape {tuple(shape)} and dtype {dtype}",
                           "/obstacles")
    characters = dtype.itemsize // (4 if dtype.kind == "U" else 1)
    if characters > text_limit:
        raise ServiceError(413, "limit_exceeded", "Request exceeds a limit",
                           f"the obstacles text holds {characters} characters; obstacle text "
                           f"characters are limited to {text_limit} (48 a vertex): split the "
                           "request or ask the operator to raise the limit", "/obstacles",
                           limit="obstacle text characters", maximum=text_limit,
                           actual=characters)


def _obstacle_json(array: np.ndarray, settings: Settings) -> Any:
    """The parsed GeoJSON of a .npz obstacles string, its vertices counted before any
    validation or geometry (413 over max_obstacle_vertices); orjson's depth limit (1024)
    turns deep nesting into a 422 instead of a RecursionError."""
    try:
        data = orjson.loads(str(array[()]))
    except orjson.JSONDecodeError as exc:
        raise ServiceError(422, "invalid_obstacle", "Invalid obstacle",
                           f"obstacles must be GeoJSON text: {exc}", "/obstacles") from None
    count = geojson_positions(data)
    if count > settings.max_obstacle_vertices:
        raise limit_exceeded("obstacle vertices", settings.max_obstacle_vertices, count,
                             "/obstacles")
    return data


def field_record(field: CrowdField | TimeDependentField, name: str | None,
                 site: Site | None = None) -> FieldRecord:
    """The record to store of a field (made on the map of ``site``, if given). A
    time-dependent field's grids are stacked (K, ny, nx), with its ``times`` (K,) and
    ``period`` (one number, if any) as two more arrays, so both stores keep it with no
    schema of their own."""
    if isinstance(field, TimeDependentField):
        grids = {n: np.stack([getattr(s, n) for s in field.slices]) for n in GRID_NAMES}
        grids["times"] = np.asarray(field.times)
        if field.period is not None:
            grids["period"] = np.array([field.period])
    else:
        grids = {n: np.asarray(getattr(field, n)) for n in GRID_NAMES}
    obstacles = [shapely.geometry.mapping(p) for p in field.obstacles]
    return FieldRecord(field.digest, name, now(), tuple(field.bounds), grids,
                       json.loads(json.dumps(obstacles)), field.nbytes,
                       None if site is None else site.map_id,
                       None if site is None else site.frame_id)


def with_obstacles(field: CrowdField | TimeDependentField, extra: list
                   ) -> CrowdField | TimeDependentField:
    """The field with ``extra`` polygons (a map's walls) after its own obstacles (an
    estimate's unsupported cells), validated again."""
    if not extra:
        return field
    if isinstance(field, TimeDependentField):
        grids = [np.stack([getattr(s, n) for s in field.slices]) for n in GRID_NAMES]
        return TimeDependentField.from_grids(field.bounds, field.times, *grids,
                                             obstacles=[*field.obstacles, *extra],
                                             period=field.period)
    return CrowdField.from_grids(field.bounds, *(getattr(field, n) for n in GRID_NAMES),
                                 obstacles=[*field.obstacles, *extra])


def field_from_record(record: FieldRecord) -> CrowdField | TimeDependentField:
    obstacles = geometries_to_polygons(record.obstacles)
    if record.times is not None:
        period = record.grids.get("period")
        return TimeDependentField.restore(
            record.id, record.bounds, record.times, *(record.grids[n] for n in GRID_NAMES),
            obstacles=obstacles,
            period=None if period is None else float(np.asarray(period).reshape(-1)[0]))
    return CrowdField.restore(record.id, record.bounds, *(record.grids[n] for n in GRID_NAMES),
                              obstacles=obstacles)


def roadmap_params(spec: RoadmapSpec, settings: Settings,
                   pointer_prefix: str = "/roadmap") -> RoadmapParams:
    """Core roadmap parameters from a request's spec (``pointer_prefix``: where the spec
    sits in the body)."""
    samples = settings.default_samples if spec.samples is None else spec.samples
    if samples > settings.max_samples:
        raise limit_exceeded("roadmap samples", settings.max_samples, samples,
                             f"{pointer_prefix}/samples")
    return RoadmapParams(samples=samples, seed=spec.seed, sampler=spec.sampler.value,
                         connection=spec.connection.value, radius_factor=spec.radius_factor,
                         clearance=spec.clearance)


def cost_model(robot: RobotSpec, time_weight: float) -> CostModel:
    return CostModel(min_speed=robot.min_speed, max_speed=robot.max_speed,
                     time_weight=time_weight)


def plan_arguments(options: PlanOptions, settings: Settings,
                   roadmap: RoadmapParams | None = None) -> dict[str, Any]:
    """Core arguments of a request's plan options. With ``roadmap_id`` the roadmap's
    parameters are the stored ones, looked up by the caller (``roadmap``); giving both
    ``roadmap_id`` and ``roadmap`` is a 422 naming ``/roadmap_id``."""
    if options.roadmap_id is not None:
        if "roadmap" in options.model_fields_set:
            raise ServiceError(422, "validation_error", "Invalid request",
                               "give either roadmap (parameters, built on first use) or "
                               "roadmap_id (a roadmap built already), not both",
                               "/roadmap_id")
        if roadmap is None:
            raise ServiceError(422, "validation_error", "Invalid request",
                               "roadmap_id names a roadmap of the service's store; here give "
                               "roadmap parameters instead", "/roadmap_id")
    elif roadmap is None:
        roadmap = roadmap_params(options.roadmap, settings)
    if "max_detour" not in type(options).model_fields:  # matrices and trees take no cap
        max_detour = None
    elif "max_detour" in options.model_fields_set:
        max_detour = options.max_detour  # null: no cap, whatever the service's default
    else:
        max_detour = settings.default_max_detour
    return {"roadmap": roadmap,
            "model": cost_model(options.robot, options.time_weight),
            "objective": Objective(options.planner.value), "refine": options.refine,
            "max_detour": max_detour, "depart_at": options.depart_at}


def for_field(args: dict[str, Any], field_: object, options: PlanOptions) -> dict[str, Any]:
    """``args`` (of :func:`plan_arguments`) for a plan on ``field_``: the service's default
    cap (``CROWDPATH_DEFAULT_MAX_DETOUR``) is for static fields, since core refuses
    ``max_detour`` on a time-dependent one; a cap the request gives is passed on (and
    refused there, 422 naming ``/max_detour``)."""
    if (isinstance(field_, TimeDependentField) and args.get("max_detour") is not None
            and "max_detour" not in options.model_fields_set):
        return {**args, "max_detour": None}
    return args


def matrix_json(m: CostMatrix, annotations: list, precision: int | None) -> dict[str, Any]:
    """The requested figures of a matrix (arrays, NaN for null), rounded to ``precision``
    decimal places if given; ``annotations`` are MatrixAnnotation values."""
    body: dict[str, Any] = {}
    for name in dict.fromkeys(a.value for a in annotations):  # in request order, once
        values = getattr(m, name)
        body[name] = values if precision is None else np.round(values, precision)
    body["trees_grown"] = m.trees_grown
    body["problems"] = [{"side": p.side, "index": p.index,
                         "problem": core_problem(p.error)[1]} for p in m.problems]
    return body


def roadmap_info(rm: Roadmap) -> dict[str, Any]:
    p = rm.params
    return {"id": rm.key, "samples": p.samples, "seed": p.seed, "sampler": p.sampler.value,
            "connection": p.connection.value, "radius_factor": p.radius_factor,
            "clearance": p.clearance, "vertices": rm.vertex_count, "edges": rm.edge_count,
            "radius": rm.radius}


def params_json(params: RoadmapParams) -> dict[str, Any]:
    return {"samples": params.samples, "seed": params.seed, "sampler": params.sampler.value,
            "connection": params.connection.value, "radius_factor": params.radius_factor,
            "clearance": params.clearance}


def totals_json(t) -> dict[str, float]:
    return {"invasiveness": t.invasiveness, "objective": t.objective, "length": t.length,
            "duration": t.duration}


def detour_json(d) -> dict[str, Any]:
    """The ``detour`` member of a plan answer (a core DetourOutcome)."""
    return {"max_detour": d.max_detour, "detour": d.detour, "multiplier": d.multiplier,
            "binding": d.binding, "naive_only": d.naive_only, "searches": d.searches}


def profile_request(profile: ProfileSpec | bool) -> ProfileSpec | None:
    """The ProfileSpec a request's ``profile`` option stands for, or None to leave it out."""
    if profile is True:
        return ProfileSpec()
    if profile is False:
        return None
    return profile


def plan_json(result: PlanResult, profile: ProfileSpec | None = None) -> dict[str, Any]:
    """A plan answer; ``profile`` is the ProfileSpec to sample it at, or None to leave it out
    (then nothing is integrated: the totals come from the roadmap's arcs)."""
    t, b = result.totals, result.baseline
    body: dict[str, Any] = {
        "planner": result.objective.value,
        "path": result.path,
        "invasiveness": t.invasiveness, "objective": t.objective, "length": t.length,
        "duration": t.duration,
        "naive": totals_json(b),
        "improvement": (1.0 - t.invasiveness / b.invasiveness) if b.invasiveness > 0 else None,
        "refined": result.refined,
        "roadmap": roadmap_info(result.roadmap),
        "detour": None if result.detour is None else detour_json(result.detour),
        "depart_at": result.depart_at, "arrive_at": result.arrive_at,
    }
    if profile is not None:
        p = result.sampled_profile(profile.max_points, profile.spacing)
        body["profile"] = {"s": p.s, "t": p.t, "x": p.x, "y": p.y, "speed": p.speed,
                           "invasiveness_rate": p.invasiveness_rate,
                           "invasiveness": p.invasiveness}
    return body


def plan_feature_json(result: PlanResult, profile: ProfileSpec | None = None) -> dict[str, Any]:
    """A plan answer as a GeoJSON Feature: the path as a LineString, the rest as properties."""
    body = plan_json(result, profile)
    path = body.pop("path")
    return {"type": "Feature",
            "geometry": {"type": "LineString", "coordinates": path},
            "properties": body}
