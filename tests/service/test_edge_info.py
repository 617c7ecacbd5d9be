"""Information at the edges, through HTTP: who may read /metrics, what /readyz tells, docs
that load nothing from elsewhere, listing cursors, trailing-slash redirects, cross-site
writes in open mode, trusted hosts, and the headers every answer carries."""

from __future__ import annotations

import base64
import json
import logging
import re

import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st

from service.auth import key_digest
from tests.service.conftest import assert_problem, field_body, listed_ids, upload

KEYS = {"alpha-rw": ("alpha", "read-write"), "alpha-ro": ("alpha", "read"),
        "scraper": ("ops", "metrics")}
GRANTS = {key_digest(k): {"tenant": t, "role": r} for k, (t, r) in KEYS.items()}

CROSS_SITE = "https://elsewhere.example"


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture
def secured(make_client):
    return make_client(api_keys=GRANTS)


def cursor(value) -> str:
    """A cursor as encode_cursor writes one, around any JSON value."""
    return base64.urlsafe_b64encode(json.dumps(value).encode()).decode().rstrip("=")


# -- /metrics -------------------------------------------------------------------------------
def test_metrics_need_a_metrics_key_when_keys_are_configured(secured):
    assert_problem(secured.get("/metrics"), 401, "unauthorized")
    for tenant_key in ("alpha-rw", "alpha-ro"):  # they count every tenant: no tenant reads them
        assert_problem(secured.get("/metrics", headers=auth(tenant_key)), 403, "forbidden")
    r = secured.get("/metrics", headers=auth("scraper"))
    assert r.status_code == 200 and "crowdpath_request_seconds" in r.text


def test_a_metrics_key_reads_no_tenant_data(secured):
    assert_problem(secured.get("/v1/fields", headers=auth("scraper")), 403, "forbidden")
    assert_problem(secured.post("/v1/fields", json=field_body(), headers=auth("scraper")), 403,
                   "forbidden")


def test_metrics_stay_open_in_open_mode(client):
    assert client.get("/metrics").status_code == 200


# -- /readyz --------------------------------------------------------------------------------
def test_readyz_logs_the_store_error_and_answers_a_generic_reason(client, monkeypatch, caplog):
    secret = "connection to db.internal:5432 failed for user crowdpath password=hunter2"

    def broken() -> None:
        raise RuntimeError(secret)

    monkeypatch.setattr(client.app.state.runtime.store, "ping", broken)
    with caplog.at_level(logging.WARNING, logger="crowdpath"):
        r = client.get("/readyz")
    body = assert_problem(r, 503, "not_ready")
    assert "hunter2" not in r.text and "db.internal" not in r.text
    assert "log" in body["detail"]
    assert secret in caplog.text


# -- /docs ----------------------------------------------------------------------------------
@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_every_asset_from_the_service(client, page):
    r = client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    urls = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", r.text)
    urls += re.findall(r"""url:\s*['"]([^'"]+)['"]""", r.text)
    assert urls, r.text
    for url in urls:
        assert url.startswith("/") and not url.startswith("//"), url  # nothing off-site
        asset = client.get(url)
        assert asset.status_code == 200 and asset.content, url
    assert "googleapis" not in r.text and "cdn" not in r.text.lower()


# -- listing cursors ---------------------------------------------------------------------------
def test_the_issue_s_lone_surrogate_cursor_is_a_422_naming_after(client):
    r = client.get("/v1/fields", params={"after": "WzEsICJcdWQ4MDAiXQ"})
    body = assert_problem(r, 422, "validation_error", "/after")
    assert "after" in body["detail"]


#: Any text, lone surrogates included (the issue's 500; st.text leaves them out by default).
TEXT = st.text(max_size=40) | st.text(st.characters(categories=["Cs", "Ll", "Nd"]),
                                      max_size=8)

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | TEXT,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                 max_size=3), max_leaves=6)


def test_every_malformed_cursor_is_a_422_naming_after(client):
    """Whatever the cursor (any text, or any JSON value in a cursor's wrapping), the listing
    answers a page or a 422 pointing at ``after``, never a 5xx."""
    upload(client, field_body())

    def check(after: str) -> None:
        r = client.get("/v1/fields", params={"after": after})
        if r.status_code != 200:
            assert_problem(r, 422, pointer="/after")

    @hypothesis_settings(max_examples=150, deadline=None,
                         suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.one_of(st.text(max_size=120), JSON_VALUES.map(cursor),
                     st.tuples(st.floats() | st.integers(), TEXT).map(
                         lambda pair: cursor(list(pair)))))
    def any_cursor(after: str) -> None:
        check(after)

    any_cursor()


def test_next_cursors_still_page_through_every_field(client):
    ids = {upload(client, field_body(scale=1 + i / 10)) for i in range(6)}  # pages of 4
    assert set(listed_ids(client)) == ids


# -- trailing-slash redirects ----------------------------------------------------------------
def test_a_trailing_slash_redirect_is_relative_whatever_the_host(client):
    r = client.get("/v1/fields/?limit=2", headers={"host": "attacker.example"},
                   follow_redirects=False)
    assert r.status_code == 307
    assert r.headers["location"] == "/v1/fields?limit=2"


def test_no_redirect_without_a_valid_key(secured):
    r = secured.get("/v1/fields/", headers={"host": "attacker.example"},
                    follow_redirects=False)
    assert_problem(r, 401, "unauthorized")
    assert "location" not in r.headers
    r = secured.get("/v1/fields/", headers=auth("alpha-ro"), follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/v1/fields"


@pytest.mark.parametrize("path", ["//attacker.example/", "/nowhere/", "/v1/fields//"])
def test_paths_that_lead_nowhere_are_not_redirected(client, path):
    r = client.get(path, follow_redirects=False)
    assert r.status_code == 404 and "location" not in r.headers


# -- cross-site writes in open mode -----------------------------------------------------------
def test_a_cross_site_text_plain_post_creates_no_field(client):
    """The issue's attack: a page elsewhere POSTs the JSON as text/plain (no preflight)."""
    r = client.post("/v1/fields", content=json.dumps(field_body()),
                    headers={"content-type": "text/plain", "origin": CROSS_SITE})
    assert_problem(r, 403, "cross_site_request")
    r = client.post("/v1/fields", content=json.dumps(field_body()),
                    headers={"content-type": "text/plain", "sec-fetch-site": "cross-site"})
    assert_problem(r, 403, "cross_site_request")
    r = client.post("/v1/fields", json=field_body(), headers={"origin": "null"})
    assert_problem(r, 403, "cross_site_request")
    assert listed_ids(client) == []


def test_same_origin_and_non_browser_writes_pass(client):
    assert client.post("/v1/fields", json=field_body(),
                       headers={"origin": "http://testserver"}).status_code == 201
    assert client.post("/v1/fields", json=field_body(scale=2)).status_code == 201  # no Origin
    assert client.post("/v1/fields", json=field_body(scale=3),
                       headers={"sec-fetch-site": "same-origin"}).status_code == 201
    assert client.get("/v1/fields", headers={"origin": CROSS_SITE}).status_code == 200  # reads


def test_with_keys_the_key_is_the_proof_of_intent(secured):
    r = secured.post("/v1/fields", json=field_body(), headers={**auth("alpha-rw"),
                                                               "origin": CROSS_SITE})
    assert r.status_code == 201


# -- trusted hosts ----------------------------------------------------------------------------
def test_any_host_is_answered_by_default(client):
    assert client.get("/v1/fields", headers={"host": "anything.example"}).status_code == 200


def test_trusted_hosts_refuse_other_hosts_but_not_probes(make_client):
    client = make_client(trusted_hosts="api.example.com, *.crowdpath.test")
    for host in ("api.example.com", "API.example.com:8443", "eu.crowdpath.test"):
        assert client.get("/v1/fields", headers={"host": host}).status_code == 200, host
    for host in ("attacker.example", "api.example.com.attacker.example", "crowdpath.test"):
        assert_problem(client.get("/v1/fields", headers={"host": host}), 400, "untrusted_host")
    for probe in ("/healthz", "/readyz"):
        assert client.get(probe, headers={"host": "10.0.0.7:8000"}).status_code == 200


# -- headers on every answer -------------------------------------------------------------------
def answers(client, headers: dict[str, str]):
    """One answer of each kind: 200, 201, 307, 401/403, 404, 413, 422, docs, metrics."""
    yield client.get("/v1/fields", headers=headers)
    yield client.post("/v1/fields", json=field_body(), headers=headers)
    yield client.get("/v1/fields/", headers=headers, follow_redirects=False)
    yield client.get("/v1/fields/none", headers=headers)
    yield client.post("/v1/fields", content=b"x" * 500_000, headers=headers)
    yield client.get("/v1/fields", params={"after": "!"}, headers=headers)
    yield client.get("/v1/fields")  # no key
    yield client.get("/docs")
    yield client.get("/healthz")
    yield client.get("/metrics", headers=headers)


def test_every_open_answer_is_nosniff_and_revalidated(client):
    for r in answers(client, {}):
        assert r.headers["x-content-type-options"] == "nosniff", r.request.url
        assert r.headers["cache-control"] == "no-cache", r.request.url


def test_every_authenticated_answer_is_private_and_varies_by_key(secured):
    for r in answers(secured, auth("alpha-rw")):
        assert r.headers["x-content-type-options"] == "nosniff", r.request.url
        assert r.headers["cache-control"] == "private, no-store", r.request.url
        assert "authorization" in r.headers["vary"].lower(), r.request.url


def test_docs_assets_may_be_cached(client):
    html = client.get("/docs").text
    script = re.search(r'src="([^"]+\.js)"', html).group(1)
    r = client.get(script)
    assert r.headers["x-content-type-options"] == "nosniff"
    assert "max-age" in r.headers["cache-control"]
