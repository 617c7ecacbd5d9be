"""Direct routes: the endpoint gets exactly what FastAPI would have given it, a signature it
cannot fill is refused when the route is made, and their requests go past the router's walk
(FastLane) with the answers the walk would give."""

from __future__ import annotations

from typing import Self

import pytest
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import key_digest
from service.fastapi_internals import router_front, set_router_front
from service.routes import planning
from service.routes.common import JSONResponse, runtime, service_runtime, writable_runtime
from service.routes.direct import DirectRoute, FastLane
from service.runtime import Runtime
from tests.service.conftest import assert_problem, on_event_loop, plan_body

KEYS = {"alpha-ro": ("alpha", "read"), "beta-rw": ("beta", "read-write")}
GRANTS = {key_digest(k): {"tenant": t, "role": r} for k, (t, r) in KEYS.items()}


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def direct_router() -> APIRouter:
    router = APIRouter(prefix="/probe/{field_id}", route_class=DirectRoute)

    @router.post("/read")
    async def read(field_id: str, request: Request, rt: Runtime = Depends(runtime)):
        return JSONResponse({"field_id": field_id, "tenant": rt.tenant,
                             "path": request.url.path, "on_loop": on_event_loop()})

    @router.get("/write/{item}")
    def write(item: str, field_id: str, rt: Runtime = Depends(writable_runtime)):
        return JSONResponse({"field_id": field_id, "item": item, "tenant": rt.tenant,
                             "on_loop": on_event_loop()})

    return router


@pytest.fixture
def probe(make_settings):
    app = create_app(make_settings(api_keys=GRANTS))
    app.include_router(direct_router())
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client


def test_the_endpoint_gets_its_path_parameters_request_and_the_tenants_runtime(probe):
    r = probe.post("/probe/f%20one/read", headers=auth("alpha-ro"))
    assert r.status_code == 200, r.text
    assert r.json() == {"field_id": "f one", "tenant": "alpha", "path": "/probe/f one/read",
                        "on_loop": True}
    r = probe.get("/probe/f2/write/x", headers=auth("beta-rw"))
    assert r.status_code == 200, r.text
    # A plain function runs in the thread pool, as FastAPI would run it.
    assert r.json() == {"field_id": "f2", "item": "x", "tenant": "beta", "on_loop": False}


def test_the_key_and_role_of_the_runtime_dependency_are_checked(probe):
    assert_problem(probe.post("/probe/f/read"), 401, "unauthorized")
    assert_problem(probe.post("/probe/f/read", headers=auth("nope")), 401, "unauthorized")
    assert_problem(probe.get("/probe/f/write/x", headers=auth("alpha-ro")), 403, "forbidden")


def test_the_spec_documents_a_direct_route_as_fastapi_would():
    """Path parameters and the bearer key come from the signature, as for any route."""
    app = FastAPI()
    app.include_router(direct_router())
    operation = app.openapi()["paths"]["/probe/{field_id}/write/{item}"]["get"]
    assert {p["name"] for p in operation["parameters"]} == {"field_id", "item"}
    assert operation["security"] == [{"HTTPBearer": []}]


async def _query(field_id: str, limit: int = 10, rt: Runtime = Depends(runtime)):
    raise AssertionError("never called")


async def _no_runtime(field_id: str, request: Request):
    raise AssertionError("never called")


async def _two_runtimes(field_id: str, a: Runtime = Depends(runtime),
                        b: Runtime = Depends(writable_runtime)):
    raise AssertionError("never called")


async def _other_dependency(field_id: str, rt: Runtime = Depends(service_runtime)):
    raise AssertionError("never called")


async def _typed_path(field_id: int, rt: Runtime = Depends(runtime)):
    raise AssertionError("never called")


@pytest.mark.parametrize("endpoint, message", [
    (_query, "parameter 'limit' cannot be given"),
    (_no_runtime, "needs a runtime dependency"),
    (_two_runtimes, "takes one runtime"),
    (_other_dependency, "parameter 'rt' cannot be given"),
    (_typed_path, "'field_id' of a direct route must be a str"),
])
def test_a_signature_a_direct_route_cannot_fill_is_refused_when_made(endpoint, message):
    router = APIRouter(route_class=DirectRoute)
    with pytest.raises(TypeError, match=message):
        router.add_api_route("/x/{field_id}", endpoint, methods=["POST"])


def test_an_answer_that_is_not_a_response_is_a_server_error(make_settings):
    router = APIRouter(route_class=DirectRoute)

    @router.get("/dict/{field_id}")
    async def answers_a_dict(field_id: str, rt: Runtime = Depends(runtime)):
        return {"field_id": field_id}

    app = create_app(make_settings())
    app.include_router(router)
    with (TestClient(app, raise_server_exceptions=True) as client,
          pytest.raises(TypeError, match="answers_a_dict answered dict, not a Response")):
        client.get("/dict/f")


def test_route_dependencies_are_refused_rather_than_skipped():
    router = APIRouter(route_class=DirectRoute, dependencies=[Depends(service_runtime)])
    with pytest.raises(TypeError, match="route dependencies"):
        router.add_api_route("/x/{field_id}", _no_runtime, methods=["POST"])


def test_every_planning_route_is_direct():
    assert planning.router.routes
    assert all(isinstance(route, DirectRoute) for route in planning.router.routes)


class WalkRecorder:
    """Stands in for the router's walk behind the fast lane, noting each path it takes."""

    def __init__(self, lane: FastLane) -> None:
        self.lane, self.walk, self.paths = lane, lane.app, []

    async def __call__(self, scope, receive, send) -> None:
        self.paths.append(scope["path"])
        await self.walk(scope, receive, send)

    def __enter__(self) -> Self:
        self.lane.app = self
        return self

    def __exit__(self, *exc) -> None:
        self.lane.app = self.walk


def test_a_direct_request_goes_past_the_routers_walk_and_others_take_it(probe):
    lane = router_front(probe.app)
    assert isinstance(lane, FastLane)
    with WalkRecorder(lane) as walk:
        r = probe.post("/probe/f%20one/read", headers=auth("alpha-ro"))
        assert r.status_code == 200, r.text
        assert r.json()["field_id"] == "f one"
        assert r.json()["path"] == "/probe/f one/read"
        assert walk.paths == []
        assert probe.get("/healthz").status_code == 200
        # A direct path with a method it does not take is the router's 405.
        assert probe.get("/probe/f/read", headers=auth("alpha-ro")).status_code == 405
        assert walk.paths == ["/healthz", "/probe/f/read"]


def test_a_direct_route_included_with_dependencies_is_refused_rather_than_answered(
        make_settings):
    async def never() -> None:
        raise AssertionError("never called")

    app = create_app(make_settings())
    app.include_router(direct_router(), dependencies=[Depends(never)])
    with (TestClient(app, raise_server_exceptions=True) as client,
          pytest.raises(TypeError, match="cannot be included with dependencies")):
        client.post("/probe/f/read")


def test_planning_answers_are_the_same_through_the_lane_and_the_walk(client, blob_id):
    """Each planning request (answers, refusals and errors) gets the same status, headers
    and body with the lane as through the router's own walk."""
    base = f"/v1/fields/{blob_id}"
    requests = [
        ("POST", f"{base}/plan", plan_body()),
        ("POST", f"{base}/plan.geojson", plan_body(profile=False)),
        ("POST", f"{base}/plans", {"pairs": [{"start": [1, 1], "goal": [9, 9]}],
                                   "roadmap": {"samples": 300}}),
        ("POST", f"{base}/plan?format=geojson", plan_body()),
        ("POST", f"{base}/plan", {**plan_body(), "start": [1, 1, 1]}),
        ("POST", f"{base}/plan", plan_body(start=(-5.0, 1.0))),
        ("POST", "/v1/fields/no-such-field/plan", plan_body()),
        ("GET", f"{base}/plan", None),
        ("POST", f"{base}/plan/", plan_body()),
    ]
    client.post(f"{base}/plan", json=plan_body())  # build the roadmap and trees first
    lane = router_front(client.app)

    def send_all() -> list:
        return [client.request(method, path, json=body, follow_redirects=False)
                for method, path, body in requests]

    answers = {}
    with WalkRecorder(lane) as walk:
        answers["lane"] = send_all()
    # Only the 405 took the walk (the trailing slash is redirected before the router).
    assert walk.paths == [f"{base}/plan"]
    set_router_front(client.app, lane.app)
    try:
        answers["walk"] = send_all()
    finally:
        set_router_front(client.app, lane)
    statuses = [r.status_code for r in answers["lane"]]
    assert statuses == [200, 200, 200, 307, 422, 422, 404, 405, 307]
    for (method, path, _), a, b in zip(requests, answers["lane"], answers["walk"]):
        assert a.status_code == b.status_code, (method, path)
        assert a.content == b.content, (method, path)
        assert a.headers.multi_items() == b.headers.multi_items(), (method, path)
