"""Replicas on one PostgreSQL database behind HAProxy: real processes, real failures.

* ``test_mixed_load_with_a_replica_killed``: three uvicorn replicas behind HAProxy running
  ``deploy/haproxy.cfg`` (rewritten for loopback only), a bounded mixed load from a few
  client threads (uploads, cold and warm plans, matrices, the same new roadmap asked of
  every replica at once, deletes), one replica SIGKILLed and restarted meanwhile. Checked:
  every acknowledged upload reads back bit for bit; no 500 ever; failures are retryable
  502/503/504 and only around the kill (plus, at the kill instant, at most one answer per
  client cut off half-sent: a SIGKILL cannot be hidden from a response already begun); a
  delete is seen by every replica within 1 s; every roadmap is built once in the cluster.
* ``test_a_replica_loads_what_another_built``: two replicas, no HAProxy; a roadmap built on
  A is loaded (not rebuilt) by B, its status is the same on both, a delete on A is a 404 on
  B within 1 s.
* ``test_database_outage``: PostgreSQL stopped abruptly: 503 problem+json with Retry-After,
  /readyz 503, /healthz 200; started again: the same replica serves again.

Several checks rely on the cluster coordination (single-flight builds across replicas,
NOTIFY invalidation, shared build status, 503 on an unreachable database).
"""

from __future__ import annotations

import itertools
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import httpx
import pytest

from tests.postgres_cluster import PostgresCluster
from tests.service.conftest import PROBLEM_MEDIA_TYPE, field_body, plan_body
from tests.service.replicas import Cluster, build_count
from tests.service.servers import wait_for

pytestmark = pytest.mark.slow

#: Roadmap sizes the load asks for: small, so that a build takes a few tens of ms.
SAMPLES = (300, 400)
CLIENTS = 4

#: Builds one replica runs at once (heavy pool threads + background build threads, at
#: their defaults): the most its counter can miss between its last reading and a SIGKILL.
VICTIM_CONCURRENT_BUILDS = 4
LOAD_SECONDS = 24.0
MAX_ACTIONS = 400  # per client thread, a bound beside the time
KILL_AT = 7.0  # seconds into the load
DOWN_FOR = 3.0  # seconds between the SIGKILL and the restart
VICTIM = "r0"
#: Failures tolerated around the kill: from a second before it to 5 s after HAProxy sees the
#: restarted replica up again.
WINDOW_BEFORE, WINDOW_AFTER = 1.0, 5.0
RETRYABLE = (502, 503, 504)
#: The issue's deadline: a DELETE acknowledged on one replica is a 404 on all within 1 s.
DELETE_DEADLINE = 1.0
TIMEOUT = httpx.Timeout(30.0, connect=5.0)
#: Idle connections are dropped before HAProxy's 10 s keep-alive timeout closes them, so a
#: request never races HAProxy's close of the connection it reuses.
LIMITS = httpx.Limits(keepalive_expiry=5.0)

REPLICA_ENV = {"CROWDPATH_DEFAULT_SAMPLES": str(SAMPLES[0]),
               "CROWDPATH_DATABASE_WAIT_SECONDS": "3",
               "CROWDPATH_LOG_LEVEL": "warning"}


@pytest.fixture
def cluster3(postgres_url, tmp_path):
    cluster = Cluster(postgres_url, 3, tmp_path / "cluster", env=REPLICA_ENV)
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.close()


@pytest.fixture
def cluster2(postgres_url, tmp_path):
    cluster = Cluster(postgres_url, 2, tmp_path / "cluster", env=REPLICA_ENV, haproxy=False)
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.close()


def point(rng: random.Random) -> list[float]:
    return [round(rng.uniform(1.0, 9.0), 3), round(rng.uniform(1.0, 9.0), 3)]


def grids_of(body: dict) -> dict:
    """What a field read with include=grids must give back of an upload body."""
    return {k: body[k] for k in ("bounds", "density", "velocity_x", "velocity_y",
                                 "variance")}


# -- the mixed load ---------------------------------------------------------------------------
@dataclass
class Outcome:
    at: float  # monotonic time the answer (or the error) came
    kind: str
    status: int | None  # None: transport error
    via: str  # "haproxy" or a replica name
    detail: str = ""


@dataclass
class LoadState:
    """What the client threads saw, under one lock."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    outcomes: list[Outcome] = field(default_factory=list)
    acked: dict[str, dict] = field(default_factory=dict)  # field id -> body (never deleted)
    keys: set[tuple[str, int]] = field(default_factory=set)  # (field, samples) requested
    deleted_built: set[tuple[str, int]] = field(default_factory=set)  # planned, then deleted
    deleted_unsure: set[tuple[str, int]] = field(default_factory=set)  # never answered 2xx
    plans: list[tuple[str, dict]] = field(default_factory=list)  # for warm repeats
    delete_checks: list[dict] = field(default_factory=list)
    down: set[str] = field(default_factory=set)  # replicas killed (not yet back)
    kill_at: float | None = None
    ready_at: float | None = None
    victim_builds_before_kill: float = 0.0

    def record(self, *args, **kwargs) -> None:
        with self.lock:
            self.outcomes.append(Outcome(time.monotonic(), *args, **kwargs))


def send(state: LoadState, client: httpx.Client, via: str, kind: str, method: str, url: str,
         **kwargs) -> httpx.Response | None:
    """One request, its outcome recorded; None on a transport error."""
    try:
        r = client.request(method, url, **kwargs)
    except httpx.HTTPError as exc:
        state.record(kind, None, via, f"{type(exc).__name__}: {exc}")
        return None
    state.record(kind, r.status_code, via, r.text[:300] if r.status_code >= 400 else "")
    return r


def with_retries(state, client, via, kind, method, url, attempts=6, **kwargs):
    """A request sent again after a retryable answer (as a client following Retry-After
    would, but at most ``attempts`` times and 0.5 s apart)."""
    r = None
    for _ in range(attempts):
        r = send(state, client, via, kind, method, url, **kwargs)
        if r is not None and r.status_code not in RETRYABLE:
            return r
        time.sleep(0.5)
    return r


def live_replicas(cluster: Cluster, state: LoadState) -> dict[str, str]:
    with state.lock:
        down = set(state.down)
    return {n: s.url for n, s in cluster.replicas.items() if n not in down and s.proc}


def client_thread(index: int, cluster: Cluster, state: LoadState, deadline: float,
                  serial: itertools.count, errors: list) -> None:
    rng = random.Random(1000 + index)
    try:
        with httpx.Client(base_url=cluster.url, timeout=TIMEOUT, limits=LIMITS) as lb, \
                httpx.Client(timeout=TIMEOUT, limits=LIMITS) as direct:
            for _ in range(MAX_ACTIONS):
                if time.monotonic() > deadline:
                    return
                with state.lock:
                    fields, plans = list(state.acked), list(state.plans)
                action = "upload" if not fields else rng.choices(
                    ["upload", "cold", "warm", "matrix", "scatter", "delete"],
                    [15, 30, 25, 10, 8, 7])[0]
                if action == "warm" and not plans:
                    action = "cold"
                run_action(action, rng, lb, direct, cluster, state, fields, plans, serial)
    except BaseException as exc:  # reported by the test, not lost in the thread
        errors.append(exc)


def new_field(serial: itertools.count) -> dict:
    n = next(serial)
    return field_body(("blob", "vortex", "uniform")[n % 3], scale=1.0 + n / 1000.0,
                      name=f"replica load {n}")


def upload(state, lb, serial) -> tuple[str, dict] | None:
    body = new_field(serial)
    r = with_retries(state, lb, "haproxy", "upload", "POST", "/v1/fields", json=body)
    if r is not None and r.status_code in (200, 201):
        return r.json()["id"], body
    return None


def run_action(action, rng, lb, direct, cluster, state, fields, plans, serial) -> None:
    if action == "upload":
        got = upload(state, lb, serial)
        if got:
            with state.lock:
                state.acked[got[0]] = got[1]
    elif action == "cold":
        fid, samples = rng.choice(fields), rng.choice(SAMPLES)
        body = plan_body(point(rng), point(rng), samples)
        with state.lock:
            state.keys.add((fid, samples))
        r = send(state, lb, "haproxy", "cold plan", "POST", f"/v1/fields/{fid}/plan", json=body)
        if r is not None and r.status_code == 200:
            with state.lock:
                state.plans.append((fid, body))
    elif action == "warm":
        fid, body = rng.choice(plans)
        send(state, lb, "haproxy", "warm plan", "POST", f"/v1/fields/{fid}/plan", json=body)
    elif action == "matrix":
        fid, samples = rng.choice(fields), rng.choice(SAMPLES)
        body = {"starts": [point(rng), point(rng)], "goals": [point(rng), point(rng)],
                "roadmap": {"samples": samples}}
        with state.lock:
            state.keys.add((fid, samples))
        send(state, lb, "haproxy", "matrix", "POST", f"/v1/fields/{fid}/matrix", json=body)
    elif action == "scatter":
        # The same new roadmap asked of every live replica at once: single-flight must
        # build it once in the cluster.
        got = upload(state, lb, serial)
        if not got:
            return
        fid, fbody = got
        samples = rng.choice(SAMPLES)
        body = plan_body(point(rng), point(rng), samples)
        with state.lock:
            state.acked[fid] = fbody
            state.keys.add((fid, samples))
        threads = [threading.Thread(target=send, args=(
            state, direct, name, "scatter plan", "POST", f"{url}/v1/fields/{fid}/plan"),
            kwargs={"json": body}) for name, url in live_replicas(cluster, state).items()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    elif action == "delete":
        delete_sequence(rng, lb, direct, cluster, state, serial)


def delete_sequence(rng, lb, direct, cluster, state, serial) -> None:
    """Upload a field, plan on it on every live replica (so each has it cached), DELETE it
    through HAProxy, then ask every live replica directly until all answer 404."""
    got = upload(state, lb, serial)
    if not got:
        return
    fid, _ = got
    samples = rng.choice(SAMPLES)
    body = plan_body(point(rng), point(rng), samples)
    planned = False
    for name, url in live_replicas(cluster, state).items():
        r = send(state, direct, name, "plan before delete", "POST",
                 f"{url}/v1/fields/{fid}/plan", json=body)
        planned |= r is not None and r.status_code == 200
    with state.lock:
        (state.deleted_built if planned else state.deleted_unsure).add((fid, samples))
    r = with_retries(state, lb, "haproxy", "delete", "DELETE", f"/v1/fields/{fid}")
    # 404: HAProxy sent the DELETE again after the first answer was lost, and it was done.
    if r is None or r.status_code not in (204, 404):
        return
    acked = time.monotonic()
    pending = {name: url for name, url in live_replicas(cluster, state).items()}
    last: dict[str, tuple] = {}
    while pending:
        for name, url in list(pending.items()):
            try:
                got_field = direct.get(f"{url}/v1/fields/{fid}").status_code
                got_plan = direct.post(f"{url}/v1/fields/{fid}/plan", json=body).status_code
            except httpx.HTTPError as exc:  # the replica was just killed: not its fault
                got_field = got_plan = type(exc).__name__
                if name in live_replicas(cluster, state):
                    last[name] = (got_field, got_plan)
                    continue
                pending.pop(name)
                continue
            last[name] = (got_field, got_plan)
            if got_field == 404 and got_plan == 404:
                pending.pop(name)
        if time.monotonic() - acked > DELETE_DEADLINE:
            break
        time.sleep(0.02)
    with state.lock:
        state.delete_checks.append({"field": fid, "late": {n: last.get(n) for n in pending},
                                    "seconds": time.monotonic() - acked})


def kill_and_restart(cluster: Cluster, state: LoadState, started: float,
                     errors: list) -> None:
    try:
        time.sleep(max(0.0, started + KILL_AT - time.monotonic()))
        victim = cluster.replicas[VICTIM]
        with state.lock:
            state.down.add(VICTIM)
        # Read just before the kill: what it built until now is counted from here, since
        # its metrics die with it.
        state.victim_builds_before_kill = build_count(victim.url)
        state.kill_at = time.monotonic()
        cluster.kill(VICTIM)
        time.sleep(DOWN_FOR)
        cluster.restart(VICTIM)
        cluster.haproxy.wait_up([VICTIM], seconds=30)
        state.ready_at = time.monotonic()
        with state.lock:
            state.down.discard(VICTIM)
    except BaseException as exc:
        errors.append(exc)


def test_mixed_load_with_a_replica_killed(cluster3):
    cluster = cluster3
    state = LoadState()
    serial = itertools.count()
    errors: list[BaseException] = []
    started = time.monotonic()
    deadline = started + LOAD_SECONDS
    threads = [threading.Thread(target=client_thread,
                                args=(i, cluster, state, deadline, serial, errors))
               for i in range(CLIENTS)]
    threads.append(threading.Thread(target=kill_and_restart,
                                    args=(cluster, state, started, errors)))
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=LOAD_SECONDS + 120)
    assert not any(t.is_alive() for t in threads), "a load thread did not finish"
    assert not errors, (errors, cluster.logs())
    assert state.kill_at is not None and state.ready_at is not None
    window = (state.kill_at - WINDOW_BEFORE, state.ready_at + WINDOW_AFTER)

    with httpx.Client(base_url=cluster.url, timeout=TIMEOUT) as lb:
        # Every roadmap requested is asked for once more (so each was built at least once:
        # a request lost with the killed replica may have left it unbuilt).
        for fid, samples in sorted(state.keys):
            r = send(state, lb, "haproxy", "settle plan", "POST", f"/v1/fields/{fid}/plan",
                     json=plan_body((1.0, 1.0), (9.0, 9.0), samples))
            assert r is not None and r.status_code == 200, (fid, samples, r and r.text)
        # Every acknowledged upload reads back exactly as sent.
        for fid, body in state.acked.items():
            r = lb.get(f"/v1/fields/{fid}", params={"include": "grids"})
            assert r.status_code == 200, (fid, r.status_code, r.text[:300])
            got = r.json()
            assert grids_of(got) == grids_of(body), f"field {fid} differs from its upload"
            assert got["name"] == body["name"] and not got["obstacles"], got["name"]

    counts = Counter()
    bad, cut, in_window = [], [], Counter()
    for o in state.outcomes:
        counts[(o.kind, o.status)] += 1
        inside = window[0] <= o.at <= window[1]
        if o.status is not None and o.status < 400:
            continue
        if o.status in RETRYABLE and inside:
            in_window[(o.kind, o.status)] += 1
        elif o.status is None and o.via == VICTIM and inside:
            in_window[(o.kind, "refused: replica killed")] += 1  # direct to the dead one
        elif o.status is None and abs(o.at - state.kill_at) <= 1.0:
            # In flight on the killed replica with its answer already begun: HAProxy has
            # forwarded the headers and can neither retry nor turn it into a 502. The
            # client sees a cut answer (a retryable transport error); at most one per client.
            in_window[(o.kind, "answer cut by the kill")] += 1
            cut.append(o)
        else:
            bad.append(o)
    print(f"\n{len(state.outcomes)} requests; kill at "
          f"{state.kill_at - started:.1f} s, back up at {state.ready_at - started:.1f} s")
    print("answers:", dict(sorted(counts.items(), key=str)))
    print("failures inside the kill window:", dict(in_window) or "none")
    slowest = max([c["seconds"] for c in state.delete_checks if not c["late"]] or [0.0])
    print("delete checks:", len(state.delete_checks), f"slowest {slowest:.3f} s")
    # Every check is made and reported together, so that one failure does not hide another.
    problems: list = []
    if any(o.status == 500 for o in state.outcomes):
        problems.append("a 500 was answered")
    if len(cut) > CLIENTS:
        problems.append(("more answers cut at the kill than requests could be in flight",
                         [(round(o.at - started, 2), o.kind, o.detail) for o in cut]))
    if bad:
        problems.append(("failures outside the kill window or not retryable",
                         [(round(o.at - started, 2), o.kind, o.status, o.via, o.detail)
                          for o in bad[:20]],
                         (round(window[0] - started, 2), round(window[1] - started, 2))))

    late = [c for c in state.delete_checks if c["late"]]
    if not state.delete_checks:
        problems.append("the load did no delete")
    if late:
        problems.append((f"{len(late)} of {len(state.delete_checks)} deleted fields were still "
                         f"served after {DELETE_DEADLINE} s (replica: (GET, plan))", late[:5]))

    # Builds in the whole cluster: the live replicas' counters now, plus what the killed
    # replica had built before the kill (its counter died with it). Every (field, roadmap)
    # requested is built exactly once (single-flight across replicas; later requests load
    # it from the store) -- except that the one build the killed replica may have been
    # running at the kill is redone by another replica, so one extra build is allowed. The
    # killed replica's counter is read just before the kill: a build it finished in between
    # is done (its roadmap is stored and loaded by the settle plans above) but uncounted, so
    # the count may fall short by as many builds as it can run at once.
    live = {name: build_count(s.url) for name, s in cluster.replicas.items()}
    total = sum(live.values()) + state.victim_builds_before_kill
    expected = len(state.keys) + len(state.deleted_built)
    print(f"builds: {live} + {state.victim_builds_before_kill:g} by {VICTIM} before the "
          f"kill = {total:g}; distinct roadmaps requested: {expected} "
          f"(+ {len(state.deleted_unsure)} on deleted fields never answered); "
          f"lost with the killed replica and redone: {total - expected:g}")
    if not expected - VICTIM_CONCURRENT_BUILDS <= total <= \
            expected + len(state.deleted_unsure) + 1:
        problems.append((f"{total:g} roadmap builds in the cluster for {expected} distinct "
                         "roadmaps requested", live, state.victim_builds_before_kill))
    assert not problems, (problems, cluster.logs())


# -- two replicas, directly ---------------------------------------------------------------
def test_a_replica_loads_what_another_built(cluster2):
    a, b = cluster2.replicas["r0"].url, cluster2.replicas["r1"].url
    with httpx.Client(timeout=TIMEOUT) as http:
        r = http.post(f"{a}/v1/fields", json=field_body("vortex", name="shared"))
        assert r.status_code == 201, r.text
        fid = r.json()["id"]
        r = http.post(f"{a}/v1/fields/{fid}/plan", json=plan_body((1, 1), (9, 9), 400))
        assert r.status_code == 200, r.text
        assert build_count(a) == 1
        r = http.post(f"{b}/v1/fields/{fid}/plan", json=plan_body((2, 8), (8, 2), 400))
        assert r.status_code == 200, r.text
        assert build_count(b) == 0, "replica B rebuilt a roadmap A had stored"

        # The roadmap's status is the same on both.
        listed = http.get(f"{a}/v1/fields/{fid}/roadmaps").json()
        assert len(listed) == 1, listed
        href = listed[0]["href"]
        on_a, on_b = http.get(a + href).json(), http.get(b + href).json()
        keys = ("id", "status", "vertices", "edges", "params")
        assert {k: on_a[k] for k in keys} == {k: on_b[k] for k in keys}, (on_a, on_b)

        # A build in progress on A is visible from B (queued or building, not 404), and B
        # sees it ready when A does.
        r = http.post(f"{a}/v1/fields/{fid}/roadmaps", json={"samples": 2500, "seed": 7})
        assert r.status_code == 202, r.text
        href = r.json()["href"]
        seen = http.get(b + href)
        assert seen.status_code == 200, (seen.status_code, seen.text)
        assert seen.json()["status"] in ("queued", "building", "ready"), seen.json()

        def both_ready():
            sa, sb = http.get(a + href).json(), http.get(b + href).json()
            return (sa, sb) if sa["status"] == sb["status"] == "ready" else None
        sa, sb = wait_for(both_ready, 60, interval=0.1, what="the build to be ready on both")
        assert {k: sa[k] for k in keys} == {k: sb[k] for k in keys}, (sa, sb)
        assert build_count(b) == 0

        # Deleted on A: a 404 on B (which has the field and its planner cached) within 1 s.
        assert http.delete(f"{a}/v1/fields/{fid}").status_code == 204
        acked = time.monotonic()
        answers = None
        while time.monotonic() - acked <= DELETE_DEADLINE:
            answers = (http.get(f"{b}/v1/fields/{fid}").status_code,
                       http.post(f"{b}/v1/fields/{fid}/plan",
                                 json=plan_body((2, 8), (8, 2), 400)).status_code,
                       http.get(b + href).status_code)
            if answers == (404, 404, 404):
                break
            time.sleep(0.02)
        assert answers == (404, 404, 404), f"B after {DELETE_DEADLINE} s: {answers}"


# -- the database goes away -----------------------------------------------------------------
def assert_unavailable(r: httpx.Response) -> None:
    assert r.status_code == 503, (r.request.method, r.request.url, r.status_code, r.text)
    assert r.headers["content-type"].split(";")[0] == PROBLEM_MEDIA_TYPE, r.headers
    assert int(r.headers["retry-after"]) > 0, r.headers
    body = r.json()
    assert body["status"] == 503 and body["code"], body


def test_database_outage(tmp_path):
    pg = PostgresCluster()
    cluster = None
    try:
        pg.start()
        pg.wait_ready()
        env = dict(REPLICA_ENV, CROWDPATH_DATABASE_WAIT_SECONDS="1")
        cluster = Cluster(pg.url, 1, tmp_path / "cluster", env=env,
                          haproxy=False).start()
        url = cluster.replicas["r0"].url
        with httpx.Client(base_url=url, timeout=TIMEOUT) as http:
            fid = http.post("/v1/fields", json=field_body("blob", name="before")).json()["id"]
            assert http.post(f"/v1/fields/{fid}/plan", json=plan_body()).status_code == 200

            pg.stop("immediate")
            assert_unavailable(http.get(f"/v1/fields/{fid}"))
            assert_unavailable(http.get("/v1/fields"))
            assert_unavailable(http.post("/v1/fields", json=field_body("uniform")))
            assert_unavailable(http.post(f"/v1/fields/{fid}/plan",
                                         json=plan_body(samples=350)))  # a new roadmap
            ready = http.get("/readyz")
            assert ready.status_code == 503, ready.text
            assert http.get("/healthz").status_code == 200

            pg.start()
            pg.wait_ready()

            def serving():
                r = http.get(f"/v1/fields/{fid}")
                return r if r.status_code == 200 else None
            wait_for(serving, 20, interval=0.2, what="the replica to read the store again")
            assert http.get("/readyz").status_code == 200
            r = http.post("/v1/fields", json=field_body("uniform", name="after"))
            assert r.status_code == 201, r.text
            r = http.post(f"/v1/fields/{fid}/plan", json=plan_body(samples=350))
            assert r.status_code == 200, r.text
            assert cluster.replicas["r0"].proc.poll() is None, "the replica was restarted"
    finally:
        if cluster is not None:
            cluster.close()
        pg.destroy()
