"""API keys, tenants and roles: isolation across every field route, no leaks."""

from __future__ import annotations

import logging

import pytest

from service.auth import key_digest
from tests.service.conftest import assert_problem, field_body

KEYS = {"alpha-rw": ("alpha", "read-write"), "alpha-ro": ("alpha", "read"),
        "beta-rw": ("beta", "read-write")}
GRANTS = {key_digest(k): {"tenant": t, "role": r} for k, (t, r) in KEYS.items()}
PLAN = {"start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 300}}


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture
def secured(make_client):
    return make_client(api_keys=GRANTS)


@pytest.fixture
def alpha_field(secured) -> str:
    r = secured.post("/v1/fields", json=field_body("blob"), headers=auth("alpha-rw"))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_missing_or_wrong_keys_are_401_with_a_challenge(secured):
    for headers in ({}, {"Authorization": "Basic abc"}, auth("nope"), {"Authorization":
                                                                          "Bearer "}):
        r = secured.get("/v1/fields", headers=headers)
        p = assert_problem(r, 401, "unauthorized")
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert "Bearer" in p["detail"] or "not valid" in p["detail"]
    assert secured.get("/healthz").status_code == 200  # operations stay open


def test_read_only_keys_read_and_plan_but_cannot_write(secured, alpha_field):
    ro = auth("alpha-ro")
    assert secured.get(f"/v1/fields/{alpha_field}", headers=ro).status_code == 200
    assert secured.post(f"/v1/fields/{alpha_field}/plan", json=PLAN, headers=ro).status_code \
        == 200
    assert_problem(secured.post("/v1/fields", json=field_body("vortex"), headers=ro), 403,
                   "forbidden")
    assert_problem(secured.delete(f"/v1/fields/{alpha_field}", headers=ro), 403, "forbidden")
    assert_problem(secured.post("/v1/fields:estimate", headers=ro, json={
        "tracks": [{"id": 1, "t": [0, 1], "x": [1, 2], "y": [1, 1]}]}), 403, "forbidden")


ROUTES = [
    ("GET", "/v1/fields/{id}", None),
    ("GET", "/v1/fields/{id}?include=grids", None),
    ("DELETE", "/v1/fields/{id}", None),
    ("POST", "/v1/fields/{id}/plan", PLAN),
    ("POST", "/v1/fields/{id}/plans", {"pairs": [{"start": [1, 1], "goal": [9, 9]}],
                                       "roadmap": {"samples": 300}}),
    ("POST", "/v1/fields/{id}/matrix", {"starts": [[1, 1]], "goals": [[9, 9]],
                                        "roadmap": {"samples": 300}}),
    ("POST", "/v1/fields/{id}/tree", {"root": [1, 1], "roadmap": {"samples": 300}}),
    ("POST", "/v1/fields/{id}/invasiveness", {"points": [[1, 1]]}),
    ("POST", "/v1/fields/{id}/roadmaps", {"samples": 300}),
    ("GET", "/v1/fields/{id}/roadmaps", None),
    ("GET", "/v1/fields/{id}/roadmaps/0123456789abcdef01234567", None),
    ("GET", "/v1/fields/{id}/render.png", None),
]


@pytest.mark.parametrize("method, path, body", ROUTES)
def test_another_tenant_gets_404_on_every_route(secured, alpha_field, method, path, body):
    url = path.replace("{id}", alpha_field)
    r = secured.request(method, url, json=body, headers=auth("beta-rw"))
    p = assert_problem(r, 404, "not_found")
    assert alpha_field in p["detail"] or "roadmap" in p["detail"]
    # ... and the owner still has it, untouched.
    assert secured.get(f"/v1/fields/{alpha_field}", headers=auth("alpha-ro")).status_code == 200


def test_listings_and_identical_uploads_do_not_leak(secured, alpha_field):
    assert secured.get("/v1/fields", headers=auth("beta-rw")).json()["items"] == []
    # Beta uploading the same content is a first upload for beta: 201, not 200.
    r = secured.post("/v1/fields", json=field_body("blob"), headers=auth("beta-rw"))
    assert r.status_code == 201 and r.json()["id"] == alpha_field
    assert secured.delete(f"/v1/fields/{alpha_field}", headers=auth("beta-rw")).status_code \
        == 204
    assert secured.get(f"/v1/fields/{alpha_field}", headers=auth("alpha-rw")).status_code == 200
    listed = secured.get("/v1/fields", headers=auth("alpha-ro")).json()["items"]
    assert [i["id"] for i in listed] == [alpha_field]


def test_caches_are_per_tenant(secured, alpha_field):
    """A tenant's warm plan must not make another tenant's identical plan warm."""
    secured.post(f"/v1/fields/{alpha_field}/plan", json=PLAN, headers=auth("alpha-rw"))
    secured.post("/v1/fields", json=field_body("blob"), headers=auth("beta-rw"))
    trees = secured.app.state.runtime.cache.trees
    before = trees.stats().misses
    secured.post(f"/v1/fields/{alpha_field}/plan", json=PLAN, headers=auth("beta-rw"))
    assert trees.stats().misses > before  # beta grew its own trees


def test_a_tenant_view_is_made_once_and_past_the_bound_made_per_call(secured, monkeypatch):
    """Views are reused per tenant, each bound to its own tenant's store and pool lane; past
    CACHED_VIEWS tenants a view is still right, only not kept."""
    import service.runtime

    runtime = secured.app.state.runtime
    alpha, beta = runtime.view("alpha"), runtime.view("beta")
    assert runtime.view("alpha") is alpha and alpha is not beta
    for view, tenant in ((alpha, "alpha"), (beta, "beta")):
        assert view.tenant == view.store.tenant == view.heavy.tenant == tenant
        assert view.cache is runtime.cache  # shared, keyed by tenant
    monkeypatch.setattr(service.runtime, "CACHED_VIEWS", 2)
    gamma = runtime.view("gamma")
    assert gamma.tenant == gamma.store.tenant == "gamma"
    assert runtime.view("gamma") is not gamma
    assert runtime.view("alpha") is alpha


def test_open_mode_warns_and_require_auth_refuses(make_client, make_settings, caplog):
    with caplog.at_level(logging.WARNING, logger="crowdpath"):
        client = make_client()
        assert client.get("/v1/fields").status_code == 200
    assert any("OPEN" in r.getMessage() for r in caplog.records)
    with pytest.raises(ValueError, match="no CROWDPATH_API_KEYS"):
        make_settings(require_auth=True)
    with pytest.raises(ValueError, match="digests"):
        make_settings(api_keys={"plain-key": {"tenant": "a"}})


def test_keys_never_reach_the_logs(secured, caplog):
    with caplog.at_level(logging.DEBUG):
        secured.get("/v1/fields", headers=auth("alpha-rw"))
        secured.get("/v1/fields", headers=auth("wrong-key-xyz"))
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "alpha-rw" not in text and "wrong-key-xyz" not in text


def test_read_keys_cannot_fill_the_store_with_roadmaps(make_client):
    """Every plan with a new seed builds and persists a roadmap: the store keeps the field's
    most recently used ones only, and the build registry keeps a bounded number."""
    client = make_client(api_keys=GRANTS, max_roadmaps_per_field=8, max_finished_builds=5)
    r = client.post("/v1/fields", json=field_body("blob"), headers=auth("alpha-rw"))
    field_id = r.json()["id"]
    ro = auth("alpha-ro")
    plans = [dict(PLAN, roadmap={"samples": 300, "seed": seed}) for seed in range(20)]
    for body in plans:
        assert client.post(f"/v1/fields/{field_id}/plan", json=body, headers=ro).status_code \
            == 200
    assert client.app.state.runtime.flush(60)  # roadmaps are stored after the answers
    listed = client.get(f"/v1/fields/{field_id}/roadmaps", headers=ro).json()
    assert len(listed) == 8 and all(rm["status"] == "ready" for rm in listed)
    assert {rm["params"]["seed"] for rm in listed} == set(range(12, 20))  # the latest used
    assert len(client.app.state.runtime.roadmaps.records) <= 5
    # The field itself (an acknowledged upload) is never evicted, and a plan with an
    # evicted roadmap's parameters just builds it again.
    assert client.get(f"/v1/fields/{field_id}", headers=ro).status_code == 200
    assert client.post(f"/v1/fields/{field_id}/plan", json=plans[0], headers=ro).status_code \
        == 200


# -- authentication comes before the body ----------------------------------------------------
class BodyReads:
    """ASGI wrapper counting the body messages the application pulls from the client."""

    def __init__(self, app) -> None:
        self.app, self.messages = app, 0

    def __getattr__(self, name: str):  # TestClient users reach .state through .app
        return getattr(self.app, name)

    async def __call__(self, scope, receive, send) -> None:
        async def counting_receive():
            message = await receive()
            if message["type"] == "http.request":
                self.messages += 1
            return message

        await self.app(scope, counting_receive if scope["type"] == "http" else receive, send)


@pytest.fixture
def gated(make_settings):
    """A secured app behind :class:`BodyReads`, and the wrapper."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    reads = BodyReads(create_app(make_settings(api_keys=GRANTS)))
    with TestClient(reads, raise_server_exceptions=False) as client:
        yield client, reads


BODY_ROUTES = [("/v1/fields/abc/plan", PLAN), ("/v1/fields/abc/plans", {"pairs": [PLAN] * 3}),
               ("/v1/fields/abc/matrix", {"starts": [[1, 1]], "goals": [[9, 9]]}),
               ("/v1/fields/abc/tree", {"root": [1, 1]}),
               ("/v1/fields/abc/invasiveness", {"points": [[1, 1]]}),
               ("/v1/fields/abc/roadmaps", {"samples": 300}), ("/v1/fields", field_body()),
               ("/v1/fields:estimate", {"tracks": []})]


@pytest.mark.parametrize("path, body", BODY_ROUTES)
def test_a_body_without_a_key_is_refused_before_it_is_read(gated, path, body):
    client, reads = gated
    for headers in ({}, auth("nope")):
        r = client.post(path, json=body, headers=headers)
        assert_problem(r, 401, "unauthorized")
        assert r.headers["www-authenticate"].startswith("Bearer")
    assert reads.messages == 0, "the body was read before the key was checked"


@pytest.mark.parametrize("path", ["/v1/fields/abc/plans", "/v1/fields"])
def test_a_malformed_body_without_a_key_is_401_not_400(secured, path):
    r = secured.post(path, content=b"{not json", headers={"content-type": "application/json"})
    assert_problem(r, 401, "unauthorized")


def test_a_read_only_key_cannot_upload_and_its_body_is_not_read(gated):
    client, reads = gated
    r = client.post("/v1/fields", json=field_body(), headers=auth("alpha-ro"))
    assert_problem(r, 403, "forbidden")
    assert reads.messages == 0


def test_refusals_are_timed_under_their_route(secured):
    from tests.service.conftest import metric
    from prometheus_client import generate_latest  # /metrics itself needs a metrics key
    secured.post("/v1/fields/abc/plans", json={"pairs": [PLAN]})
    text = generate_latest(secured.app.state.runtime.metrics.registry).decode()
    assert metric(text, "crowdpath_request_seconds_count", route="/v1/fields/{field_id}/plans",
                  status="401") == 1


def test_route_memo_stays_bounded_and_keeps_checking_keys(secured, alpha_field, monkeypatch):
    import service.auth as auth_module
    monkeypatch.setattr(auth_module, "MATCH_MEMO_SIZE", 50)
    plan_path = f"/v1/fields/{alpha_field}/plan"
    for round_ in range(3):  # the same path, remembered or found again after a clear
        assert_problem(secured.post(plan_path, json=PLAN), 401, "unauthorized")
        assert_problem(secured.post(plan_path, json=PLAN, headers=auth("beta-rw")), 404,
                       "not_found")
        assert secured.post(plan_path, json=PLAN, headers=auth("alpha-ro")).status_code == 200
        for i in range(60):  # more distinct paths than the memo holds
            assert_problem(secured.get(f"/v1/fields/{round_}x{i}"), 401, "unauthorized")
    gate = secured.app.middleware_stack
    while not isinstance(gate, auth_module.AuthGate):
        gate = gate.app
    assert 0 < len(gate._memo) <= 50
