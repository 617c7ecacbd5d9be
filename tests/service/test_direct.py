"""Direct routes: the endpoint gets exactly what FastAPI would have given it, and a signature
it cannot fill is refused when the route is made."""

from __future__ import annotations

import pytest
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import key_digest
from service.routes import planning
from service.routes.common import JSONResponse, runtime, service_runtime, writable_runtime
from service.routes.direct import DirectRoute
from service.runtime import Runtime
from tests.service.conftest import assert_problem, on_event_loop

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
