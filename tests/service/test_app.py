"""The application as a whole (service/app.py): FastAPI's native OpenTelemetry, and what
every 405 says."""

from __future__ import annotations

import re

import pytest
from opentelemetry import trace
from starlette.routing import Mount

from service.auth import key_digest
from service.fastapi_internals import route_list
from tests.service.conftest import assert_problem


class RecordingTracerProvider(trace.TracerProvider):
    """A configured global provider (neither the API's deferred one nor a no-op) that
    records the tracers asked of it."""

    def __init__(self) -> None:
        self.tracers: list[str] = []

    def get_tracer(self, instrumenting_module_name: str, *args, **kwargs) -> trace.Tracer:
        self.tracers.append(instrumenting_module_name)
        return trace.NoOpTracer()


@pytest.fixture
def provider(monkeypatch) -> RecordingTracerProvider:
    """A recording provider as the process's global one, for this test only."""
    recording = RecordingTracerProvider()
    monkeypatch.setattr(trace, "get_tracer_provider", lambda: recording)
    return recording


def test_requests_are_not_traced_unless_asked_for(make_client, provider) -> None:
    client = make_client()
    assert client.get("/healthz").status_code == 200
    assert provider.tracers == []


def test_opentelemetry_setting_traces_requests_through_the_global_provider(
        make_client, provider) -> None:
    client = make_client(opentelemetry=True)
    assert client.get("/healthz").status_code == 200
    assert provider.tracers, "a request was answered without asking the provider for a tracer"


# -- 405s: Allow names every method of the resource (issue 43, item 10) ------------------------
#: Methods the law probes: every standard one a client may send.
PROBED_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE")


def concrete_paths(app) -> list[str]:
    """A request path for every route (and mount) of the app: parameters filled in, a
    mount's path given a file name."""
    paths = []
    for route in route_list(app):
        path = re.sub(r"\{[^}]*\}", "x", route.path)
        if isinstance(route.route, Mount):  # its own app answers what lies under it
            path += "/x"
        if path not in paths:
            paths.append(path)
    return paths


@pytest.mark.parametrize("keyed", [False, True], ids=["open", "keyed"])
def test_every_405_lists_every_method_its_path_serves(make_client, keyed) -> None:
    """The law: for every route path of the app, each method it lacks answers 405 whose
    Allow is exactly the set of methods the app serves on that path (found by asking: a
    method is served when it answers anything but 405), HEAD and OPTIONS included as the
    app really answers them. Planning paths (direct routes) included."""
    grants = {key_digest("k"): {"tenant": "t", "role": "read-write"}} if keyed else {}
    client = make_client(api_keys=grants)
    paths = concrete_paths(client.app)
    assert "/v1/fields/x" in paths and "/v1/fields/x/roadmaps" in paths  # a direct route
    # With keys, a method no route of the path takes needs a key too (401 before the 405).
    headers = {"Authorization": "Bearer k"} if keyed else {}
    for path in paths:
        answers = {method: client.request(method, path, follow_redirects=False,
                                          headers=headers)
                   for method in PROBED_METHODS}
        served = {m for m, r in answers.items() if r.status_code != 405}
        refused = {m: r for m, r in answers.items() if r.status_code == 405}
        assert served and refused, (path, {m: r.status_code for m, r in answers.items()})
        for method, answer in refused.items():
            allow = {m.strip() for m in answer.headers.get("allow", "").split(",")}
            assert allow == served, (method, path, answer.headers.get("allow"))
            if method != "HEAD":  # (no body)
                assert_problem(answer, 405, "method_not_allowed")


def test_no_html_page_may_be_framed_by_another_site(client):
    # Clickjacking: every page a browser renders refuses framing, by CSP frame-ancestors
    # and, for browsers without it, X-Frame-Options. Pages are found from the routes, so a
    # new one cannot be forgotten.
    paths = sorted({r.path for r in route_list(client.app)
                    if "GET" in (r.methods or ()) and "{" not in r.path})
    pages = []
    for path in paths:
        r = client.get(path)
        if r.status_code == 200 and r.headers["content-type"].startswith("text/html"):
            pages.append(path)
            policy = r.headers.get("content-security-policy", "")
            assert "frame-ancestors 'none'" in policy, (path, policy)
            assert r.headers.get("x-frame-options") == "DENY", path
    assert {"/docs", "/redoc", "/viewer"} <= set(pages), pages
