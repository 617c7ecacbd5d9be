"""The service's state: store, caches, roadmaps. Routes call into this, it calls core.

It decodes stored fields (cached, through one bounded pool with a memory budget:
:mod:`service.decoding`) and gives each request a :class:`core.Planner` whose
roadmaps come from the :class:`service.roadmaps.RoadmapRegistry`, the one owner of every
roadmap's builds, store records and claims (explicit builds run on a small thread pool).
Through its :class:`service.cluster.Coordinator` a delete anywhere drops what this replica
cached.
"""

from __future__ import annotations

import copy
import logging
import time
from typing import Any

from core import (
    ByteLRUCache,
    Cancellation,
    CrowdField,
    Planner,
    PlannerCache,
    RoadmapParams,
)
from core.field.timed import TimeDependentField
from service.admission import BuildQueue, HeavyPool, TenantSlots
from service.auth import OPEN_TENANT
from service.build_workers import BuildWorkers
from service.cluster import Coordinator, LocalCoordinator
from service.convert import field_from_record
from service.decoding import (
    DecodeCollector,
    DecodePool,
    decodable_bytes,
    decode_budget,
    too_large_stored,
)
from service.metrics import Metrics, PoolCollector
from service.parsing import ParsePool
from service.planning_query import PlanningQuery
from service.problems import not_found
from service.roadmaps import (  # noqa: F401 - the routes' names for builds and statuses
    BUILD_FAILED,
    FINISHED,
    NOT_READY_RETRY_AFTER,
    BuildJob,
    RoadmapRegistry,
    in_process_build,
    roadmap_unusable,
    stored_job,
)
from service.schemas import PlanOptions
from service.settings import Settings
from service.store import FieldStore, StoreFull, TenantStore
from service.store.watch import WatchedStore, WriteHealth

log = logging.getLogger("crowdpath")

#: Tenants whose views of the runtime are kept for reuse (tenants are the configured keys'
#: few; past this many, a view is made per request).
CACHED_VIEWS = 1024


#: Stored roadmaps evicted at a time to make room for an upload, and the most rounds of it
#: (an upload is at most max_body_bytes; a roadmap is typically 0.1-50 MB).
ROADMAPS_PER_EVICTION, EVICTION_ROUNDS = 4, 16


class Runtime:
    """Everything a request needs besides its body.

    The application holds one; each request works through :meth:`view`, a copy bound to
    its tenant that shares the caches, pools and build registry but sees only the tenant's
    fields (its store, cache keys and build keys all carry the tenant).
    """

    def __init__(self, settings: Settings, store: FieldStore,
                 cluster: Coordinator | None = None) -> None:
        self.settings = settings
        self.store_health = WriteHealth(on_change=self._store_full_changed)
        self.raw_store: Any = WatchedStore(store, self.store_health,
                                           lambda: self.roadmaps.store_written())
        self.cluster: Coordinator = cluster or LocalCoordinator()
        self.cluster.on_field_deleted(self._deleted_elsewhere)
        self.tenant = OPEN_TENANT
        self.store: Any = TenantStore(self.raw_store, self.tenant)
        self.cache = PlannerCache(settings.cache_bytes)
        self.fields: ByteLRUCache[CrowdField] = ByteLRUCache(settings.field_cache_bytes)
        self.metrics = Metrics({"fields": self.fields, "roadmaps": self.cache.roadmaps,
                                "arcs": self.cache.arcs, "trees": self.cache.trees,
                                "links": self.cache.links, "directs": self.cache.directs})
        self.builds = BuildQueue(settings.build_threads, settings.max_builds_per_tenant,
                                 settings.max_builds)
        self.pictures = TenantSlots(settings.max_pictures_per_tenant,
                                    settings.max_waiting_pictures_per_tenant, "pictures",
                                    "max_waiting_pictures_per_tenant",
                                    settings.request_timeout)
        self.heavy_pool = HeavyPool(settings.heavy_threads, settings.heavy_queue,
                                    settings.request_timeout)
        self.heavy = self.heavy_pool.lane(self.tenant)
        self.parsing = ParsePool(settings.parse_processes)
        # Every build, in worker processes or (build_processes 0) in this one, goes through
        # one fair queue of builds, bounded per tenant and in time.
        self.build_workers = BuildWorkers(
            settings.build_processes, in_process=in_process_build,
            in_process_slots=settings.build_threads + settings.heavy_threads,
            running_per_tenant=settings.max_running_builds_per_tenant,
            waiting_per_tenant=settings.max_waiting_builds_per_tenant,
            max_seconds=settings.max_build_seconds)
        self.roadmaps = RoadmapRegistry(settings, self.raw_store, self.cluster, self.metrics,
                                        self.builds, self.build_workers)
        self.metrics.registry.register(PoolCollector(self.heavy_pool.load))
        self.decoder: DecodePool[Any] = DecodePool(  # static and time-dependent fields
            self.fields, settings.decode_threads, decode_budget(settings),
            settings.decode_wait_seconds)
        self.metrics.registry.register(DecodeCollector(self.decoder))
        _check_sizes(settings)
        self._views: dict[str, Runtime] = {}  # by tenant; shared by the views themselves

    def view(self, tenant: str) -> "Runtime":
        """This runtime as seen by ``tenant``: made once per tenant (up to
        :data:`CACHED_VIEWS` of them) and reused, since a view only rebinds the tenant's
        store and pool lane, both stateless wrappers (a copy per request was 2.5 % of a warm
        plan's samples in an in-process profile)."""
        bound = self._views.get(tenant)
        if bound is None:
            bound = copy.copy(self)
            bound.tenant = tenant
            bound.store = TenantStore(self.raw_store, tenant)
            bound.heavy = self.heavy_pool.lane(tenant)  # the tenant's fair share of the pool
            if len(self._views) < CACHED_VIEWS:
                self._views[tenant] = bound
        return bound

    def tenants(self) -> list[str]:
        """The configured tenants (the open one when no keys are configured)."""
        grants = self.settings.api_keys
        return sorted({g.tenant for g in grants.values()}) if grants else [OPEN_TENANT]

    def load_demo(self) -> list[str]:
        """Store the paper's four scenarios and the time-dependent demo (two lanes that swap
        direction) as fields of every tenant (idempotent)."""
        from core.paper.scenarios import SCENARIOS, TIME_SCENARIOS
        from service.convert import field_record

        ids = []
        for make in [*SCENARIOS.values(), *TIME_SCENARIOS.values()]:
            scene = make()
            for tenant in self.tenants():
                self.raw_store.put_field(tenant, field_record(scene.field, scene.name))
            ids.append(scene.field.digest)
        return ids

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every built roadmap handed to the store has been written (or failed
        to be); False if ``timeout`` seconds passed first."""
        return self.roadmaps.flush(timeout)

    def close(self) -> None:
        self.builds.close()
        self.roadmaps.close()  # built roadmaps are stored before the store closes
        self.cluster.close()
        self.heavy_pool.close()
        self.parsing.close()
        self.decoder.close()
        self.build_workers.close()
        self.raw_store.close()

    # -- fields ------------------------------------------------------------------------------
    def field(self, field_id: str, patient: bool = False) -> CrowdField:
        """The decoded field, or a 404 problem, or the 413 of a stored field too large to
        decode (blocking: for worker threads; the decode itself runs in the decode pool,
        which answers 503 when it has no memory for it within decode_wait_seconds, unless
        ``patient``: a background build waits its turn however long it takes)."""
        return self.decoder.get((self.tenant, field_id), lambda: self._decoded_bytes(field_id),
                                lambda: self._decode(field_id),
                                None if patient else self.settings.decode_wait_seconds)

    async def field_async(self, field_id: str) -> CrowdField:
        """:meth:`field` for a coroutine: waits for the decode pool without holding a
        thread."""
        return await self.decoder.get_async((self.tenant, field_id),
                                            lambda: self._decoded_bytes(field_id),
                                            lambda: self._decode(field_id))

    def require_field(self, field_id: str) -> None:
        """Raise the 404 of an unknown field (blocking: one indexed read of the store, no
        grid and no metadata column)."""
        if (self.tenant, field_id) not in self.fields and not self.store.has_field(field_id):
            raise not_found("field", field_id)

    def _decoded_bytes(self, field_id: str) -> int:
        """The field's decoded size from its summary (no grid read): a 404 if it is
        unknown, the 413 if it is over what the service decodes."""
        summary = self.store.get_summary(field_id)
        if summary is None:
            raise not_found("field", field_id)
        if summary.decoded_bytes > decodable_bytes(self.settings):
            raise too_large_stored(self.settings, field_id, summary.decoded_bytes)
        return summary.decoded_bytes

    def _decode(self, field_id: str) -> CrowdField | TimeDependentField:
        """Read and decode the field (on a decode thread)."""
        record = self.store.get_field(field_id)
        if record is None:  # deleted since its summary was read
            raise not_found("field", field_id)
        return field_from_record(record)

    def put_field(self, record: Any) -> bool:
        """Store an upload of this view's tenant (True if it was new). When the store has
        no room, stored roadmaps make room first, a few at a time
        (:meth:`FieldStore.evict_roadmaps`: the least recently used of the tenant whose
        roadmaps take the most bytes): they are derived data, built again where needed,
        so a tenant's builds cannot fill the store until every tenant's uploads answer
        507. StoreFull (507) once no roadmap is left to evict."""
        for _ in range(EVICTION_ROUNDS):
            try:
                return self.store.put_field(record)
            except StoreFull:
                evicted = self.raw_store.evict_roadmaps(ROADMAPS_PER_EVICTION)
                if not evicted:
                    raise
                log.warning("the store had no room for an upload: evicted %d stored roadmaps "
                            "of tenant %r to make room", len(evicted), evicted[0][0])
                for tenant, key in evicted:
                    self.roadmaps.evicted(tenant, key)
        return self.store.put_field(record)

    def forget(self, field_id: str) -> None:
        """Drop a deleted field from every cache and from the build registry."""
        self.fields.discard((self.tenant, field_id))
        self.decoder.discard_where(lambda key: key == (self.tenant, field_id))
        self.cache.forget_field(field_id, self.tenant)
        self.roadmaps.forget(self.tenant, field_id)

    def _deleted_elsewhere(self, tenant: str | None, field_id: str | None) -> None:
        """A delete announced by the cluster. (None, None): some may have been missed, so
        drop every decoded field: a request then reads its field from the store again,
        which answers 404 for a deleted one. Roadmaps and trees may stay, as they are keyed
        by content, which a field id names once and for all.)"""
        if tenant is None or field_id is None:
            self.fields.discard_where(lambda key: True)
            self.decoder.discard_where(lambda key: True)
            return
        self.view(tenant).forget(field_id)

    def planning(self, field_id: str, options: PlanOptions) -> PlanningQuery:
        """What a planning route asks for a request with these options on the field: its
        plan, batch, matrix or tree, each in one call (:class:`PlanningQuery`). A bad option
        is refused here, before any work."""
        return PlanningQuery(self, field_id, options)

    def planner(self, field_id: str, cancellation: Cancellation | None = None) -> Planner:
        """A planner over the field (decoding it from the store if it is not cached) whose
        long work stops at its next check once ``cancellation`` is cancelled (the heavy
        pool cancels it when it answers the request 504)."""
        return self._planner(field_id, self.field(field_id), cancellation)

    def cached_planner(self, field_id: str) -> Planner | None:
        """A planner over the field if it is decoded in the cache, else None (never reads
        the store or decodes: safe on the event loop)."""
        field_ = self.fields.get((self.tenant, field_id))
        return None if field_ is None else self._planner(field_id, field_)

    def _planner(self, field_id: str, field_: CrowdField,
                 cancellation: Cancellation | None = None) -> Planner:
        return Planner(field_, self.cache, self.settings.integration_threads,
                       source=self.roadmaps.source(self.tenant, field_id, cancellation),
                       namespace=self.tenant,
                       cancellation=cancellation, depart_bucket=self.settings.depart_bucket)

    # -- roadmaps (the registry's, seen by this view's tenant) -----------------------------
    def request_build(self, field_id: str, params: RoadmapParams) -> BuildJob:
        """Start building a roadmap in the background unless it exists or is being built
        (:meth:`service.roadmaps.RoadmapRegistry.request_build`; blocking). Nothing is
        decoded here: a roadmap's key needs only the field's digest, which is its id, and
        the build's thread decodes the field through the decode pool."""
        if (self.tenant, field_id) not in self.fields:
            self._decoded_bytes(field_id)  # the 404, or the 413 of a field too large
        return self.roadmaps.request_build(
            self.tenant, field_id, field_id, params,  # a stored field's id is its digest
            lambda cancellation=None: self._planner(
                field_id, self.field(field_id, patient=True), cancellation))

    def cancel_build(self, field_id: str, key: str) -> None:
        """Cancel an explicit build in progress
        (:meth:`service.roadmaps.RoadmapRegistry.cancel_build`)."""
        self.require_field(field_id)  # the 404 of an unknown field first, decoding nothing
        self.roadmaps.cancel_build(self.tenant, field_id, key)

    def ready_params(self, field_id: str, key: str) -> RoadmapParams | None:
        """The parameters of a roadmap this replica knows to be ready, or None (never reads
        the store: safe on the event loop)."""
        return self.roadmaps.ready_params(self.tenant, field_id, key)

    def roadmap_params_of(self, field_id: str, key: str) -> RoadmapParams:
        """The parameters of the field's roadmap with id ``key`` (a ``roadmap_id``): a 404
        if the field or its roadmap is unknown, a 409 if it is not ready (blocking)."""
        return self.roadmaps.params_of(self.tenant, field_id, key,
                                       lambda: self.require_field(field_id))

    def status(self, field_id: str, key: str) -> BuildJob | None:
        """The build status of a roadmap, the same on every replica, or None."""
        return self.roadmaps.status(self.tenant, field_id, key)

    def statuses(self, field_id: str) -> list[BuildJob]:
        """Every roadmap of a field: stored ones and those being built anywhere."""
        return self.roadmaps.statuses(self.tenant, field_id)

    # -- the store's health ------------------------------------------------------------------
    def _store_full_changed(self, full: bool) -> None:
        self.metrics.store_full.set(1 if full else 0)

    def store_write_problem(self) -> str | None:
        """Why the store cannot write just now, or None (blocking). While the last write
        found no room, a small probe write tells whether there is room again (and, if there
        is, the roadmaps kept in memory are written)."""
        if not self.store_health.full:
            return None
        try:
            self.raw_store.probe_write()
        except Exception as exc:
            if not isinstance(exc, StoreFull):
                log.warning("the store's probe write failed", exc_info=True)
            since = self.store_health.full_since or time.time()
            return (f"the store has had no room to write (disk or database full) for "
                    f"{time.time() - since:.0f} s: uploads answer 507; free space on the "
                    "store's disk")
        return None


def _check_sizes(settings: Settings) -> None:
    """Warn at start when a configured ``max_grid_cells`` allows uploads the field cache
    cannot hold: those are refused (413) by their decoded size, so the effective grid limit
    is lower. (At the defaults the cache binds, as documented: no warning for that.)"""
    cells = decodable_bytes(settings) // 160  # a static field's bytes a node, decoded
    if "max_grid_cells" in settings.model_fields_set and settings.max_grid_cells > cells:
        log.warning("crowdpath: CROWDPATH_MAX_GRID_CELLS is %d but fields over about %d nodes "
                    "(%d bytes decoded, CROWDPATH_FIELD_CACHE_BYTES = %d) are refused at "
                    "upload; raise CROWDPATH_FIELD_CACHE_BYTES (and any "
                    "CROWDPATH_DECODE_BUDGET_BYTES to 2.3 times it) to about %d bytes to take "
                    "the largest grids", settings.max_grid_cells, cells,
                    decodable_bytes(settings), settings.field_cache_bytes,
                    160 * settings.max_grid_cells)
