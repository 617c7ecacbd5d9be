"""The owner of every roadmap: builds, stores, restores and claims, one record per build.

A roadmap is the (tenant, field, parameters) it was built for; its id is
:func:`core.roadmap_key` of the field's digest and the parameters. :class:`RoadmapRegistry`
is the one way a roadmap enters a planner's cache: a planner's roadmap source
(:meth:`RoadmapRegistry.source`, also that of the snapshot planners of a time-dependent
field, which plan on that field's roadmaps) restores it from the store or builds it under
the cluster's claim, and stores what it built. What this replica knows of a build is one
:class:`BuildJob` record, whatever the planners' cache holds: a build is reported ready
only once it is built and, for an explicit build, stored (a roadmap still in memory after
the store evicted it is written again, and one the store has no room for fails), and a
build another replica runs is reported from its claim.

A build runs for whoever wants it: the plan that asked for it, and any explicit build
(POST .../roadmaps) accepted for it meanwhile, on this replica (the job is explicit) or on
another (the claim is marked wanted). When the plan gives up (its request was answered 504)
the build goes on if an explicit build was accepted for it, and otherwise stops at its next
stage, its last included: a build nobody wants any more is not kept. Whether it is wanted
and giving its claim up are decided in one step, so a build accepted elsewhere is not lost.
Built roadmaps are always written by the registry's writer thread, never by the thread that
built them: a plan answers without waiting for the store.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from collections.abc import Callable
from typing import Any

from core import (
    Cancellation,
    CancelledError,
    CostModel,
    CrowdField,
    Planner,
    PlanningError,
    Progress,
    Roadmap,
    RoadmapParams,
    build_roadmap,
    check_edge_budget,
    restore_roadmap,
    roadmap_key,
)
from service import memory
from service.admission import BuildQueue
from service.build_workers import BuildProcessDied, BuildTooSlow, BuildWorkers, KeepBuilding
from service.cluster import POLL_SECONDS, Claim, ClusterBuild, Coordinator, LocalCoordinator
from service.convert import params_json
from service.metrics import Metrics
from service.problems import ServiceError, core_problem, problem_body
from service.settings import Settings
from service.store import RoadmapRecord, StoreFull, TenantStore, now

log = logging.getLogger("crowdpath")

#: Seconds a request naming a roadmap still being built is asked to wait before retrying.
NOT_READY_RETRY_AFTER = 2

#: Build statuses that no longer change.
FINISHED = ("ready", "failed")

#: Built roadmaps kept in memory, at most, until the store can take them (a roadmap is
#: derivable: one dropped beyond this is built again where it is needed).
UNSAVED_ROADMAPS = 16

#: Seconds after which a client may retry a build whose worker process died.
RETRY_DIED_BUILD_SECONDS = 5

#: The error of a build that failed for a reason that is not the request's (logged).
BUILD_FAILED = {"type": "about:blank", "title": "Build failed", "status": 500,
                "detail": "the roadmap build failed; the error was logged",
                "code": "internal_error"}

#: The error of an explicit build whose roadmap the store had no room for: it is not ready
#: (a ready build is stored), but its roadmap is kept in memory and written once the store
#: takes a write again, which its status then shows.
NOT_STORED = problem_body(
    507, "insufficient_storage", "Insufficient storage",
    "the store has no room left to write, so this roadmap was built but not stored and the "
    "build is not ready; it is kept in memory here and stored once the store has room (its "
    "status is then ready), or ask for it again with POST .../roadmaps after the operator "
    "freed space on the store's disk")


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
    # An explicit build was accepted for it: it completes even if the plan that began it
    # gives up, and it is ready only once stored and its arc costs integrated.
    explicit: bool = False
    claim: Claim | None = None  # this replica's claim while it builds
    began: float | None = None  # time.perf_counter() when this replica began building
    stored: bool = False  # whether the roadmap is known to be in the store
    write: Future | None = field(default=None, repr=False)  # a plan's pending store write
    # Stops the explicit build's own thread (DELETE .../roadmaps/{roadmap_id}).
    cancellation: Cancellation = field(default_factory=Cancellation, repr=False)
    cancelled: bool = False  # cancelled by DELETE: failed with CANCELLED, kept so
    work: Callable[[], None] | None = field(default=None, repr=False)  # its queued thread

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

#: Stages of an explicit build past its building: storing and the arc costs take no
#: cancellation, so a DELETE then is a 409 (the build is ready in a moment).
FINISHING_STAGES = ("storing", "arc_costs")


def in_process_build(field_: CrowdField, params: RoadmapParams,
                     progress: Progress | None = None) -> Roadmap:
    """A build in this process (build_processes 0): :func:`core.build_roadmap`, looked up
    at each call so that tests can hold a build (tests.service.conftest.HeldBuild)."""
    return build_roadmap(field_, params, progress)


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


def too_slow_problem(exc: BuildTooSlow) -> dict[str, Any]:
    """The problem body of a build stopped for running longer than max_build_seconds."""
    return problem_body(
        422, "build_too_slow", "Roadmap build too slow",
        f"{exc} (max_build_seconds = {exc.seconds:g}) and was stopped; ask for fewer samples "
        "or a smaller radius_factor, or upload a simpler obstacle set (fewer polygons and "
        "vertices), or ask the operator to raise CROWDPATH_MAX_BUILD_SECONDS",
        limit="build seconds", maximum=exc.seconds)


#: The error of an explicit build cancelled by DELETE .../roadmaps/{roadmap_id}.
CANCELLED = problem_body(
    409, "build_cancelled", "Roadmap build cancelled",
    "the build was cancelled (DELETE .../roadmaps/{roadmap_id}) before it was ready; ask for "
    "it again with POST .../roadmaps")


def handed_over() -> KeepBuilding:
    """What a plan that gave up raises to stop waiting for a build an explicit build of
    this replica wants: its thread is free, and the explicit build's waits for it."""
    return KeepBuilding("the request gave up; an explicit build of the same roadmap goes on "
                        "and waits for it")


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
        """Keep a built roadmap whose write failed, to write it once the store takes a write
        again (:meth:`RoadmapRegistry.store_written`). One kept again (its retry failed too,
        or it was built again) replaces its older entry and becomes the newest; past
        :data:`UNSAVED_ROADMAPS` the oldest are dropped, since a roadmap is derivable: one
        dropped is built again where it is needed, and no explicit build waits on it (one
        whose write failed was reported failed, not ready)."""
        with self.lock:
            self.items.pop((item.tenant, item.job.key), None)
            self.items[(item.tenant, item.job.key)] = item
            while len(self.items) > UNSAVED_ROADMAPS:
                del self.items[next(iter(self.items))]

    def __len__(self) -> int:
        return len(self.items)


class RoadmapRegistry:
    """Every roadmap of a runtime, for every tenant (see the module docstring). Shared by
    the runtime's tenant views; each call names its tenant."""

    def __init__(self, settings: Settings, store: Any, cluster: Coordinator,
                 metrics: Metrics, builds: BuildQueue,
                 build_workers: BuildWorkers) -> None:
        """``store`` is the runtime's (watched) store of every tenant."""
        self.settings, self.store, self.cluster = settings, store, cluster
        self.metrics, self.builds, self.build_workers = metrics, builds, build_workers
        self.records: dict[tuple[str, str], BuildJob] = {}
        self._lock = threading.Lock()
        # One build request is checked and started at a time, so that identical requests
        # racing each other answer one job and the queue's bounds are exact.
        self._build_requests = threading.Lock()
        self._unsaved = UnsavedRoadmaps()
        # Built roadmaps are stored here, after the plan that built one has its answer: a
        # roadmap is derivable, so nothing acknowledged waits on its write.
        self._writer = ThreadPoolExecutor(1, thread_name_prefix="store-roadmap")
        self._writes: set[Future] = set()

    def _store(self, tenant: str) -> Any:
        return TenantStore(self.store, tenant)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every built roadmap handed to the store has been written (or failed
        to be); False if ``timeout`` seconds passed first."""
        with self._lock:
            pending = list(self._writes)
        return not wait(pending, timeout).not_done

    def close(self) -> None:
        """Stop taking store writes and wait for those handed to the writer (a plan's
        roadmap, written after its answer, and an explicit build's, whose thread waits for
        it), so that every built roadmap is written, or kept and counted as unsaved, before
        the runtime closes the store. The build queue is closed first (by the runtime), so
        no build hands over a write after this; roadmaps still kept in memory are dropped
        with the process (they are derivable, and no explicit build was reported ready
        without its write)."""
        self._writer.shutdown(wait=True)

    def evicted(self, tenant: str, key: str) -> None:
        """A stored roadmap was evicted to make room: its finished build is forgotten (a
        listing must not show it ready); it is built again where it is needed."""
        self._settle_jobs(tenant, [key])

    def forget(self, tenant: str, field_id: str) -> None:
        """Drop the records of a deleted field's builds."""
        with self._lock:
            for key in [k for k, j in self.records.items()
                        if k[0] == tenant and j.field_id == field_id]:
                del self.records[key]

    # -- a planner's roadmaps -----------------------------------------------------------------
    def source(self, tenant: str, field_id: str, cancellation: Cancellation | None = None):
        """The roadmap source of a planner over the tenant's field ``field_id`` (and of its
        snapshot planners): the stored roadmap restored, or one built under this replica's
        claim (or another replica's, waited for). The build is the request's whose
        ``cancellation`` it is: once cancelled, it stops at its next stage unless an
        explicit build was accepted for the same roadmap meanwhile."""
        def source(field_: CrowdField, params: RoadmapParams,
                   progress: Progress | None = None) -> Roadmap:
            key = roadmap_key(field_.digest, params)
            restored = self._restore(tenant, field_id, field_, params, key)
            if restored is not None:
                return restored
            # Refuse an over-budget build before any sampling, and without a job: nothing
            # was started, so there is nothing to report on.
            check_edge_budget(params, self.settings.max_roadmap_edges)
            with self._lock:
                job = self.records.get((tenant, key))
            # An explicit build claimed the roadmap before answering 202.
            claim = job.claim if job is not None and job.claim is not None else \
                self._claim_or_wait(tenant, field_id, field_, key, params)
            if isinstance(claim, Roadmap):  # another replica built it meanwhile
                return claim
            return self._build_claimed(tenant, field_id, field_, params, key, claim, progress,
                                       cancellation)
        return source

    def _restore(self, tenant: str, field_id: str, field_: CrowdField, params: RoadmapParams,
                 key: str) -> Roadmap | None:
        """The stored roadmap, restored (not a build), or None."""
        store = self._store(tenant)
        stored = store.get_roadmap(key)
        if stored is None:
            return None
        rm = restore_roadmap(field_, params, stored.vertices, stored.edges)
        try:
            store.touch_roadmap(key)  # used: the field's other roadmaps go first
        except StoreFull:  # only eviction order is lost; the store's health logs it
            pass
        restored = self._job(tenant, field_id, key, params)
        restored.stored = True
        if not restored.explicit:
            restored.ready(rm, stored.build_seconds)
        return rm

    def _claim_or_wait(self, tenant: str, field_id: str, field_: CrowdField, key: str,
                       params: RoadmapParams) -> Claim | Roadmap:
        """This replica's claim on the build, or the roadmap another replica built while
        this one waited. A claim whose builder died expires and is taken over here; a wait
        longer than the request timeout answers 503 (the build goes on elsewhere)."""
        deadline = time.monotonic() + self.settings.request_timeout
        while True:
            claim = self._claim(tenant, field_id, key, params)
            if claim is not None:
                # Another replica may have stored it and released its claim between the
                # first look at the store and this claim: look again before building.
                restored = self._restore(tenant, field_id, field_, params, key)
                if restored is None:
                    return claim
                claim.finish()
                return restored
            self.cluster.wait(tenant, key, POLL_SECONDS)
            restored = self._restore(tenant, field_id, field_, params, key)
            if restored is not None:
                return restored
            if time.monotonic() > deadline:
                raise ServiceError(503, "building_elsewhere", "Roadmap being built",
                                   "another replica is building this roadmap and has not "
                                   "finished yet; retry after the time in Retry-After, or "
                                   "poll its status", headers={"Retry-After": "5"})

    def _claim(self, tenant: str, field_id: str, key: str,
               params: RoadmapParams) -> Claim | None:
        """The cluster's claim on a build, or None if another replica holds it. A claim the
        store has no room to record is taken locally instead: at worst two replicas build
        the same roadmap, where failing would fail the plan or build that needs it."""
        try:
            return self.cluster.claim(tenant, key, field_id, params_json(params))
        except StoreFull as exc:
            log.warning("could not record the build claim of roadmap %s (%s): building it "
                        "without one", key, exc)
            return LocalCoordinator().claim(tenant, key, field_id, params_json(params))

    def _build_claimed(self, tenant: str, field_id: str, field_: CrowdField,
                       params: RoadmapParams, key: str, claim: Claim,
                       progress: Progress | None,
                       cancellation: Cancellation | None) -> Roadmap:
        """Build a roadmap under this replica's claim and store it: a plan's roadmap after the
        plan has its answer (the claim released once it is stored), an explicit build's
        before its arc costs (the claim released once they are ready too)."""
        job = self._job(tenant, field_id, key, params)
        job.status, job.claim, job.began = "building", claim, time.perf_counter()
        wanted_elsewhere = False  # another replica accepted an explicit build of it

        def wanted() -> None:
            """Stop (CancelledError) if nobody wants the build any more: its request gave
            up and no explicit build was accepted for it, here or (marked on the claim, and
            decided with giving the claim up in one step) on another replica."""
            nonlocal wanted_elsewhere
            if (cancellation is None or not cancellation.cancelled or job.explicit
                    or wanted_elsewhere):
                return
            if self._give_up(job):
                cancellation.check()
            wanted_elsewhere = True

        def report(stage: str, done: float) -> None:
            stage_ = CORE_STAGES.get(stage, "graph")
            if stage_ == "storing" and not job.explicit:
                stage_ = "graph"  # a plan's build is ready next, stored after its answer
            job.stage, job.progress = stage_, STORING_PROGRESS * done
            claim.report(stage_, job.progress)
            still_wanted()
            if progress is not None:
                try:
                    progress(stage, done)
                except CancelledError:  # the request gave up; an explicit build has not
                    wanted()
                    if job.explicit:
                        raise handed_over() from None
                    if not wanted_elsewhere:
                        raise

        def still_wanted() -> None:
            """Every beat of the wait: a request that gave up stops the build if nobody
            else wants it, and stops waiting (its thread is free) if an explicit build of
            this replica wants it: that build's own thread waits for it from then on."""
            if cancellation is None or not cancellation.cancelled:
                return
            wanted()
            if job.explicit:
                raise handed_over()

        try:
            rm = self.build_workers.build(field_, params, report, tenant=tenant,
                                          key=(tenant, key), check=still_wanted)
            wanted()  # its last stage too: a roadmap nobody wants is not kept
        except CancelledError:
            self._abandon_build(tenant, job)
            raise
        except BuildProcessDied as exc:
            log.error("roadmap %s of field %s: %s", key, field_id, exc)
            self._fail(job, died_problem(exc))
            raise ServiceError(503, "build_died", "Roadmap build died", job.error["detail"],
                               headers={"Retry-After": str(RETRY_DIED_BUILD_SECONDS)}) from exc
        except BuildTooSlow as exc:
            log.warning("roadmap %s of field %s: %s", key, field_id, exc)
            self._fail(job, too_slow_problem(exc))
            raise ServiceError(422, "build_too_slow", "Roadmap build too slow",
                               job.error["detail"], limit="build seconds",
                               maximum=exc.seconds) from exc
        except ServiceError as exc:  # refused before it began (too many builds waiting)
            if job.explicit:
                self._fail(job, problem_body(exc.status, exc.code, exc.title, exc.detail,
                                             **exc.extra))
            else:
                self._abandon_build(tenant, job)
            raise
        except PlanningError as exc:
            self._fail(job, spec_problem(exc))
            raise
        except BaseException:
            self._fail(job, BUILD_FAILED)
            raise
        self.metrics.builds.observe(rm.build_seconds)
        self.metrics.vertices.observe(rm.vertex_count)
        self.metrics.edges.observe(rm.edge_count)
        with self._lock:  # an explicit build accepted from now on finds it stored or ready
            if not job.explicit:
                job.ready(rm, job.elapsed())  # the store write's seconds are added after
        # Stored on the writer, never on the thread that built it: a plan answers first,
        # and an explicit build's thread waits for the write (job.write) before its arc
        # costs, so that from then on its roadmap survives a crash of this replica.
        write = self._writer.submit(self._store_built, tenant, job, field_id, params, key, rm)
        job.write = write
        with self._lock:
            self._writes.add(write)
        write.add_done_callback(self._written)
        return rm

    def _give_up(self, job: BuildJob) -> bool:
        """Give up the claim on a build whose request gave up, unless an explicit build was
        accepted for it meanwhile (here: the job is explicit; on another replica: the claim
        is marked wanted, which the claim's release checks in the same step). True if the
        build is to stop."""
        claim = job.claim
        if job.explicit:
            return False
        if claim is not None:
            try:
                if not claim.abandon():
                    log.info("roadmap %s: its plan gave up, but another replica accepted an "
                             "explicit build of it: building it to the end", job.key)
                    return False
            except Exception:  # an outage: stop; the release below tries again
                log.warning("could not give up the build claim of %s", job.key, exc_info=True)
                return True
        with self._lock:
            if job.claim is claim:
                job.claim = None  # released; an explicit build accepted just now claims anew
        return True

    def _fail(self, job: BuildJob, error: dict[str, Any]) -> None:
        job.status, job.stage, job.error = "failed", "failed", error
        self._release(job)

    def _store_built(self, tenant: str, job: BuildJob, field_id: str, params: RoadmapParams,
                     key: str, rm: Roadmap) -> bool:
        """Store a roadmap this replica built, then (unless an explicit build still has arc
        costs to integrate) give up the claim, so that waiting replicas restore it; True if
        it was written. A write that fails never fails the plan that made it: it is logged
        and counted, and the roadmap, serving from memory meanwhile, is written once the
        store takes a write again (an explicit build waiting for it fails: it is not ready
        unstored)."""
        if not self.build_workers.processes:  # a worker's temporaries were the worker's
            memory.trim()  # a build's temporaries are many times the roadmap's size
        stored = False
        explicit = job.explicit
        try:
            stored = self._put_roadmap(tenant, job, field_id, params, key, rm)
            if stored and not explicit:  # a plan's build ends with its store write
                job.seconds = job.elapsed()
        finally:
            if not explicit:
                self._release(job)  # first: waiting replicas need only the roadmap
        if stored and not explicit:
            self._record_seconds(tenant, key, job.seconds)
        return stored

    def _ensure_stored(self, tenant: str, job: BuildJob, field_id: str,
                       params: RoadmapParams, rm: Roadmap) -> bool:
        """Before an explicit build is ready: its roadmap is in the store; True if it is
        (False: the store had no room, and the roadmap is kept to be written later). It may
        have come from memory (the planners' cache) rather than from a build or the store:
        still there after the store evicted it, or built by a plan whose write is pending
        (waited for) or failed (tried again)."""
        write = job.write
        if write is not None:
            try:
                written = write.result()
            except Exception:  # an unexpected error of the write itself: not stored
                log.exception("the store write of roadmap %s failed", job.key)
                written = False
            return bool(written) or job.stored
        if job.stored:
            return True
        if any(rec.key == job.key for rec in self._store(tenant).list_roadmaps(field_id)):
            job.stored = True
            return True
        return self._put_roadmap(tenant, job, field_id, params, job.key, rm)

    @staticmethod
    def _seconds_so_far(job: BuildJob, rm: Roadmap) -> float:
        """The build's seconds as far as they are known when its roadmap is written: all of
        them once it is ready (a write retried later), else those until now."""
        if job.status == "ready" and job.seconds is not None:
            return job.seconds
        return job.elapsed() if job.began is not None else rm.build_seconds

    def _record_seconds(self, tenant: str, key: str, seconds: float) -> None:
        """Store the whole build's seconds with its roadmap (written before they were
        known); a failure only leaves the roadmap's seconds short, so it is logged."""
        try:
            self._store(tenant).set_build_seconds(key, seconds)
        except Exception:
            log.warning("could not record the build seconds of roadmap %s", key,
                        exc_info=True)

    def _put_roadmap(self, tenant: str, job: BuildJob, field_id: str, params: RoadmapParams,
                     key: str, rm: Roadmap) -> bool:
        """Write a built roadmap to the store; True if it was written. One that cannot be
        written is kept (a bounded few) to be written once the store takes a write again."""
        evicted: list[str] = []
        try:
            evicted = self._store(tenant).put_roadmap(RoadmapRecord(
                key, field_id, params_json(params), now(), rm.vertex_count, rm.edge_count,
                self._seconds_so_far(job, rm), rm.vertices, rm.edges),
                keep=self.settings.max_roadmaps_per_field)
        except Exception as exc:
            self.metrics.store_failures.inc()
            self._unsaved.keep(UnsavedRoadmap(tenant, job, field_id, params, rm))
            self.metrics.unsaved_roadmaps.set(len(self._unsaved))
            if isinstance(exc, StoreFull):  # no traceback: the error says it all
                log.error("could not store roadmap %s of field %s: %s; it serves from memory "
                          "here and is stored once the store has room", key, field_id, exc)
            else:
                log.exception("could not store roadmap %s of field %s: it serves from "
                              "memory here and is stored at the next successful write",
                              key, field_id)
            self._settle_jobs(tenant, [])
            return False
        job.stored = True
        with self._lock:  # an explicit build failed for want of room: stored now, so ready
            if job.status == "failed" and self.records.get((tenant, key)) is job:
                del self.records[(tenant, key)]  # its status is the store's from now on
        self._settle_jobs(tenant, evicted)
        return True

    def store_written(self) -> None:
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
            if not self._put_roadmap(item.tenant, item.job, item.field_id, item.params,
                                     item.job.key, item.rm):
                for later in items[done + 1:]:
                    unsaved.keep(later)
                break
            log.info("stored roadmap %s of field %s, kept in memory until the store had "
                     "room", item.job.key, item.field_id)
        self.metrics.unsaved_roadmaps.set(len(unsaved))

    def _abandon_build(self, tenant: str, job: BuildJob) -> None:
        """A build stopped because nobody wanted it any more (its request was answered
        504): nothing failed, so nothing is reported as failed. It is forgotten and its
        claim given up, so that the next request builds it afresh, unless an explicit build
        was accepted for it meanwhile: that one keeps the job and claim and builds it
        itself (its thread waits for the same build), or it was cancelled by DELETE."""
        with self._lock:
            if job.explicit:  # handed over (KeepBuilding): the build goes on as it was
                return
            # A build cancelled by DELETE keeps its record: its failure is what polls see.
            if not job.cancelled and self.records.get((tenant, job.key)) is job:
                del self.records[(tenant, job.key)]
        self._release(job)

    def _written(self, write: Future) -> None:
        with self._lock:
            self._writes.discard(write)

    def _release(self, job: BuildJob) -> None:
        """Give up this replica's claim on the job's build (keeping a failure's error for
        the other replicas); an outage here only delays others until the lease expires."""
        with self._lock:  # a DELETE and the build's thread may both release it: once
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

    def _job(self, tenant: str, field_id: str, key: str, params: RoadmapParams) -> BuildJob:
        with self._lock:
            job = self.records.get((tenant, key))
            if job is None or job.status == "failed":
                job = self.records[(tenant, key)] = BuildJob(key, field_id, params)
                self._prune_jobs()
            return job

    def _prune_jobs(self) -> None:
        """Forget the oldest finished builds beyond ``max_finished_builds`` (caller holds the
        lock): every plan with a new seed adds one, and nothing else removes them. Builds in
        progress stay, or their status requests would lose them."""
        finished = [k for k, j in self.records.items() if j.status in FINISHED]
        for key in finished[:max(len(finished) - self.settings.max_finished_builds, 0)]:
            del self.records[key]

    def _settle_jobs(self, tenant: str, evicted: list[str]) -> None:
        """After a build finished: drop the builds of roadmaps the store has just evicted
        (listings must not show them as ready) and the oldest finished builds beyond the
        bound."""
        with self._lock:
            for key in evicted:
                job = self.records.get((tenant, key))
                if job is not None and job.status in FINISHED:
                    del self.records[(tenant, key)]
            self._prune_jobs()

    # -- explicit builds ------------------------------------------------------------------------
    def request_build(self, tenant: str, field_id: str, digest: str,
                      params: RoadmapParams, planner: Callable[[], Planner]) -> BuildJob:
        """Start building a roadmap in the background unless it exists or is being built
        (here or on another replica): an identical request answers the existing job. A
        build a plan is running, here or on another replica, is accepted too: it then
        completes even if the plan gives up. A roadmap a plan built but whose store write is
        pending or failed is accepted as a build at its "storing" stage: it is ready once
        stored. The build is claimed before this returns, so every replica reports it from
        the moment its 202 is sent. A build this replica would start a thread for over the
        queue's bounds is refused (429 for the tenant's bound, 503 for the service's)
        before anything is claimed; one another replica runs costs nothing here and is
        never refused. ``planner()`` makes the planner the build runs on."""
        key = roadmap_key(digest, params)
        with self._build_requests:
            status = self.status(tenant, field_id, key)
            if status is not None and status.status in ("building", "queued"):
                joined = self._join_plan_build(tenant, status, field_id, params, planner)
                if joined is not None:
                    return joined
                # Accepted already, or a plan's build given up (or released) just now
                # (forgotten: then it is built anew, below).
                status = self.status(tenant, field_id, key)
            if status is not None and status.status == "ready":
                storing = self._store_plan_build(tenant, status, field_id, params, planner)
                if storing is not None:
                    return storing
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
            self.builds.check(tenant)
            claim = self._claim(tenant, field_id, key, params)
            if claim is None:  # another replica took it meanwhile
                return self.status(tenant, field_id, key) or BuildJob(key, field_id, params)
            job = self._job(tenant, field_id, key, params)
            job.explicit, job.claim = True, claim
            # Answered as accepted (202, queued) even if a small build is done before the
            # answer is: a new build is never "already built".
            accepted = copy.copy(job)
            job.work = lambda: self._build(tenant, field_id, params, job, planner)
            self.builds.submit(tenant, job.work)
            return accepted

    def _join_plan_build(self, tenant: str, job: BuildJob, field_id: str,
                         params: RoadmapParams, planner: Callable[[], Planner]
                         ) -> BuildJob | None:
        """Accept an explicit build of a roadmap a plan is building: from now on the build
        goes on if the plan gives up. A plan of this replica's (its record, with its claim):
        the explicit build's thread takes it to ready. Another replica's (``job`` is its
        claim's status): its claim is marked wanted, which its builder checks before giving
        it up, and every replica reports it ready once it is stored. None if ``job`` is no
        such build (already accepted, or given up or finished just now)."""
        def joinable() -> bool:
            return (self.records.get((tenant, job.key)) is job and job.claim is not None
                    and not job.explicit and job.status in ("queued", "building"))

        with self._lock:
            local = self.records.get((tenant, job.key)) is job
            if local and not joinable():
                return None
        if not local:  # another replica's: nothing runs here, so nothing is refused
            return job if self.cluster.want(tenant, job.key) else None
        self.builds.check(tenant)  # a thread is submitted below
        with self._lock:
            if not joinable():
                return None
            job.explicit = True
            accepted = copy.copy(job)
        job.work = lambda: self._build(tenant, field_id, params, job, planner)
        self.builds.submit(tenant, job.work)
        return accepted

    def _store_plan_build(self, tenant: str, job: BuildJob, field_id: str,
                          params: RoadmapParams, planner: Callable[[], Planner]
                          ) -> BuildJob | None:
        """Accept an explicit build of a roadmap a plan of this replica built (ready here)
        but has not stored yet, its write pending or failed: the build goes on at its
        "storing" stage, claimed, and is ready once stored (or fails if the store has no
        room). None if ``job`` is no such record (stored, or another replica's)."""
        with self._lock:
            if (self.records.get((tenant, job.key)) is not job or job.status != "ready"
                    or job.stored):
                return None
        self.builds.check(tenant)
        claim = None
        if job.claim is None:  # its write released it: claimed again while it is stored
            claim = self._claim(tenant, field_id, job.key, params)
            if claim is None:  # another replica builds it just now
                return self.status(tenant, field_id, job.key)
        with self._lock:
            if job.write is not None and job.write.done():
                job.write = None  # that write failed: the build's thread tries again
            if claim is not None:
                job.claim = claim
            seconds = job.seconds  # the build's own; its store write adds its seconds
            job.explicit = True
            job.status, job.stage, job.progress = "building", "storing", STORING_PROGRESS
            accepted = copy.copy(job)
        job.work = lambda: self._build(tenant, field_id, params, job, planner, seconds)
        self.builds.submit(tenant, job.work)
        return accepted

    def _build(self, tenant: str, field_id: str, params: RoadmapParams, job: BuildJob,
               planner: Callable[[], Planner], seconds: float | None = None) -> None:
        """An explicit build's thread: the roadmap (built, joined, restored or from memory),
        stored, its arc costs integrated, then ready; failed if the store had no room for it
        (not ready unstored). ``seconds``: those of a plan's build it completes."""
        try:
            if job.cancelled:  # cancelled while it waited for a thread
                return
            planner_ = planner(job.cancellation)
            rm = planner_.roadmap(params)
            with self._lock:  # checked with the stage: from "storing" on, DELETE is a 409
                if job.cancelled:  # a plan's build it joined ended after the cancel
                    return
                job.stage, job.progress = "storing", STORING_PROGRESS
            if not self._ensure_stored(tenant, job, field_id, params, rm):
                # Nothing builds it any more, so the claim goes, without a failure for the
                # other replicas: the roadmap kept in memory is stored once there is room.
                self._release(job)
                job.status, job.stage, job.error = "failed", "failed", NOT_STORED
                return
            job.stage, job.progress = "arc_costs", ARC_COSTS_PROGRESS
            if job.claim is not None:
                job.claim.report(job.stage, job.progress)
            planner_.arc_costs(params, CostModel(), rm)  # ready means plans are fast
            if job.began is None:  # restored, not built: its stored seconds stand
                stored = self._store(tenant).get_roadmap(job.key)
                seconds = stored.build_seconds if stored is not None else rm.build_seconds
            else:
                seconds = seconds if seconds is not None else job.elapsed()
                if job.stored:  # else the later write of the kept roadmap carries them
                    self._record_seconds(tenant, job.key, seconds)
            job.ready(rm, seconds)
            self._settle_jobs(tenant, [])
        except Exception:  # recorded on the job; logged for operators
            if job.status == "failed":  # a known failure, recorded and logged already
                return
            log.exception("roadmap build failed for field %s", field_id)
            if job.status != "failed":
                job.status, job.stage = "failed", "failed"
                job.error = BUILD_FAILED
        finally:
            self._release(job)

    def cancel_build(self, tenant: str, field_id: str, key: str) -> None:
        """DELETE .../roadmaps/{key}: cancel this replica's explicit build of the roadmap,
        queued or building (its status becomes failed, code ``build_cancelled``; its build
        stops within a beat unless a plan still waits for it). A build already cancelled or
        failed: nothing to do. A 404 if the field has no such roadmap; a 409 if the roadmap
        is ready (stored roadmaps go with their field), is being built for a plan request
        only (it stops when the plan does), or is built by another replica."""
        with self._build_requests:
            status = self.status(tenant, field_id, key)
            if status is None:
                raise ServiceError(404, "not_found", "Roadmap not found",
                                   f"field {field_id!r} has no roadmap with id {key!r}",
                                   id=key)
            if status.status == "failed":
                return  # cancelled already, or failed: its failure is its status
            href = f"/v1/fields/{field_id}/roadmaps/{key}"
            if status.status == "ready":
                raise ServiceError(
                    409, "roadmap_ready", "Roadmap already built",
                    f"roadmap {key!r} is built and stored, so there is no build to cancel; "
                    "stored roadmaps are derived data and are deleted with their field "
                    "(DELETE /v1/fields/{field_id}) or evicted by the store to make room",
                    id=key, href=href)
            with self._lock:
                job = self.records.get((tenant, key))
                local = job is status
                if local and job.stage in FINISHING_STAGES:
                    # Past its build: it is being stored or its arc costs integrated, which
                    # take no cancellation, and it is ready in a moment.
                    raise ServiceError(
                        409, "build_not_cancellable", "Build finishing",
                        f"roadmap {key!r} is built and now at its {job.stage!r} stage, which "
                        "cannot be stopped; it is ready in a moment (poll its status)",
                        id=key, href=href)
                if local and job.explicit:
                    job.explicit, job.cancelled = False, True
                    job.status, job.stage, job.error = "failed", "failed", CANCELLED
                    job.cancellation.cancel()
                    work = job.work
                else:
                    work = None
            if local and job.cancelled:
                # Still waiting for a thread: its place in the queue is freed now.
                if work is not None:
                    self.builds.drop(tenant, work)
                # The claim records the failure now, for every replica: the build's thread,
                # stopping, would only give the claim up (as for a plan nobody waits for).
                self._release(job)
                return
            if not local:
                raise ServiceError(
                    409, "build_elsewhere", "Build runs on another replica",
                    f"roadmap {key!r} is being built by another replica of the service, and "
                    "builds can be cancelled only on the replica that runs them; poll its "
                    "status at href, or retry the DELETE (a load balancer may send it there)",
                    id=key, href=href)
            raise ServiceError(
                409, "build_not_cancellable", "Build not cancellable",
                f"roadmap {key!r} is being built for a plan request, not by POST "
                ".../roadmaps; it stops by itself if that request gives up", id=key,
                href=href)

    # -- statuses -------------------------------------------------------------------------------
    def ready_params(self, tenant: str, field_id: str, key: str) -> RoadmapParams | None:
        """The parameters of a roadmap this replica knows to be ready, or None (never reads
        the store: safe on the event loop)."""
        with self._lock:
            job = self.records.get((tenant, key))
        if job is not None and job.field_id == field_id and job.status == "ready":
            return job.params
        return None

    def params_of(self, tenant: str, field_id: str, key: str,
                  field_exists: Callable[[], Any] | None = None) -> RoadmapParams:
        """The parameters of the field's roadmap with id ``key`` (a ``roadmap_id``), ready
        here, on another replica, or in the store; a 404 if the field has no such roadmap,
        a 409 if it is not ready (blocking). Unless this replica knows it ready,
        ``field_exists()`` is called first (it raises the 404 of an unknown field)."""
        known = self.ready_params(tenant, field_id, key)
        if known is not None:
            return known
        if field_exists is not None:
            field_exists()
        job = self.status(tenant, field_id, key)
        if job is None:
            raise ServiceError(404, "not_found", "Roadmap not found",
                               f"field {field_id!r} has no roadmap with id {key!r} (never "
                               "built, deleted with the field, or evicted from the store to "
                               "make room): build it with POST .../roadmaps and use the id "
                               "it answers, or plan with `roadmap`", "/roadmap_id", id=key)
        if job.status != "ready":
            raise roadmap_unusable(job)
        return job.params

    def status(self, tenant: str, field_id: str, key: str) -> BuildJob | None:
        """The build status of a roadmap, the same on every replica: being built or failed
        here, being built or failed on another replica, stored, or None."""
        with self._lock:
            job = self.records.get((tenant, key))
        if job is not None and job.field_id == field_id and job.status != "ready":
            return job
        remote = self.cluster.build(tenant, key)
        if remote is not None and remote.field_id == field_id and not (
                job is not None and job.field_id == field_id
                and remote.owner == self.cluster.replica):
            return BuildJob.of_cluster(remote)
        # This replica's own claim outlives its ready roadmap until the store write is done:
        # the roadmap serves meanwhile, so it is ready.
        if job is not None and job.field_id == field_id:
            return job
        return next((stored_job(rec) for rec in self._store(tenant).list_roadmaps(field_id)
                     if rec.key == key), None)

    def statuses(self, tenant: str, field_id: str) -> list[BuildJob]:
        """Every roadmap of a field: stored ones and those being built anywhere."""
        seen = {rec.key: stored_job(rec) for rec in self._store(tenant).list_roadmaps(field_id)}
        own = set()  # this replica's claims: its own jobs say more (ready while storing)
        for build in self.cluster.builds_of_field(tenant, field_id):
            seen[build.key] = BuildJob.of_cluster(build)
            if build.owner == self.cluster.replica:
                own.add(build.key)
        with self._lock:
            for (tenant_, key), job in self.records.items():
                if tenant_ == tenant and job.field_id == field_id and (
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
