"""Request bodies at the door (service.bodies): no body byte is read before the key is
checked, on any path; every route's budget holds for chunked bodies as they stream; a body
that pauses or trickles is cut with 408; an answer given before the body ended closes the
connection. Mostly against a real ``crowdpath serve`` process, whose sockets show what a
test client cannot: that the answer comes while the body is still being sent."""

from __future__ import annotations

import json
import select
import socket
import time
from pathlib import Path

import pytest

from service.auth import key_digest
from service.bodies import route_budget
from service.fastapi_internals import route_list
from service.routes.common import BODY_OVERHEAD
from service.settings import Settings
from tests.service.conftest import assert_problem, field_body
from tests.service.servers import ServeProcess, problem_of, read_all, status_of

READ_KEY, WRITE_KEY = "reader-secret", "writer-secret"
KEYS = {key_digest(READ_KEY): {"tenant": "alpha", "role": "read"},
        key_digest(WRITE_KEY): {"tenant": "alpha", "role": "read-write"}}

#: The served pace floor: a body must not pause over IDLE seconds, nor average under RATE
#: bytes a second after that grace.
IDLE, RATE = 1.0, 4000

CHUNK = b"[1, 1], " * 8192  # 64 KiB of a JSON list's items


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    base = tmp_path_factory.mktemp("bodies")
    s = ServeProcess(base / "store", base / "server.log", env={
        "CROWDPATH_API_KEYS": json.dumps(KEYS), "CROWDPATH_BODY_IDLE_TIMEOUT": str(IDLE),
        "CROWDPATH_MIN_BODY_RATE": str(RATE)})
    try:
        yield s.start()
    finally:
        s.stop()


def chunked_head(path: str, key: str | None) -> bytes:
    auth = f"Authorization: Bearer {key}\r\n" if key else ""
    return (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            f"Transfer-Encoding: chunked\r\n{auth}\r\n").encode()


def chunk(data: bytes) -> bytes:
    return f"{len(data):x}\r\n".encode() + data + b"\r\n"


def answered(sock: socket.socket) -> bool:
    return bool(select.select([sock], [], [], 0)[0])


def send_until_answered(sock: socket.socket, most: int) -> int:
    """Send body chunks (never the last one) until the server answers or ``most`` bytes
    have gone; the bytes sent."""
    sent = 0
    while sent < most and not answered(sock):
        try:
            sock.sendall(chunk(CHUNK))
        except (BrokenPipeError, ConnectionResetError):
            break
        sent += len(CHUNK)
    return sent


def vm_rss(pid: int) -> int:
    """Resident memory of a process (bytes)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


# -- the key before the body ------------------------------------------------------------
@pytest.mark.parametrize("path", ["/healthz", "/v1/nowhere", "/v1/fields/x/plan",
                                  "/v1/fields"])
def test_a_body_without_a_key_is_answered_401_before_it_ends_and_its_connection_closed(
        server, path):
    # The probe: a chunked body to POST /healthz (a path no POST route takes) was
    # read whole before anything answered. Now the 401 comes while the body is still
    # being sent (its last chunk never is), and the connection is closed after it.
    with server.connect() as sock:
        sock.settimeout(10)
        sock.sendall(chunked_head(path, None))
        sent = send_until_answered(sock, 8 << 20)
        answer = read_all(sock)  # returns only once the server closes the connection
    assert status_of(answer) == 401, answer[:300]
    assert problem_of(answer)["code"] == "unauthorized"
    assert b"connection: close" in answer.lower()
    assert sent < 8 << 20


def test_keyless_bodies_pin_no_memory(server):
    # Twelve connections each trying to send 8 MiB without a key (and never ending the
    # body): the old body limit held each body whole before the key was checked.
    before = vm_rss(server.proc.pid)
    socks = []
    try:
        for _ in range(12):
            sock = server.connect()
            sock.settimeout(10)
            sock.sendall(chunked_head("/healthz", None))
            socks.append(sock)
        for sock in socks:
            send_until_answered(sock, 8 << 20)
        grown = vm_rss(server.proc.pid) - before
    finally:
        for sock in socks:
            sock.close()
    assert grown < 24 << 20, f"the server grew by {grown / 2**20:.0f} MiB"


def test_unknown_paths_and_methods_need_a_key_when_keys_are_configured(make_client):
    client = make_client(api_keys=KEYS)
    reader = {"Authorization": f"Bearer {READ_KEY}"}
    assert_problem(client.get("/v1/nowhere"), 401, "unauthorized")
    assert_problem(client.post("/healthz", content=b"{}"), 401, "unauthorized")
    assert_problem(client.get("/v1/nowhere", headers=reader), 404, "not_found")
    assert client.post("/healthz", headers=reader).status_code == 405
    assert client.get("/healthz").status_code == 200  # probes stay open


def test_unknown_paths_answer_404_without_keys(make_client):
    client = make_client()
    assert_problem(client.get("/v1/nowhere"), 404, "not_found")


# -- each route's budget, as the body streams ----------------------------------------------
def test_a_chunked_plan_body_is_held_to_the_plans_budget_as_it_streams(server):
    # A read key's chunked body to /plan was collected up to the 64 MiB body limit, though
    # a declared one was refused at the route's budget.
    with server.connect() as sock:
        sock.settimeout(10)
        sock.sendall(chunked_head("/v1/fields/x/plan", READ_KEY) + chunk(b'{"pairs": ['))
        sent = send_until_answered(sock, 16 << 20)
        answer = read_all(sock)
    assert status_of(answer) == 413, answer[:300]
    problem = problem_of(answer)
    assert problem["maximum"] == BODY_OVERHEAD and problem["limit"] == "request body bytes"
    assert b"connection: close" in answer.lower()
    assert sent < BODY_OVERHEAD + (4 << 20)  # answered within a few chunks of the budget


def test_every_route_that_takes_a_body_declares_its_budget_and_no_other_route_takes_one(
        make_client):
    # The law behind the gate: the routes whose OpenAPI operation has a request body are
    # exactly those with a budget above 0; every budget is at most max_body_bytes.
    client = make_client()
    settings: Settings = client.app.state.settings
    spec = client.get("/openapi.json").json()
    for info in route_list(client.app):
        route = info.route
        for method in getattr(route, "methods", None) or ():
            operation = spec["paths"].get(route.path, {}).get(method.lower())
            if operation is None:
                continue
            budget = route_budget(route, settings)
            assert (budget > 0) == ("requestBody" in operation), (method, route.path, budget)
            assert budget <= settings.max_body_bytes


def test_a_declared_body_on_a_route_that_takes_none_is_413(client):
    r = client.request("GET", "/v1/fields", content=b"x" * 10)
    p = assert_problem(r, 413, "limit_exceeded")
    assert p["maximum"] == 0 and "takes no request body" in p["detail"]


def test_a_streamed_upload_within_its_budget_is_stored(server):
    body = json.dumps(field_body("blob")).encode()
    with server.connect() as sock:
        sock.settimeout(30)
        head = chunked_head("/v1/fields", WRITE_KEY).replace(b"\r\n\r\n",
                                                             b"\r\nConnection: close\r\n\r\n")
        sock.sendall(head)
        for lo in range(0, len(body), 4096):
            sock.sendall(chunk(body[lo:lo + 4096]))
        sock.sendall(b"0\r\n\r\n")
        answer = read_all(sock)
    assert status_of(answer) in (200, 201), answer[:300]


# -- the pace of a body ---------------------------------------------------------------------
def test_a_body_that_pauses_is_cut_with_408(server):
    with server.connect() as sock:
        sock.settimeout(10 * IDLE + 10)
        sock.sendall(chunked_head("/v1/fields", WRITE_KEY) + chunk(b'{"bounds": '))
        began = time.monotonic()
        answer = read_all(sock)  # nothing more is sent: the body pauses for ever
        waited = time.monotonic() - began
    assert status_of(answer) == 408, answer[:300]
    assert problem_of(answer)["code"] == "request_timeout"
    assert waited >= IDLE * 0.9  # not before the pause allowed


def test_a_body_that_trickles_is_cut_with_408(server):
    # Never pausing for IDLE, but far below RATE bytes a second: cut once it falls behind
    # the pace (IDLE s of grace, then RATE B/s), not after the whole body.
    piece = b" " * 100  # 100 bytes every 0.2 s: 500 B/s
    with server.connect() as sock:
        sock.settimeout(1.0)
        sock.sendall(chunked_head("/v1/fields", WRITE_KEY))
        began = time.monotonic()
        answer = b""
        while time.monotonic() - began < 30 and not answer:
            if answered(sock):
                sock.settimeout(10)
                answer = read_all(sock)
                break
            try:
                sock.sendall(chunk(piece))
            except (BrokenPipeError, ConnectionResetError):
                sock.settimeout(10)
                answer = read_all(sock)
                break
            time.sleep(0.2)
    assert answer, "no answer to a trickling body within 30 s"
    assert status_of(answer) == 408, answer[:300]
