"""Coordination between replicas: who builds a roadmap, and which fields were deleted.

:class:`Runtime` asks a :class:`Coordinator` to "claim this build" and to tell it of deletes;
it never knows which kind it has. :class:`LocalCoordinator` serves one process on the
embedded SQLite store (claims always succeed: the caches' single-flight already makes one
build per process). :class:`PostgresCoordinator` serves replicas on one PostgreSQL database:

- A build claim is a row of ``builds`` holding the owner and a lease. The owner renews it
  every :data:`RENEW_SECONDS` (writing its progress, so every replica reports the same
  status) and deletes it when the roadmap is stored. A replica that finds a live claim waits
  for it; one that finds an expired claim (its builder died) takes it over, so a killed
  builder's work restarts within :data:`LEASE_SECONDS` plus a poll.
- Deletes are announced by the store with ``NOTIFY`` in the deleting transaction; a
  listener thread per replica drops what it cached of the field. Build releases are
  announced the same way, so waiters wake at once rather than at their next poll. If the
  listener's connection breaks, notifications may have been missed: on reconnecting it
  asks the runtime to drop every cached field.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable, Protocol

from service.problems import problem_body

log = logging.getLogger("crowdpath")

#: How long a claim lives without renewal (s): a dead builder's roadmap is taken over
#: after at most this long, plus one poll.
LEASE_SECONDS = 10.0

#: How often a builder renews its claim (s).
RENEW_SECONDS = 2.0

#: Longest pause between two looks at a claim held by another replica (s).
POLL_SECONDS = 0.5

#: The channel on which released (finished or failed) builds are announced.
BUILDS_CHANNEL = "crowdpath_builds"


@dataclass(frozen=True)
class ClusterBuild:
    """A build in progress (or failed) somewhere in the cluster, as every replica sees it."""

    tenant: str
    key: str
    field_id: str
    params: dict[str, Any]
    owner: str
    status: str
    progress: float
    stage: str | None
    error: dict[str, Any] | None
    started: float


def build_lost(owner: str) -> dict[str, Any]:
    """The problem of a build whose replica stopped before finishing it. The replica
    (``owner``: host, process id and a token) is never named to a tenant; operators find it
    in the claim's row (the ``builds`` table's ``owner``) and the log at debug level."""
    log.debug("a build's replica (%s) stopped before finishing it: its lease lapsed", owner)
    return problem_body(503, "build_lost", "Roadmap build lost",
                        "the replica building this roadmap stopped before it finished (its "
                        "claim's lease lapsed); ask for it again with POST .../roadmaps (or "
                        "plan on it), and another replica builds it")


class Claim:
    """The right to build one roadmap, renewed in the background until released."""

    def __init__(self, coordinator: "Coordinator", tenant: str, key: str) -> None:
        self.coordinator, self.tenant, self.key = coordinator, tenant, key
        self.progress, self.stage = 0.0, "queued"
        self._released = threading.Event()
        self._renewer: threading.Thread | None = None

    def report(self, stage: str, progress: float) -> None:
        """Record the build's progress; it reaches the database with the next renewal."""
        self.stage, self.progress = stage, progress

    def start_renewing(self) -> None:
        self._renewer = threading.Thread(target=self._renew, name="lease", daemon=True)
        self._renewer.start()

    def _renew(self) -> None:
        while not self._released.wait(RENEW_SECONDS):
            try:
                self.coordinator.renew(self)
            except Exception:  # an outage: keep trying; the lease may lapse meanwhile
                log.warning("could not renew the build claim of %s", self.key, exc_info=True)

    def finish(self) -> None:
        """Release after success (the roadmap is stored)."""
        self._released.set()
        self.coordinator.release(self, None)

    def fail(self, error: dict[str, Any]) -> None:
        """Release after failure, leaving the error for every replica to report."""
        self._released.set()
        self.coordinator.release(self, error)

    def abandon(self) -> bool:
        """Release a build nobody here wants any more, unless another replica accepted an
        explicit build of it meanwhile (:meth:`Coordinator.want`): True if released (stop
        building), False if it is wanted (build it to the end, then release it as usual).
        The two are decided at once, in the database, so no accepted build is dropped."""
        if not self.coordinator.abandon(self):
            return False
        self._released.set()
        return True


class Coordinator(Protocol):
    """What the runtime needs from the cluster (see the module docstring)."""

    replica: str

    def claim(self, tenant: str, key: str, field_id: str,
              params: dict[str, Any]) -> Claim | None: ...
    def renew(self, claim: Claim) -> None: ...
    def release(self, claim: Claim, error: dict[str, Any] | None) -> None: ...
    def abandon(self, claim: Claim) -> bool: ...
    def want(self, tenant: str, key: str) -> bool: ...
    def build(self, tenant: str, key: str) -> ClusterBuild | None: ...
    def builds_of_field(self, tenant: str, field_id: str) -> list[ClusterBuild]: ...
    def wait(self, tenant: str, key: str, seconds: float) -> None: ...
    def on_field_deleted(self, callback: Callable[[str | None, str | None], None]) -> None: ...
    def close(self) -> None: ...


def replica_name() -> str:
    """A name for this process unique in the cluster: host, pid and a random suffix."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class LocalCoordinator:
    """One process alone: every claim succeeds and nothing is announced."""

    def __init__(self) -> None:
        self.replica = replica_name()

    def claim(self, tenant: str, key: str, field_id: str,
              params: dict[str, Any]) -> Claim | None:
        return Claim(self, tenant, key)

    def renew(self, claim: Claim) -> None:
        pass

    def release(self, claim: Claim, error: dict[str, Any] | None) -> None:
        pass

    def abandon(self, claim: Claim) -> bool:
        return True  # nobody else can want it: this process's own builds are its records

    def want(self, tenant: str, key: str) -> bool:
        return False  # no other replica builds anything

    def build(self, tenant: str, key: str) -> ClusterBuild | None:
        return None

    def builds_of_field(self, tenant: str, field_id: str) -> list[ClusterBuild]:
        return []

    def wait(self, tenant: str, key: str, seconds: float) -> None:
        time.sleep(seconds)

    def on_field_deleted(self, callback: Callable[[str | None, str | None], None]) -> None:
        pass

    def close(self) -> None:
        pass


CLAIM_SQL = """
INSERT INTO builds (tenant, key, field_id, params, owner, lease_until, status, progress,
                    stage, error, started)
VALUES (%(tenant)s, %(key)s, %(field_id)s, %(params)s, %(owner)s,
        clock_timestamp() + make_interval(secs => %(lease)s), 'building', 0, 'queued', NULL,
        extract(epoch FROM clock_timestamp()))
ON CONFLICT (tenant, key) DO UPDATE SET
    field_id = EXCLUDED.field_id, params = EXCLUDED.params, owner = EXCLUDED.owner,
    lease_until = EXCLUDED.lease_until, status = 'building', progress = 0, stage = 'queued',
    error = NULL, started = EXCLUDED.started, wanted = false
WHERE builds.lease_until < clock_timestamp() OR builds.status = 'failed'
RETURNING owner
"""


class PostgresCoordinator:
    """Claims with leases in the ``builds`` table and NOTIFY-driven invalidation."""

    def __init__(self, store, url: str) -> None:
        """``store`` is the :class:`PostgresStore` whose pool and schema are used; ``url``
        opens the listener's own connection."""
        self.replica = replica_name()
        self._store, self._url = store, url
        self._callbacks: list[Callable[[str | None, str | None], None]] = []
        self._wakeups: dict[tuple[str, str], threading.Event] = {}
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._listening = threading.Event()
        self._listener = threading.Thread(target=self._listen, name="cluster-listener",
                                          daemon=True)
        self._listener.start()
        self._listening.wait(5.0)

    # -- claims -----------------------------------------------------------------------------
    def claim(self, tenant: str, key: str, field_id: str,
              params: dict[str, Any]) -> Claim | None:
        with self._store.transaction() as conn:
            row = conn.execute(CLAIM_SQL, {
                "tenant": tenant, "key": key, "field_id": field_id,
                "params": json.dumps(params), "owner": self.replica,
                "lease": LEASE_SECONDS}).fetchone()
        if row is None:
            return None
        claim = Claim(self, tenant, key)
        claim.start_renewing()
        return claim

    def renew(self, claim: Claim) -> None:
        with self._store.transaction() as conn:
            conn.execute(
                "UPDATE builds SET lease_until = clock_timestamp() + make_interval(secs => %s), "
                "progress = %s, stage = %s WHERE tenant = %s AND key = %s AND owner = %s",
                (LEASE_SECONDS, claim.progress, claim.stage, claim.tenant, claim.key,
                 self.replica))

    def release(self, claim: Claim, error: dict[str, Any] | None) -> None:
        with self._store.transaction() as conn:
            if error is None:
                conn.execute("DELETE FROM builds WHERE tenant = %s AND key = %s AND owner = %s",
                             (claim.tenant, claim.key, self.replica))
            else:
                conn.execute("UPDATE builds SET status = 'failed', error = %s, "
                             "lease_until = clock_timestamp() WHERE tenant = %s AND key = %s "
                             "AND owner = %s",
                             (json.dumps(error), claim.tenant, claim.key, self.replica))
            conn.execute("SELECT pg_notify(%s, %s)",
                         (BUILDS_CHANNEL, json.dumps([claim.tenant, claim.key])))

    def abandon(self, claim: Claim) -> bool:
        """Delete this replica's claim unless another replica marked it wanted; True if
        deleted (announced like a release: waiters build it themselves)."""
        with self._store.transaction() as conn:
            row = conn.execute(
                "DELETE FROM builds WHERE tenant = %s AND key = %s AND owner = %s "
                "AND NOT wanted RETURNING key", (claim.tenant, claim.key, self.replica)
            ).fetchone()
            wanted = row is None and conn.execute(
                "SELECT 1 FROM builds WHERE tenant = %s AND key = %s AND owner = %s",
                (claim.tenant, claim.key, self.replica)).fetchone() is not None
            if not wanted:
                conn.execute("SELECT pg_notify(%s, %s)",
                             (BUILDS_CHANNEL, json.dumps([claim.tenant, claim.key])))
        return not wanted

    def want(self, tenant: str, key: str) -> bool:
        """Mark the live claim on a roadmap (another replica's build) wanted: its builder
        then completes it even if the plan that began it gives up. False if there is no
        live claim any more (it was released, stored or abandoned: look again)."""
        with self._store.transaction() as conn:
            row = conn.execute(
                "UPDATE builds SET wanted = true WHERE tenant = %s AND key = %s AND "
                "status <> 'failed' AND lease_until >= clock_timestamp() RETURNING owner",
                (tenant, key)).fetchone()
        return row is not None

    def build(self, tenant: str, key: str) -> ClusterBuild | None:
        """The live (or failed) claim on a roadmap, or None."""
        found = self._builds("key = %s", (tenant, key))
        return found[0] if found else None

    def builds_of_field(self, tenant: str, field_id: str) -> list[ClusterBuild]:
        """The live (or failed) claims on a field's roadmaps."""
        return self._builds("field_id = %s", (tenant, field_id))

    def _builds(self, condition: str, args: tuple) -> list[ClusterBuild]:
        """The claims matching ``condition``. A claim whose lease lapsed unreleased (its
        replica was killed mid-build) is reported failed, with a ``build_lost`` problem,
        until a new build request takes it over."""
        with self._store.transaction() as conn:
            rows = conn.execute(
                "SELECT key, field_id, params, owner, status, progress, stage, error, started, "
                "lease_until < clock_timestamp() "
                f"FROM builds WHERE tenant = %s AND {condition}", args).fetchall()
        found = []
        for key, field_id, params, owner, status, progress, stage, error, started, lapsed \
                in rows:
            problem = json.loads(error) if error else None
            if status != "failed" and lapsed:
                status, stage, problem = "failed", "failed", build_lost(owner)
            found.append(ClusterBuild(args[0], key, field_id, json.loads(params), owner,
                                      status, float(progress), stage, problem, float(started)))
        return found

    def wait(self, tenant: str, key: str, seconds: float) -> None:
        """Sleep until the claim on (tenant, key) is released or ``seconds`` pass."""
        with self._lock:
            event = self._wakeups.setdefault((tenant, key), threading.Event())
        event.wait(seconds)
        with self._lock:
            if self._wakeups.get((tenant, key)) is event and event.is_set():
                del self._wakeups[(tenant, key)]

    # -- announcements ----------------------------------------------------------------------
    def on_field_deleted(self, callback: Callable[[str | None, str | None], None]) -> None:
        """``callback(tenant, field_id)`` on every delete in the cluster;
        ``callback(None, None)`` when some may have been missed (drop everything)."""
        self._callbacks.append(callback)

    def _listen(self) -> None:
        import psycopg

        from service.store.postgres import FIELDS_CHANNEL

        backoff = 0.2
        first = True
        while not self._closed.is_set():
            try:
                with psycopg.connect(self._url, autocommit=True, connect_timeout=5) as conn:
                    conn.execute(f"LISTEN {FIELDS_CHANNEL}")
                    conn.execute(f"LISTEN {BUILDS_CHANNEL}")
                    if not first:  # deletes during the outage went unheard
                        self._announce(None, None)
                    first, backoff = False, 0.2
                    self._listening.set()
                    while not self._closed.is_set():
                        for note in conn.notifies(timeout=1.0):
                            self._dispatch(note.channel, note.payload)
            except Exception:
                if self._closed.is_set():
                    return
                log.warning("cluster listener lost its connection; reconnecting in %.1f s",
                            backoff)
                self._closed.wait(backoff)
                backoff = min(backoff * 2, 5.0)

    def _dispatch(self, channel: str, payload: str) -> None:
        from service.store.postgres import FIELDS_CHANNEL

        tenant, ident = json.loads(payload)
        if channel == FIELDS_CHANNEL:
            self._announce(tenant, ident)
        else:
            with self._lock:
                event = self._wakeups.get((tenant, ident))
            if event is not None:
                event.set()

    def _announce(self, tenant: str | None, field_id: str | None) -> None:
        for callback in self._callbacks:
            try:
                callback(tenant, field_id)
            except Exception:
                log.exception("invalidation callback failed")

    def close(self) -> None:
        self._closed.set()
        self._listener.join(timeout=3.0)


def open_cluster(settings, store) -> Coordinator:
    """The coordinator for ``store``: PostgreSQL's when replicas share one, else local."""
    if settings.database_url:
        return PostgresCoordinator(store, settings.database_url)
    return LocalCoordinator()
