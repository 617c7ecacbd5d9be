"""Edge limits of the HTTP server, against a real ``crowdpath serve`` process on loopback:
header bytes (431), header time (slowloris, 408), idle connections, connection count (503),
and the matching limits in deploy/haproxy.cfg."""

from __future__ import annotations

import re
import select
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import orjson
import pytest

from service.settings import Settings
from tests.service.servers import ROOT, ServeProcess, problem_of, read_all, status_of, wait_for

VENV_BIN = Path(sys.executable).parent
DEFAULTS = Settings(_env_file=None)

#: The issue's slowloris: this many connections, one header byte a second each...
SLOW_CONNECTIONS = 20
#: ...must all be closed by then (seconds); the default header timeout is well inside it.
SLOW_DEADLINE = 10.0


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    base = tmp_path_factory.mktemp("edge")
    s = ServeProcess(base / "store", base / "server.log")
    try:
        yield s.start()
    finally:
        s.stop()


def request_with_header(size: int) -> bytes:
    """A GET /healthz whose request line and headers are ``size`` bytes in all."""
    start = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\nX-Pad: "
    end = b"\r\n\r\n"
    return start + b"a" * (size - len(start) - len(end)) + end


# -- header bytes -----------------------------------------------------------------------------
def test_headers_up_to_the_limit_are_served_and_beyond_it_answered_431(server):
    limit = DEFAULTS.max_header_bytes
    for size, expected in ((limit // 2, 200), (limit, 200), (limit + 1, 431), (4 * limit, 431)):
        with server.connect() as sock:
            sock.sendall(request_with_header(size))
            answer = read_all(sock)
        assert status_of(answer) == expected, (size, answer[:300])
        if expected == 431:
            problem = problem_of(answer)
            assert problem["code"] == "header_too_large"
            assert str(limit) in problem["detail"]


def test_a_4_mb_header_is_refused_before_it_is_all_sent(server):
    """The issue's 4 MB header: answered 431 while it is still being sent (the server does
    not buffer it), and the server answers others meanwhile."""
    sock = server.connect()
    huge = request_with_header(4 << 20)
    sent = [0]

    def send() -> None:
        try:
            view = memoryview(huge)
            while sent[0] < len(huge):
                sent[0] += sock.send(view[sent[0]:sent[0] + 65536])
        except OSError:
            pass  # the server closed: expected

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    answer = read_all(sock)
    sender.join(timeout=30)
    sock.close()
    assert status_of(answer) == 431
    assert httpx.get(server.url + "/healthz", timeout=10).status_code == 200


def test_a_large_body_sent_with_its_headers_is_not_taken_for_headers(server):
    """Headers and a 1 MB body in one write: only the headers count towards the limit."""
    body = orjson.dumps({"name": "x" * (1 << 20)})
    head = (f"POST /v1/fields HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json"
            f"\r\nContent-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode()
    with server.connect() as sock:
        sock.sendall(head + body)
        answer = read_all(sock)
    assert status_of(answer) not in (431, 408) and status_of(answer) < 500, answer[:300]


# -- header time and idle connections ----------------------------------------------------------
def test_slowloris_connections_are_closed_before_they_are_served(server):
    """20 connections each sending a header a byte a second are all closed within 10 s, none
    is ever served, and /healthz answers meanwhile."""
    trickle = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 1000
    sockets = [server.connect() for _ in range(SLOW_CONNECTIONS)]
    answers = {s: b"" for s in sockets}
    open_ = set(sockets)
    began = time.monotonic()
    healthy = []
    sent = 0
    while open_ and time.monotonic() - began < SLOW_DEADLINE:
        for sock in list(open_):
            try:
                sock.send(trickle[sent:sent + 1])
            except OSError:
                open_.discard(sock)
        sent += 1
        healthy.append(httpx.get(server.url + "/healthz", timeout=5).status_code)
        deadline = time.monotonic() + 1.0
        while open_ and time.monotonic() < deadline:
            readable, _, _ = select.select(list(open_), [], [], max(0.0, deadline -
                                                                   time.monotonic()))
            for sock in readable:
                try:
                    chunk = sock.recv(65536)
                except OSError:
                    chunk = b""
                answers[sock] += chunk
                if not chunk:
                    open_.discard(sock)
    for sock in sockets:
        sock.close()
    assert not open_, f"{len(open_)} slow connections still open after {SLOW_DEADLINE:g} s"
    statuses = [status_of(a) for a in answers.values() if a]
    assert all(status == 408 for status in statuses), statuses
    assert healthy and all(status == 200 for status in healthy), healthy


def test_a_connection_that_sends_nothing_is_closed(server):
    with server.connect() as sock:
        sock.settimeout(DEFAULTS.header_timeout * 3)
        assert read_all(sock) == b""  # closed by the server, silently


def test_a_kept_alive_connection_that_goes_idle_is_closed(server):
    with server.connect() as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        answer = read_all(sock)  # the answer, then uvicorn's keep-alive timeout closes it
    assert status_of(answer) == 200


def test_a_second_request_on_a_connection_gets_the_header_time_afresh(tmp_path):
    """After an answer, the next request's header time starts with its first byte: a
    second request sent after more than the header timeout (but within keep-alive) on a
    kept-alive connection is served."""
    server = ServeProcess(tmp_path / "store", tmp_path / "server.log",
                          {"CROWDPATH_HEADER_TIMEOUT": "1.5"}).start()
    try:
        with server.connect() as sock:
            request = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
            sock.sendall(request)
            first = b""
            while not first.endswith(b"}"):  # the whole first answer (a small JSON body)
                first += sock.recv(65536)
            time.sleep(2.5)  # past the header timeout, within uvicorn's 5 s keep-alive
            sock.sendall(request.replace(b"\r\n\r\n", b"\r\nConnection: close\r\n\r\n"))
            second = read_all(sock)
    finally:
        server.stop()
    assert status_of(first) == 200 and status_of(second) == 200


# -- connection count ---------------------------------------------------------------------------
def test_connections_beyond_the_limit_are_answered_503(tmp_path):
    server = ServeProcess(tmp_path / "store", tmp_path / "server.log",
                          {"CROWDPATH_MAX_CONNECTIONS": "3"}).start()
    try:
        idle = [server.connect() for _ in range(3)]
        with server.connect() as sock:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close"
                         b"\r\n\r\n")
            assert status_of(read_all(sock)) == 503
        for sock in idle:
            sock.close()
        assert wait_for(lambda: httpx.get(server.url + "/healthz").status_code == 200 or None,
                        30.0, what="a free connection slot")
    finally:
        server.stop()


# -- the proxy in front ---------------------------------------------------------------------------
HAPROXY_CFG = ROOT / "deploy" / "haproxy.cfg"


def haproxy_setting(name: str) -> str:
    match = re.search(rf"^\s*{re.escape(name)}\s+(\S+)", HAPROXY_CFG.read_text(), re.MULTILINE)
    assert match, f"deploy/haproxy.cfg sets no {name}"
    return match.group(1)


def seconds(value: str) -> float:
    number, unit = re.fullmatch(r"(\d+)(ms|s|m)?", value).groups()
    return int(number) * {"ms": 0.001, "s": 1.0, "m": 60.0, None: 0.001}[unit]


def test_haproxy_bounds_slow_clients_headers_and_connections_itself():
    """The proxy, the first layer, cuts slow headers and idle clients within the issue's
    10 s, bounds the header count and its header buffer (at most twice the replicas'
    limit, which answer 431 past it), and caps connections, per replica too."""
    assert seconds(haproxy_setting("timeout http-request")) <= SLOW_DEADLINE
    assert seconds(haproxy_setting("timeout http-keep-alive")) <= SLOW_DEADLINE
    assert int(haproxy_setting("tune.http.maxhdr")) <= 128
    assert int(haproxy_setting("tune.bufsize")) - int(haproxy_setting("tune.maxrewrite")) \
        <= DEFAULTS.max_header_bytes * 2
    assert int(haproxy_setting("maxconn")) >= 1
    assert re.search(r"default-server .*\bmaxconn \d+", HAPROXY_CFG.read_text())


@pytest.mark.skipif(shutil.which("haproxy") is None, reason="haproxy is not installed")
def test_haproxy_accepts_the_config():
    check = subprocess.run(["haproxy", "-c", "-f", str(HAPROXY_CFG)], check=False,
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
