"""The service's state: store, caches, roadmap builds. Routes call into this, it calls core.

It decodes stored fields (cached), gives each request a :class:`core.Planner` whose roadmap
source loads persisted roadmaps before building (and persists what it builds), and runs
explicit roadmap builds on a small thread pool, tracking their status and progress. Through
its :class:`service.cluster.Coordinator` a build runs on one replica at a time (the others
wait for it and load the result) and a delete anywhere drops what this replica cached.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

from core import (
    ByteLRUCache,
    Cancellation,
    CancelledError,
    CostModel,
    CrowdField,
    Planner,
    PlannerCache,
    PlanningError,
    Progress,
    Roadmap,
    RoadmapParams,
    build_roadmap,
    check_edge_budget,
    restore_roadmap,
    roadmap_key,
)
from service.convert import field_from_record, params_json
from service.metrics import Metrics, PoolCollector
from service.problems import core_problem, not_found, problem_body
from service.settings import Settings
from service import memory
from service.admission import BuildQueue, HeavyPool, TenantSlots
from service.build_workers import BuildProcessDied, BuildWorkers
from service.auth import OPEN_TENANT
from service.cluster import POLL_SECONDS, Claim, ClusterBuild, Coordinator, LocalCoordinator
from service.problems import ServiceError
from service.store import FieldStore, RoadmapRecord, StoreFull, TenantStore, now
from service.store.watch import WatchedStore, WriteHealth

log = logging.getLogger("crowdpath")

#: Seconds a request naming a roadmap still being built is asked to wait before retrying.
NOT_READY_RETRY_AFTER = 2

#: Build statuses that no longer change.
FINISHED = ("ready", "failed")

#: Built roadmaps kept in memory, at most, until the store can take them (a roadmap is
#: derivable: one dropped beyond this is built again where it is needed).
UNSAVED_ROADMAPS = 16

#: Tenants whose views of the runtime are kept for reuse (tenants are the configured keys'
#: few; past this many, a view is made per request).
CACHED_VIEWS = 1024

#: Seconds after which a client may retry a build whose worker process died.
RETRY_DIED_BUILD_SECONDS = 5

#: The error of a build that failed for a reason that is not the request's (logged).
BUILD_FAILED = {"type": "about:blank", "title": "Build failed", "status": 500,
                "detail": "the roadmap build failed; the error was logged",
                "code": "internal_error"}


@dataclass(eq=False)
class BuildJob:
    """Status of one roadmap build (mutable; read by status requests)."""

    key: str
    field_id: str
    params: RoadmapParams
    status: str = "queued"
    progress: float = 0.0
    stage: str | None = "queued"
    vertices: int | None = None
    edges: int | None = None
    seconds: float | None = None
    error: dict[str, Any] | None = None
    started: float = field(default_factory=time.time)
    explicit: bool = False  # an explicit build is ready only once its arc costs are too
    claim: Claim | None = None  # this replica's claim while it builds
    began: float | None = None  # time.perf_counter() when this replica began building
    stored: bool = False  # whether this replica's write of the roadmap got through

    @classmethod
    def of_cluster(cls, build: ClusterBuild) -> "BuildJob":
        """The status of a build another replica runs (or that failed there)."""
        stage = "failed" if build.status == "failed" else OLDER_STAGES.get(build.stage,
                                                                           build.stage)
        return cls(build.key, build.field_id, RoadmapParams(**build.params), build.status,
                   build.progress, stage, error=build.error, started=build.started)

    def ready(self, rm: Roadmap, seconds: float) -> None:
        """Ready: stage done, progress 1, and ``seconds`` the whole build took."""
        self.vertices, self.edges, self.seconds = rm.vertex_count, rm.edge_count, seconds
        self.status, self.progress, self.stage = "ready", 1.0, "done"

    def elapsed(self) -> float:
        """Seconds since this replica began building."""
        return time.perf_counter() - (self.began if self.began is not None else
                                      time.perf_counter())


#: Stages core's build reports (:func:`core.build_roadmap`) -> stages of a build status.
#: Core's "done" means the graph is laid out: the service then stores it (explicit builds
#: next integrate arc costs); a plan's build is ready at once and stored after its answer.
CORE_STAGES = {"sampling": "sampling", "neighbours": "neighbours",
               "collision checks": "collision_checks", "graph": "graph", "done": "storing"}

#: Stage names an older replica may have recorded in the cluster's table, as they are now.
OLDER_STAGES = {"collision checks": "collision_checks", "arc costs": "arc_costs", None: "queued"}

#: Progress of a build status at each stage (core's fraction is scaled into the build's).
STORING_PROGRESS, ARC_COSTS_PROGRESS = 0.7, 0.8


def spec_problem(exc: PlanningError) -> dict[str, Any]:
    """The problem body of a core error about a roadmap, with pointers relative to the
    roadmap spec (the body of an explicit build) rather than to a plan request."""
    body = core_problem(exc)[1]
    if body.get("pointer", "").startswith("/roadmap/"):
        body["pointer"] = body["pointer"][len("/roadmap"):]
    return body


def died_problem(exc: BuildProcessDied) -> dict[str, Any]:
    """The problem body of a build whose worker process died: the server lives on, and the
    build may be asked for again (it gets a new worker)."""
    detail = (f"{exc}; the server is unharmed. If it was killed for memory, ask for fewer "
              "samples or ask the operator for more memory; otherwise retry after the time "
              "in Retry-After")
    return problem_body(503, "build_died", "Roadmap build died", detail,
                        exit_code=exc.exit_code)


@dataclass(eq=False)
class UnsavedRoadmap:
    """A built roadmap the store could not take yet, kept to store it later."""

    tenant: str
    job: BuildJob
    field_id: str
    params: RoadmapParams
    rm: Roadmap


class UnsavedRoadmaps:
    """Built roadmaps whose write failed, oldest first, at most :data:`UNSAVED_ROADMAPS`;
    shared by every view of a runtime, with whether a retry is already on its way."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: dict[tuple[str, str], UnsavedRoadmap] = {}
        self.retry_queued = False

    def keep(self, item: UnsavedRoadmap) -> None:
        with self.lock:
            self.items.pop((item.tenant, item.job.key), None)
            self.items[(item.tenant, item.job.key)] = item
            while len(self.items) > UNSAVED_ROADMAPS:
                del self.items[next(iter(self.items))]

    def __len__(self) -> int:
        return len(self.items)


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
        self.raw_store: Any = WatchedStore(store, self.store_health, self._store_written)
        self._unsaved = UnsavedRoadmaps()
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
        # One build request is checked and started at a time, so that identical requests
        # racing each other answer one job and the queue's bounds are exact.
        self._build_requests = threading.Lock()
        self.pictures = TenantSlots(settings.max_pictures_per_tenant,
                                    settings.max_waiting_pictures_per_tenant, "pictures",
                                    "max_waiting_pictures_per_tenant",
                                    settings.request_timeout)
        # Built roadmaps are stored here, after the plan that built one has its answer: a
        # roadmap is derivable, so nothing acknowledged waits on its write.
        self._writer = ThreadPoolExecutor(1, thread_name_prefix="store-roadmap")
        self._writes: set[Future] = set()
        self._jobs: dict[tuple[str, str], BuildJob] = {}
        self._lock = threading.Lock()
        self.heavy_pool = HeavyPool(settings.heavy_threads, settings.heavy_queue,
                                    settings.request_timeout)
        self.heavy = self.heavy_pool.lane(self.tenant)
        self.build_workers = (BuildWorkers(settings.build_processes)
                              if settings.build_processes else None)
        self.metrics.registry.register(PoolCollector(self.heavy_pool.load))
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
        from core.scenarios import SCENARIOS, TIME_SCENARIOS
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
        with self._lock:
            pending = list(self._writes)
        return not wait(pending, timeout).not_done

    def close(self) -> None:
        self.builds.close()
        self._writer.shutdown(wait=True)  # built roadmaps are stored before the store closes
        self.cluster.close()
        self.heavy_pool.close()
        if self.build_workers is not None:
            self.build_workers.close()
        self.raw_store.close()

    # -- fields ------------------------------------------------------------------------------
    def field(self, field_id: str) -> CrowdField:
        """The decoded field, or a 404 problem."""
        def load() -> CrowdField:
            record = self.store.get_field(field_id)
            if record is None:
                raise not_found("field", field_id)
            return field_from_record(record)
        return self.fields.get_or_compute((self.tenant, field_id), load)


    def forget(self, field_id: str) -> None:
        """Drop a deleted field from every cache and from the build registry."""
        self.fields.discard((self.tenant, field_id))
        self.cache.forget_field(field_id, self.tenant)
        with self._lock:
            for key in [k for k, j in self._jobs.items()
                        if k[0] == self.tenant and j.field_id == field_id]:
                del self._jobs[key]

    def _deleted_elsewhere(self, tenant: str | None, field_id: str | None) -> None:
        """A delete announced by the cluster. (None, None): some may have been missed, so
        drop every decoded field: a request then reads its field from the store again,
        which answers 404 for a deleted one. Roadmaps and trees may stay, as they are keyed
        by content, which a field id names once and for all.)"""
        if tenant is None or field_id is None:
            self.fields.discard_where(lambda key: True)
            return
        self.view(tenant).forget(field_id)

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
                       source=self._source(field_id), namespace=self.tenant,
                       cancellation=cancellation, depart_bucket=self.settings.depart_bucket)

    # -- roadmaps ----------------------------------------------------------------------------
    def _source(self, field_id: str):
        def source(field_: CrowdField, params: RoadmapParams,
                   progress: Progress | None) -> Roadmap:
            key = roadmap_key(field_.digest, params)
            restored = self._restore(field_id, field_, params, key)
            if restored is not None:
                return restored
            # Refuse an over-budget build before any sampling, and without a job: nothing
            # was started, so there is nothing to report on.
            check_edge_budget(params, self.settings.max_roadmap_edges)
            with self._lock:
                job = self._jobs.get((self.tenant, key))
            # An explicit build claimed the roadmap before answering 202.
            claim = job.claim if job is not None and job.claim is not None else \
                self._claim_or_wait(field_id, field_, key, params)
            if isinstance(claim, Roadmap):  # another replica built it meanwhile
                return claim
            return self._build_claimed(field_id, field_, params, key, claim, progress)
        return source

    def _restore(self, field_id: str, field_: CrowdField, params: RoadmapParams,
                 key: str) -> Roadmap | None:
        """The stored roadmap, restored (not a build), or None."""
        stored = self.store.get_roadmap(key)
        if stored is None:
            return None
        rm = restore_roadmap(field_, params, stored.vertices, stored.edges)
        try:
            self.store.touch_roadmap(key)  # used: the field's other roadmaps go first
        except StoreFull:  # only eviction order is lost; the store's health logs it
            pass
        restored = self._job(field_id, key, params)
        if not restored.explicit:
            restored.ready(rm, stored.build_seconds)
        return rm

    def _claim_or_wait(self, field_id: str, field_: CrowdField, key: str,
                       params: RoadmapParams) -> Claim | Roadmap:
        """This replica's claim on the build, or the roadmap another replica built while
        this one waited. A claim whose builder died expires and is taken over here; a wait
        longer than the request timeout answers 503 (the build goes on elsewhere)."""
        deadline = time.monotonic() + self.settings.request_timeout
        while True:
            claim = self._claim(field_id, key, params)
            if claim is not None:
                # Another replica may have stored it and released its claim between the
                # first look at the store and this claim: look again before building.
                restored = self._restore(field_id, field_, params, key)
                if restored is None:
                    return claim
                claim.finish()
                return restored
            self.cluster.wait(self.tenant, key, POLL_SECONDS)
            restored = self._restore(field_id, field_, params, key)
            if restored is not None:
                return restored
            if time.monotonic() > deadline:
                raise ServiceError(503, "building_elsewhere", "Roadmap being built",
                                   "another replica is building this roadmap and has not "
                                   "finished yet; retry after the time in Retry-After, or "
                                   "poll its status", headers={"Retry-After": "5"})

    def _claim(self, field_id: str, key: str, params: RoadmapParams) -> Claim | None:
        """The cluster's claim on a build, or None if another replica holds it. A claim the
        store has no room to record is taken locally instead: at worst two replicas build
        the same roadmap, where failing would fail the plan or build that needs it."""
        try:
            return self.cluster.claim(self.tenant, key, field_id, params_json(params))
        except StoreFull as exc:
            log.warning("could not record the build claim of roadmap %s (%s): building it "
                        "without one", key, exc)
            return LocalCoordinator().claim(self.tenant, key, field_id, params_json(params))

    def _build_claimed(self, field_id: str, field_: CrowdField, params: RoadmapParams,
                       key: str, claim: Claim, progress: Progress | None) -> Roadmap:
        """Build a roadmap under this replica's claim and store it: a plan's roadmap after the
        plan has its answer (the claim released once it is stored), an explicit build's
        before its arc costs (the claim released once they are ready too)."""
        job = self._job(field_id, key, params)
        job.status, job.claim, job.began = "building", claim, time.perf_counter()

        def report(stage: str, done: float) -> None:
            stage_ = CORE_STAGES.get(stage, "graph")
            if stage_ == "storing" and not job.explicit:
                stage_ = "graph"  # a plan's build is ready next, stored after its answer
            job.stage, job.progress = stage_, STORING_PROGRESS * done
            claim.report(stage_, job.progress)
            if progress is not None:
                progress(stage, done)

        build = build_roadmap if self.build_workers is None else self.build_workers.build
        try:
            rm = build(field_, params, report)
        except CancelledError:
            self._abandon_build(job)
            raise
        except BuildProcessDied as exc:
            log.error("roadmap %s of field %s: %s", key, field_id, exc)
            job.status, job.stage = "failed", "failed"
            job.error = died_problem(exc)
            self._release(job)
            raise ServiceError(503, "build_died", "Roadmap build died", job.error["detail"],
                               headers={"Retry-After": str(RETRY_DIED_BUILD_SECONDS)}) from exc
        except PlanningError as exc:
            job.status, job.stage = "failed", "failed"
            job.error = spec_problem(exc)
            self._release(job)
            raise
        except BaseException:
            job.status, job.stage = "failed", "failed"
            job.error = BUILD_FAILED
            self._release(job)
            raise
        self.metrics.builds.observe(rm.build_seconds)
        self.metrics.vertices.observe(rm.vertex_count)
        self.metrics.edges.observe(rm.edge_count)
        if job.explicit:
            # Nobody waits for an explicit build's answer: store the roadmap first, so that
            # from the "arc costs" stage on it survives a crash of this replica.
            self._store_built(job, field_id, params, key, rm)
            job.stage, job.progress = "arc_costs", ARC_COSTS_PROGRESS
            claim.report(job.stage, job.progress)
            return rm
        job.ready(rm, job.elapsed())  # the store write's seconds are added once it is done
        write = self._writer.submit(self._store_built, job, field_id, params, key, rm)
        with self._lock:
            self._writes.add(write)
        write.add_done_callback(self._written)
        return rm

    def _store_built(self, job: BuildJob, field_id: str, params: RoadmapParams, key: str,
                     rm: Roadmap) -> None:
        """Store a roadmap this replica built, then (unless an explicit build still has arc
        costs to integrate) give up the claim, so that waiting replicas restore it. A write
        that fails never fails the plan or build that made it: it is logged and counted, and
        the roadmap, serving from memory meanwhile, is written once the store takes a write
        again."""
        if self.build_workers is None:  # a worker's temporaries were the worker's
            memory.trim()  # a build's temporaries are many times the roadmap's size
        stored = False
        try:
            stored = self._put_roadmap(job, field_id, params, key, rm)
            if stored and not job.explicit:  # a plan's build ends with its store write
                job.seconds = job.elapsed()
        finally:
            if not job.explicit:
                self._release(job)  # first: waiting replicas need only the roadmap
        if stored and not job.explicit:
            self._record_seconds(key, job.seconds)

    @staticmethod
    def _seconds_so_far(job: BuildJob, rm: Roadmap) -> float:
        """The build's seconds as far as they are known when its roadmap is written: all of
        them once it is ready (a write retried later), else those until now."""
        if job.status == "ready" and job.seconds is not None:
            return job.seconds
        return job.elapsed() if job.began is not None else rm.build_seconds

    def _record_seconds(self, key: str, seconds: float) -> None:
        """Store the whole build's seconds with its roadmap (written before they were
        known); a failure only leaves the roadmap's seconds short, so it is logged."""
        try:
            self.store.set_build_seconds(key, seconds)
        except Exception:
            log.warning("could not record the build seconds of roadmap %s", key,
                        exc_info=True)

    def _put_roadmap(self, job: BuildJob, field_id: str, params: RoadmapParams, key: str,
                     rm: Roadmap) -> bool:
        """Write a built roadmap to the store; True if it was written. One that cannot be
        written is kept (a bounded few) to be written once the store takes a write again."""
        evicted: list[str] = []
        try:
            evicted = self.store.put_roadmap(RoadmapRecord(
                key, field_id, params_json(params), now(), rm.vertex_count, rm.edge_count,
                self._seconds_so_far(job, rm), rm.vertices, rm.edges),
                keep=self.settings.max_roadmaps_per_field)
        except Exception as exc:
            self.metrics.store_failures.inc()
            self._unsaved.keep(UnsavedRoadmap(self.tenant, job, field_id, params, rm))
            self.metrics.unsaved_roadmaps.set(len(self._unsaved))
            if isinstance(exc, StoreFull):  # no traceback: the error says it all
                log.error("could not store roadmap %s of field %s: %s; it serves from memory "
                          "here and is stored once the store has room", key, field_id, exc)
            else:
                log.exception("could not store roadmap %s of field %s: it serves from "
                              "memory here and is stored at the next successful write",
                              key, field_id)
            self._settle_jobs([])
            return False
        job.stored = True
        self._settle_jobs(evicted)
        return True

    def _store_written(self) -> None:
        """After any successful write: store the roadmaps kept in memory, if any (once at a
        time, on the roadmap writer, so that the write that got through is not delayed)."""
        unsaved = self._unsaved
        with unsaved.lock:
            if not unsaved.items or unsaved.retry_queued:
                return
            unsaved.retry_queued = True
        try:
            write = self._writer.submit(self._store_unsaved)
        except RuntimeError:  # shutting down: they are derivable
            unsaved.retry_queued = False
            return
        with self._lock:
            self._writes.add(write)
        write.add_done_callback(self._written)

    def _store_unsaved(self) -> None:
        """Write the kept roadmaps, oldest first; stop at the first failure (the store has
        no room again, and the next successful write will try again)."""
        unsaved = self._unsaved
        with unsaved.lock:
            items = list(unsaved.items.values())
            unsaved.items.clear()  # a failure below keeps its item again
            unsaved.retry_queued = False
        for done, item in enumerate(items):
            view = self.view(item.tenant)
            if not view._put_roadmap(item.job, item.field_id, item.params, item.job.key,
                                     item.rm):
                for later in items[done + 1:]:
                    unsaved.keep(later)
                break
            log.info("stored roadmap %s of field %s, kept in memory until the store had "
                     "room", item.job.key, item.field_id)
        self.metrics.unsaved_roadmaps.set(len(unsaved))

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

    def _abandon_build(self, job: BuildJob) -> None:
        """A plan's build stopped because its request was answered 504: nothing failed, so
        nothing is reported as failed. An explicit build keeps its job and claim (its own
        thread builds it again: it was only waiting on the plan's build); a plan's build is
        forgotten and its claim given up, so that the next request builds it afresh."""
        if job.explicit:
            job.status, job.stage, job.progress = "queued", "queued", 0.0
            return
        with self._lock:
            if self._jobs.get((self.tenant, job.key)) is job:
                del self._jobs[(self.tenant, job.key)]
        self._release(job)

    def _written(self, write: Future) -> None:
        with self._lock:
            self._writes.discard(write)

    def _release(self, job: BuildJob) -> None:
        """Give up this replica's claim on the job's build (keeping a failure's error for
        the other replicas); an outage here only delays others until the lease expires."""
        claim, job.claim = job.claim, None
        if claim is None:
            return
        try:
            if job.status == "failed":
                claim.fail(job.error or BUILD_FAILED)
            else:
                claim.finish()
        except Exception:
            log.warning("could not release the build claim of %s", job.key, exc_info=True)

    def _job(self, field_id: str, key: str, params: RoadmapParams) -> BuildJob:
        with self._lock:
            job = self._jobs.get((self.tenant, key))
            if job is None or job.status == "failed":
                job = self._jobs[(self.tenant, key)] = BuildJob(key, field_id, params)
                self._prune_jobs()
            return job

    def _prune_jobs(self) -> None:
        """Forget the oldest finished builds beyond ``max_finished_builds`` (caller holds the
        lock): every plan with a new seed adds one, and nothing else removes them. Builds in
        progress stay, or their status requests would lose them."""
        finished = [k for k, j in self._jobs.items() if j.status in FINISHED]
        for key in finished[:max(len(finished) - self.settings.max_finished_builds, 0)]:
            del self._jobs[key]

    def _settle_jobs(self, evicted: list[str]) -> None:
        """After a build finished: drop the builds of roadmaps the store has just evicted
        (listings must not show them as ready) and the oldest finished builds beyond the
        bound."""
        with self._lock:
            for key in evicted:
                job = self._jobs.get((self.tenant, key))
                if job is not None and job.status in FINISHED:
                    del self._jobs[(self.tenant, key)]
            self._prune_jobs()

    def request_build(self, field_id: str, params: RoadmapParams) -> BuildJob:
        """Start building a roadmap in the background unless it exists or is being built
        (here or on another replica): an identical request answers the existing job. The
        build is claimed before this returns, so every replica reports it from the moment
        its 202 is sent. A new build over the queue's bounds is refused (429 for the
        tenant's bound, 503 for the service's) before anything is claimed."""
        field_ = self.field(field_id)
        key = roadmap_key(field_.digest, params)
        with self._build_requests:
            status = self.status(field_id, key)
            if status is not None and status.status in ("ready", "building", "queued"):
                return status
            try:
                check_edge_budget(params, self.settings.max_roadmap_edges)
            except PlanningError as exc:  # answered now, not as a failed job to poll
                body = spec_problem(exc)
                raise ServiceError(body["status"], body["code"], body["title"],
                                   body["detail"], body.get("pointer"),
                                   limit=body.get("limit"), maximum=body.get("maximum"),
                                   actual=body.get("actual")) from None
            self.builds.check(self.tenant)
            claim = self._claim(field_id, key, params)
            if claim is None:  # another replica took it meanwhile
                return self.status(field_id, key) or BuildJob(key, field_id, params)
            job = self._job(field_id, key, params)
            job.explicit, job.claim = True, claim
            # Answered as accepted (202, queued) even if a small build is done before the
            # answer is: a new build is never "already built".
            accepted = copy.copy(job)
            self.builds.submit(self.tenant, lambda: self._build(field_id, params, job))
            return accepted

    def _build(self, field_id: str, params: RoadmapParams, job: BuildJob) -> None:
        try:
            planner = self.planner(field_id)
            rm = planner.roadmap(params)
            planner.arc_costs(params, CostModel(), rm)  # ready means plans are fast
            if job.began is None:  # restored, not built: its stored seconds stand
                stored = self.store.get_roadmap(job.key)
                seconds = stored.build_seconds if stored is not None else rm.build_seconds
            else:
                seconds = job.elapsed()
                if job.stored:  # else the later write of the kept roadmap carries them
                    self._record_seconds(job.key, seconds)
            job.ready(rm, seconds)
            self._settle_jobs([])
        except Exception:  # recorded on the job; logged for operators
            log.exception("roadmap build failed for field %s", field_id)
            if job.status != "failed":
                job.status, job.stage = "failed", "failed"
                job.error = BUILD_FAILED
        finally:
            self._release(job)

    def ready_params(self, field_id: str, key: str) -> RoadmapParams | None:
        """The parameters of a roadmap this replica knows to be ready, or None (never reads
        the store: safe on the event loop)."""
        with self._lock:
            job = self._jobs.get((self.tenant, key))
        if job is not None and job.field_id == field_id and job.status == "ready":
            return job.params
        return None

    def roadmap_params_of(self, field_id: str, key: str) -> RoadmapParams:
        """The parameters of the field's roadmap with id ``key`` (a ``roadmap_id``), ready
        here, on another replica, or in the store; a 404 if the field has no such roadmap,
        a 409 if it is not ready (blocking)."""
        known = self.ready_params(field_id, key)
        if known is not None:
            return known
        self.field(field_id)  # an unknown field is a 404 about the field
        job = self.status(field_id, key)
        if job is None:
            raise ServiceError(404, "not_found", "Roadmap not found",
                               f"field {field_id!r} has no roadmap with id {key!r} (never "
                               "built, deleted with the field, or evicted from the store to "
                               "make room): build it with POST .../roadmaps and use the id "
                               "it answers, or plan with `roadmap`", "/roadmap_id", id=key)
        if job.status != "ready":
            raise roadmap_unusable(job)
        return job.params

    def status(self, field_id: str, key: str) -> BuildJob | None:
        """The build status of a roadmap, the same on every replica: being built or failed
        here, being built or failed on another replica, stored, or None."""
        with self._lock:
            job = self._jobs.get((self.tenant, key))
        if job is not None and job.field_id == field_id and job.status != "ready":
            return job
        remote = self.cluster.build(self.tenant, key)
        if remote is not None and remote.field_id == field_id and not (
                job is not None and job.field_id == field_id
                and remote.owner == self.cluster.replica):
            return BuildJob.of_cluster(remote)
        # This replica's own claim outlives its ready roadmap until the store write is done:
        # the roadmap serves meanwhile, so it is ready.
        if job is not None and job.field_id == field_id:
            return job
        return next((stored_job(rec) for rec in self.store.list_roadmaps(field_id)
                     if rec.key == key), None)

    def statuses(self, field_id: str) -> list[BuildJob]:
        """Every roadmap of a field: stored ones and those being built anywhere."""
        seen = {rec.key: stored_job(rec) for rec in self.store.list_roadmaps(field_id)}
        own = set()  # this replica's claims: its own jobs say more (ready while storing)
        for build in self.cluster.builds_of_field(self.tenant, field_id):
            seen[build.key] = BuildJob.of_cluster(build)
            if build.owner == self.cluster.replica:
                own.add(build.key)
        with self._lock:
            for (tenant, key), job in self._jobs.items():
                if tenant == self.tenant and job.field_id == field_id and (
                        key not in seen or job.status != "ready" or key in own):
                    seen[key] = job
        return list(seen.values())


def stored_job(record: RoadmapRecord) -> BuildJob:
    """The status of a stored roadmap: ready."""
    return BuildJob(record.key, record.field_id, RoadmapParams(**record.params), "ready", 1.0,
                    "done", record.vertex_count, record.edge_count, record.build_seconds)


def roadmap_unusable(job: BuildJob) -> ServiceError:
    """The answer to a request naming, by ``roadmap_id``, a roadmap that is not ready: 409
    while it is queued or building (Retry-After, and where to poll), 409 once it failed
    (with the build's problem)."""
    href = f"/v1/fields/{job.field_id}/roadmaps/{job.key}"
    if job.status == "failed":
        error = job.error or BUILD_FAILED
        return ServiceError(409, "roadmap_failed", "Roadmap build failed",
                            f"the build of roadmap {job.key!r} failed ({error.get('detail')}); "
                            "fix its parameters and build it again with POST .../roadmaps, "
                            "or plan with `roadmap` instead", "/roadmap_id", id=job.key,
                            href=href, error=error)
    return ServiceError(409, "roadmap_not_ready", "Roadmap not ready",
                        f"roadmap {job.key!r} is still being built ({job.status}, stage "
                        f"{job.stage}, {100 * job.progress:.0f}% done); retry after the time "
                        "in Retry-After, or poll its status at href", "/roadmap_id",
                        headers={"Retry-After": str(NOT_READY_RETRY_AFTER)}, id=job.key,
                        href=href)
