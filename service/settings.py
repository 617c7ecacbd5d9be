"""Service configuration from the environment (prefix ``CROWDPATH_``) or explicit values."""

from __future__ import annotations

from pathlib import Path

from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.schemas import MAX_PAIRS, MAX_QUERY_POINTS, MAX_ROUTE_GRAPH_FEATURES, MAX_TRACKS


class KeyGrant(BaseModel):
    """What an API key may do: act for ``tenant`` with ``role``."""

    tenant: str = Field(min_length=1, max_length=100)
    role: Literal["read", "read-write", "metrics"] = "read-write"


class Settings(BaseSettings):
    """Every knob of the service; build one explicitly (``Settings(...)``) in tests."""

    model_config = SettingsConfigDict(env_prefix="CROWDPATH_", frozen=True, extra="ignore")

    data_dir: Path = Field(Path("data"), description="Directory of the SQLite store.")
    database_url: str | None = Field(
        None, description="PostgreSQL connection URL (postgresql://user@host:5432/db): "
        "replicas that share it serve every field and build each roadmap once. Unset: "
        "the embedded SQLite store in data_dir.")
    database_pool_size: int = Field(8, ge=1, le=200, description="PostgreSQL connections "
                                    "per process.")
    database_wait_seconds: float = Field(5.0, gt=0, le=120, description="Longest wait for "
                                         "a database connection before answering 503.")
    cache_bytes: int = Field(1 << 30, ge=0,
                             description="Memory for roadmaps, arc costs, trees, cost tables.")
    field_cache_bytes: int = Field(
        256 << 20, ge=0, description="Memory for decoded fields (about 160 bytes a grid "
        "node, plus obstacles). It also bounds a field's size: an upload that would decode "
        "to more is refused (413), so at 256 MiB a static field has at most about 1.6 M "
        "nodes whatever max_grid_cells allows.")
    decode_threads: int = Field(2, ge=1, le=64, description="Stored fields decoded at once "
                                "(on threads of their own; more wait their turn).")
    decode_budget_bytes: int | None = Field(
        None, ge=0, description="Memory the decodes running together may take at their peak "
        "(2.3 times the decoded size each); more wait. Unset: 2.3 x field_cache_bytes, one "
        "decode of the largest field the cache holds. A field whose decode alone would pass "
        "it is refused at upload (413).")
    decode_wait_seconds: float = Field(
        10.0, gt=0, le=3600, description="Longest wait of a request for its field's decode "
        "to get memory; then 503 with Retry-After.")
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes (each has "
                         "its own caches).")
    build_threads: int = Field(2, ge=1, le=64, description="Threads for background roadmap "
                               "builds.")
    integration_threads: int = Field(2, ge=1, le=64, description="Threads per cost integration.")
    build_processes: int = Field(
        1, ge=0, le=16, description="Worker processes that build roadmaps (sampling, "
        "neighbours, collision checks), so that a build neither stalls requests nor, if it "
        "is killed for memory, the server; builds beyond it wait. 0 builds in the serving "
        "process.")
    parse_processes: int = Field(
        1, ge=0, le=16, description="Worker processes that parse and validate request bodies "
        "over 1 MiB, so that a large JSON body does not stall the event loop (parsing holds "
        "the GIL: about 36 ms a MiB). 0 parses them on the heavy threads.")
    max_build_seconds: float = Field(
        600.0, gt=0, le=86_400, description="Longest a roadmap build (explicit or a cold "
        "plan's) may run in a build worker; a build running longer is stopped and fails with "
        "the problem build_too_slow (fewer samples or a simpler obstacle set build faster). "
        "In-process builds (build_processes 0) are stopped at their next stage.")
    max_running_builds_per_tenant: int | None = Field(
        None, ge=1, le=64, description="Builds one tenant may have running in build "
        "workers at once; unset: any free worker (the next free worker always goes to the "
        "tenant with the fewest builds running, so another tenant's first build waits for "
        "at most the builds already running).")
    max_waiting_builds_per_tenant: int = Field(
        8, ge=1, le=10_000, description="Builds (explicit or cold plans') one tenant may "
        "have waiting for a build worker; beyond: 429 with Retry-After. Identical requests "
        "share one build and count once.")
    log_level: str = Field("info", description="Log level of uvicorn and of the service's records.")
    opentelemetry: bool = Field(
        False, description="FastAPI's native OpenTelemetry traces, metrics and logs, sent "
        "through the providers the deployment configures globally (the opentelemetry SDK). "
        "Off, a request does not look the providers up (the service's own metrics are "
        "Prometheus, GET /metrics).")
    max_body_bytes: int = Field(64 << 20, ge=1024, description="Largest request body.")
    max_grid_cells: int = Field(4_000_000, ge=4, description="Largest grid (nx * ny).")
    max_map_pixels: int = Field(
        25_000_000, ge=1, description="Largest occupancy map image (width x height "
        "pixels, read from its header before any pixel is decoded); over it: 413. An upload's "
        "body may take 4 bytes a pixel and a MiB more (within max_body_bytes).")
    max_obstacle_vertices: int = Field(200_000, ge=3, description="Most obstacle vertices.")
    max_samples: int = Field(200_000, ge=2, description="Largest roadmap (samples).")
    max_roadmap_edges: int = Field(
        6_000_000, ge=1, description="Largest roadmap build in expected edges (PRM*: about "
        "3 radius_factor^2 n ln n for radius connection, n k_n for k-nearest); a build needs "
        "about 130 bytes per edge at its peak, and 6 M edges is about what the roadmap share "
        "(45 %) of the default 1 GiB cache holds. Over it: 413 before any work.")
    max_roadmaps_per_field: int = Field(
        8, ge=1, le=10_000, description="Roadmaps stored per field: storing one more deletes "
        "the field's least recently used one (roadmaps are derived data; fields are never "
        "evicted).")
    max_finished_builds: int = Field(
        256, ge=0, le=1_000_000, description="Finished builds (ready or failed) whose status "
        "is kept in memory; older ones are forgotten (a stored roadmap's status is then read "
        "from the store). Builds in progress are always kept.")
    default_samples: int = Field(5000, ge=2, description="Roadmap samples when not given.")
    depart_bucket: float = Field(
        1.0, ge=0.0, le=86400.0, description="Width (s) of the departure buckets trees of "
        "time-dependent fields are cached by: a departure is searched at the start of its "
        "bucket (totals are evaluated at the exact depart_at); 0 searches every departure.")
    default_max_detour: float | None = Field(
        None, ge=1.0, le=1e6, description="max_detour of every plan and batch that does not "
        "give one (a request's explicit null opts out): plans then stay within this many times "
        "the naive path's length. Unset: the paper's objective alone.")
    max_batch: int = Field(1000, ge=1, le=MAX_PAIRS, description="Most pairs in one batch "
                           f"of plans (at most {MAX_PAIRS}, the API's bound).")
    max_matrix_cells: int = Field(40_000, ge=1, description="Most starts x goals in a matrix.")
    max_points: int = Field(100_000, ge=1, le=MAX_QUERY_POINTS, description="Most points in "
                            f"one point query (at most {MAX_QUERY_POINTS}, the API's bound).")
    max_tracks: int = Field(100_000, ge=1, le=MAX_TRACKS, description="Most tracks in one "
                            f"estimate (at most {MAX_TRACKS}, the API's bound).")
    max_kernel_work: int = Field(
        100_000_000, ge=1, description="Most grid cells x kernel radius (cells; 4 bandwidths "
        "over the cell size) in one estimate: the cost of one smoothing (about 0.1-0.2 s). "
        "Over it: 413 naming bandwidth, cell_size and bounds as what to change.")
    max_route_graph_bytes: int = Field(
        8 << 20, ge=1024, description="Largest route graph body (POST .../route_graph, a Nav2 "
        "route-server GeoJSON file); Nav2's own graphs are tens of KiB.")
    max_route_graph_features: int = Field(
        100_000, ge=1, le=MAX_ROUTE_GRAPH_FEATURES, description="Most features (nodes, edges "
        f"and others) in one route graph (at most {MAX_ROUTE_GRAPH_FEATURES}, the API's bound).")
    max_page: int = Field(200, ge=1, description="Largest page of a listing.")
    max_json_grid_cells: int = Field(
        1_000_000, ge=4, description="Largest field (nx * ny) whose grids GET "
        "/v1/fields/{id}?include=grids answers as JSON (about 28 bytes a cell: 1 M cells "
        "is about 28 MB of JSON); larger ones answer 413 pointing to grids.npz, which serves "
        "any field.")
    demo: bool = Field(False, description="Preload the paper's scenarios as fields at start.")
    api_keys: dict[str, KeyGrant] = Field(
        default_factory=dict, description="SHA-256 hex digests of API keys -> tenant and "
        "role (JSON in CROWDPATH_API_KEYS; `crowdpath hash-key KEY` prints a digest).")
    require_auth: bool = Field(False, description="Refuse to start without API keys.")
    max_builds_per_tenant: int = Field(
        8, ge=1, le=10_000, description="Background roadmap builds (POST .../roadmaps) one "
        "tenant may have queued or running in this process; beyond: 429 with Retry-After. "
        "Identical requests share one build and count once.")
    max_builds: int = Field(
        64, ge=1, le=100_000, description="Background roadmap builds all tenants together may "
        "have queued or running in this process; beyond: 503 with Retry-After. Builds run "
        "fairly: build_threads take the tenants' queues in turn.")
    max_picture_side: int = Field(
        2400, ge=200, le=2400, description="Longest side of a picture (px): a request whose "
        "width is over it is a 422; a field too tall for its width is drawn narrower, so that "
        "no side is over it.")
    max_picture_pixels: int = Field(
        4_000_000, ge=40_000, le=5_760_000, description="Most pixels in a picture (width x "
        "height); a picture that would have more is drawn smaller with the same aspect. "
        "Measured peaks: 113 MB at 4 M px, 261 MB at 4 M px over a 4 M-cell grid (a "
        "grid is thinned to one or two nodes per pixel); heavy_threads pictures at most are "
        "drawn at once.")
    max_nav_poses: int = Field(
        50_000, ge=2, le=10_000_000, description="Most poses in a nav_path answer (path "
        "length / path_density + 1); more: 413 naming /path_density. About 270 bytes of "
        "JSON a pose, built at 10-25 us a pose: 50 000 poses (2.5 km at 5 cm) is about "
        "14 MB and a second of a heavy thread.")
    max_mask_pixels: int = Field(
        4_000_000, ge=1, le=100_000_000, description="Most cells in a speed mask (width x "
        "height at its resolution); more: 413 naming resolution. A cell costs about 200 "
        "bytes while it is sampled (in bands of 262 144) and one byte in the answer.")
    max_pictures_per_tenant: int = Field(
        1, ge=1, le=64, description="Pictures one tenant has drawn at once; its others wait "
        "their turn without holding a thread, so one tenant's pictures cannot take every "
        "heavy thread (keep it below heavy_threads).")
    max_waiting_pictures_per_tenant: int = Field(
        8, ge=0, le=1000, description="Pictures of one tenant that may wait for their turn; "
        "beyond: 429 with Retry-After.")
    heavy_threads: int = Field(2, ge=1, le=64, description="Threads for CPU-heavy requests.")
    heavy_queue: int = Field(16, ge=0, le=10_000, description="CPU-heavy requests that may "
                             "wait for a thread; beyond that: 503 with Retry-After.")
    request_timeout: float = Field(30.0, gt=0, le=3600, description="Seconds a CPU-heavy "
                                   "request may take before it is answered 504.")

    trusted_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["*"], description="Host header values the service answers "
        "(comma-separated or a JSON list in CROWDPATH_TRUSTED_HOSTS; `*.example.com` matches "
        "subdomains, `*` any host). Other hosts get 400. /healthz and /readyz answer any host, "
        "for load balancers that probe by address.")
    max_header_bytes: int = Field(
        32 << 10, ge=1024, le=16 << 20, description="Largest request line plus headers "
        "(bytes); above it the connection is answered 431 and closed (enforced by "
        "`crowdpath serve`'s HTTP protocol).")
    header_timeout: float = Field(
        5.0, gt=0, le=600, description="Seconds a connection may take to send a request's "
        "line and headers, counted from when it opens or its previous answer ends (plus "
        "uvicorn's 5 s keep-alive); then it is answered 408 and closed (slowloris).")
    body_idle_timeout: float = Field(
        10.0, gt=0, le=600, description="Longest pause (s) within a request body, and the "
        "grace before min_body_rate applies; a body that pauses longer or falls behind is "
        "answered 408 and its connection closed.")
    min_body_rate: int = Field(
        128 << 10, ge=1, description="Slowest pace (bytes a second) a request body may "
        "average after the first body_idle_timeout seconds: a 64 MiB upload must arrive "
        "within about 8 minutes by default; slower is answered 408.")
    max_connections: int | None = Field(
        1000, ge=1, description="Open connections plus running requests per worker beyond "
        "which new requests are answered 503 (uvicorn's limit_concurrency); unset: no limit.")

    @field_validator("trusted_hosts", mode="before")
    @classmethod
    def _host_list(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                import json
                return json.loads(text)
            return [host.strip() for host in text.split(",") if host.strip()]
        return value

    @field_validator("trusted_hosts")
    @classmethod
    def _hosts(cls, value: list[str]) -> list[str]:
        if not value:
            raise ValueError("trusted_hosts must name at least one host (or '*' for any)")
        return [host.lower() for host in value]

    @field_validator("api_keys")
    @classmethod
    def _digests(cls, value: dict[str, KeyGrant]) -> dict[str, KeyGrant]:
        for digest in value:
            if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
                raise ValueError("api_keys must map SHA-256 hex digests (64 lower-case hex "
                                 "characters) of keys, not the keys themselves")
        return value

    @model_validator(mode="after")
    def _auth_required(self) -> "Settings":
        if self.require_auth and not self.api_keys:
            raise ValueError("CROWDPATH_REQUIRE_AUTH is true but no CROWDPATH_API_KEYS are "
                             "configured")
        return self
