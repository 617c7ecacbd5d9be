"""What the OpenAPI document says about error answers and security, in one table.

Each operation lists the problem codes it can answer (:data:`OPERATIONS`); the document's
error responses are built from that list, one response per status, whose description names
the codes and whose headers are those the service sends with them (``Retry-After`` on 429,
503 and 507, ``WWW-Authenticate`` on 401). The lists follow the code paths:

- every route but the probes sits behind :class:`service.edge.TrustedHosts` (400
  ``untrusted_host``) and may fail unexpectedly (500 ``internal_error``);
- routes with a role dependency (:mod:`service.auth`) answer 401 and 403; writes (POST,
  DELETE) in open mode are refused 403 ``cross_site_request`` from another site;
- routes that read the store answer 503 ``store_unavailable`` when it does not answer, and
  routes that write to it 507 ``insufficient_storage``;
- routes that run work in the heavy pool (:class:`service.admission.HeavyPool`: planning,
  pictures, uploads, estimates, grid reads, and any JSON body over 64 KiB) answer 503
  ``overloaded`` and 504 ``timeout``; those that need a roadmap another replica is
  building answer 503 ``building_elsewhere``, and 503 ``build_died`` if the worker process
  building it dies;
- JSON bodies answer 400 ``malformed_json``, 415, 422 ``validation_error`` and 413 (the
  body limit of :class:`service.app.BodyLimit`, and each route's own limits).

Security: every operation that takes a key is ``[{HTTPBearer: []}, {}]``, a key or none,
since a service without configured keys is open. That is said once, as the document's
``security``, which every such operation inherits, and the operations that never look at a
key (the probes) say ``security: []``: openapi-python-client 0.29 makes an operation that
lists any security of its own take only an ``AuthenticatedClient``, even with the anonymous
``{}`` among its options (its issue 1372), while an inherited one leaves it taking a plain
``Client`` too.
"""

from __future__ import annotations

from typing import Any

from service.problems import MEDIA_TYPE
from service.schemas import ProblemCode as C

#: Each code's HTTP status, what it means, and whether its answers carry Retry-After.
CODES: dict[C, tuple[int, str, bool]] = {
    C.malformed_json: (400, "the body is not valid JSON", False),
    C.malformed_npz: (400, "the body is not a readable .npz archive", False),
    C.malformed_multipart: (400, "the body is not readable multipart/form-data", False),
    C.untrusted_host: (400, "the Host header is not one the service answers for", False),
    C.unauthorized: (401, "no API key, or an unknown one (when keys are configured)", False),
    C.forbidden: (403, "the key's role may not do this", False),
    C.cross_site_request: (403, "a write sent by a page of another site to an open service",
                           False),
    C.not_found: (404, "no field (or roadmap, or map) with this id", False),
    C.build_lost: (503, "the replica building the roadmap stopped before it finished (a "
                   "failed build's error; POST the build again)", True),
    C.roadmap_not_ready: (409, "roadmap_id names a roadmap still queued or being built "
                           "(href: its status)", True),
    C.roadmap_failed: (409, "roadmap_id names a roadmap whose build failed (error: why)",
                       False),
    C.limit_exceeded: (413, "over a configured limit (limit, maximum and actual say which)",
                       False),
    C.unsupported_media_type: (415, "a body of a content type this operation does not take",
                               False),
    C.validation_error: (422, "invalid parameters or body (errors lists each, with its "
                         "pointer)", False),
    C.invalid_field: (422, "the grids are not a usable crowd flow field", False),
    C.invalid_obstacle: (422, "an obstacle is not a usable polygon", False),
    C.invalid_parameter: (422, "a parameter is out of its range for this field", False),
    C.invalid_tracks: (422, "the tracks cannot be read or used", False),
    C.invalid_graph: (422, "the route graph cannot be read as Nav2 reads it (pointer: the "
                      "feature and property at fault)", False),
    C.invalid_map: (422, "the map's YAML (pointer: /yaml/<key>) or image (/image) cannot "
                    "be read by map_server's rules", False),
    C.out_of_bounds: (422, "a point is outside the field", False),
    C.blocked_point: (422, "a point is inside an obstacle", False),
    C.no_connection: (422, "a point cannot reach the roadmap", False),
    C.no_path: (422, "no path joins start and goal", False),
    C.planning_error: (422, "planning failed", False),
    C.too_many_requests: (429, "the tenant has max_waiting_pictures_per_tenant pictures "
                          "waiting", True),
    C.too_many_builds: (429, "the tenant has max_builds_per_tenant builds queued or running",
                        True),
    C.internal_error: (500, "a bug: the service failed to answer (logged)", False),
    C.overloaded: (503, "every heavy thread is busy and the queue is full", True),
    C.build_queue_full: (503, "the service has max_builds builds queued or running", True),
    C.building_elsewhere: (503, "another replica is still building the roadmap", True),
    C.build_died: (503, "the process building the roadmap died (killed for memory, say); "
                   "the build may be asked for again", True),
    C.store_unavailable: (503, "the database does not answer just now", True),
    C.not_ready: (503, "the store does not answer or has no room to write", False),
    C.timeout: (504, "the request took longer than request_timeout (its work is cancelled)",
                False),
    C.cancelled: (504, "the request took longer than request_timeout (its work is "
                  "cancelled)", False),
    C.build_cancelled: (409, "the build was cancelled by DELETE (a cancelled build's error)",
                        False),
    C.build_too_slow: (422, "the roadmap build ran longer than max_build_seconds and was "
                       "stopped: fewer samples or a simpler obstacle set", False),
    C.roadmap_ready: (409, "the roadmap is built and stored: there is no build to cancel",
                      False),
    C.build_not_cancellable: (409, "the roadmap is being built for a plan request only, "
                              "not by POST .../roadmaps", False),
    C.build_elsewhere: (409, "another replica runs the build: cancel it there", False),
    C.request_timeout: (408, "the request body paused longer than body_idle_timeout or "
                        "arrived slower than min_body_rate; send it at once", False),
    C.insufficient_storage: (507, "the store has no room left; nothing was stored", True),
}

# Building blocks (see the module's docstring for where each comes from).
EDGE = [C.untrusted_host, C.internal_error]
KEYED = [*EDGE, C.unauthorized, C.forbidden]
READ = [*KEYED, C.store_unavailable]
WRITE = [*READ, C.cross_site_request]
JSON_BODY = [C.malformed_json, C.unsupported_media_type, C.validation_error, C.limit_exceeded,
             C.request_timeout]
HEAVY = [C.overloaded, C.timeout]
POINTS = [C.out_of_bounds, C.blocked_point, C.no_connection]
PLANNING = [*WRITE, *JSON_BODY, *HEAVY, *POINTS, C.not_found, C.invalid_parameter, C.no_path,
            C.planning_error, C.building_elsewhere, C.build_died, C.roadmap_not_ready,
            C.roadmap_failed, C.build_too_slow, C.too_many_builds]

#: operationId -> the problem codes the operation can answer.
OPERATIONS: dict[str, list[C]] = {
    "list_fields": [*READ, C.validation_error],
    "upload_field": [*WRITE, *JSON_BODY, *HEAVY, C.malformed_npz, C.invalid_field,
                     C.invalid_obstacle, C.not_found, C.insufficient_storage],
    "estimate": [*WRITE, *JSON_BODY, *HEAVY, C.invalid_tracks, C.invalid_parameter,
                 C.invalid_field, C.not_found, C.insufficient_storage],
    "upload_map": [*WRITE, C.malformed_multipart, C.unsupported_media_type,
                   C.validation_error, C.limit_exceeded, C.request_timeout, *HEAVY,
                   C.invalid_map, C.insufficient_storage],
    "list_maps": [*READ, C.validation_error],
    "get_map": [*READ, C.not_found],
    "get_map_obstacles": [*READ, C.not_found],
    "render_map": [*READ, *HEAVY, C.not_found],
    "delete_map": [*WRITE, C.not_found, C.insufficient_storage],
    "get_field": [*READ, *HEAVY, C.not_found, C.validation_error, C.limit_exceeded],
    "get_field_npz": [*READ, *HEAVY, C.not_found],
    "delete_field": [*WRITE, C.not_found, C.insufficient_storage],
    "plan": PLANNING,
    "plan_geojson": PLANNING,
    "plan_nav_path": PLANNING,
    "plan_batch": PLANNING,
    "matrix": PLANNING,
    "tree": PLANNING,
    "point_query": [*WRITE, *JSON_BODY, *HEAVY, C.not_found, C.out_of_bounds],
    "score_route_graph": [*WRITE, *JSON_BODY, *HEAVY, C.not_found, C.invalid_graph,
                          C.invalid_parameter],
    "build": [*WRITE, *JSON_BODY, *HEAVY, C.not_found, C.invalid_parameter,
              C.too_many_builds, C.build_queue_full],
    "cancel_build": [*WRITE, C.not_found, C.roadmap_ready, C.build_not_cancellable,
                     C.build_elsewhere],
    "list_roadmaps": [*READ, C.not_found],
    "roadmap_status": [*READ, C.not_found],
    "render": [*READ, *HEAVY, *POINTS, C.not_found, C.validation_error, C.limit_exceeded,
               C.invalid_parameter, C.no_path, C.planning_error, C.building_elsewhere,
               C.build_died, C.too_many_requests],
    "get_speed_mask": [*READ, *HEAVY, C.not_found, C.validation_error, C.limit_exceeded,
                       C.invalid_parameter],
    "healthz": [C.internal_error],
    "readyz": [C.not_ready, C.internal_error],
    "metrics": KEYED,
}

HEADERS = {
    "Retry-After": {"description": "Seconds to wait before retrying",
                    "schema": {"type": "integer", "minimum": 0}},
    "WWW-Authenticate": {"description": "Bearer, and why the key was refused",
                         "schema": {"type": "string"}},
}


def problem_responses(codes: list[C]) -> dict[str, dict[str, Any]]:
    """The OpenAPI error responses of an operation that can answer ``codes``."""
    by_status: dict[int, list[C]] = {}
    for code in dict.fromkeys(codes):  # once each, in order
        by_status.setdefault(CODES[code][0], []).append(code)
    responses = {}
    for status in sorted(by_status):
        listed = by_status[status]
        response: dict[str, Any] = {
            "description": "; ".join(f"`{c.value}`: {CODES[c][1]}" for c in listed),
            "content": {MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/ProblemOut"}}}}
        headers = {}
        if any(CODES[c][2] for c in listed):
            headers["Retry-After"] = HEADERS["Retry-After"]
        if status == 401:
            headers["WWW-Authenticate"] = HEADERS["WWW-Authenticate"]
        if headers:
            response["headers"] = headers
        responses[str(status)] = response
    return responses


#: Components FastAPI adds for its own 422 answers, which this service never sends.
FRAMEWORK_SCHEMAS = ("HTTPValidationError", "ValidationError")


#: A key, or none (an open service takes requests without one).
OPTIONAL_BEARER = [{"HTTPBearer": []}, {}]


def document_problems(schema: dict[str, Any]) -> None:
    """Replace every operation's error responses by those of :data:`OPERATIONS` and make its
    key optional (see the module's docstring); an operation missing from the table is a bug
    of the table."""
    schema["security"] = OPTIONAL_BEARER
    for path, operations in schema.get("paths", {}).items():
        for method, operation in operations.items():
            op_id = operation.get("operationId")
            if op_id not in OPERATIONS:
                raise KeyError(f"{method.upper()} {path} ({op_id}) is not in "
                               "service.openapi_problems.OPERATIONS: list its problem codes")
            responses = operation["responses"]
            for status in [s for s in responses if s[0] in "45"]:
                del responses[status]
            responses.update(problem_responses(OPERATIONS[op_id]))
            if operation.get("security") == [{"HTTPBearer": []}]:
                del operation["security"]  # inherits OPTIONAL_BEARER
            elif "security" in operation:
                raise ValueError(f"{method.upper()} {path}: unexpected security "
                                 f"{operation['security']}")
            else:
                operation["security"] = []  # takes no key
    components = schema.get("components", {}).get("schemas", {})
    for name in FRAMEWORK_SCHEMAS:
        components.pop(name, None)
