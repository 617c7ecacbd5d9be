"""How :class:`service.edge_protocol.EdgeHttpToolsProtocol` writes answers: a small answer's
head and body in one write, a streamed answer's head without waiting for its body.
(Its header limits are tested against a real server in test_edge_limits.py.)"""

from __future__ import annotations

import asyncio
import socket
import threading

import pytest
import uvicorn
from uvicorn.server import ServerState

from service.edge_protocol import JOIN_BYTES, EdgeHttpToolsProtocol, OneWriteAnswers
from tests.service.servers import free_port, wait_for


class RecordingTransport:
    """Stands in for the socket's transport: records each write and the close."""

    def __init__(self) -> None:
        self.writes: list[bytes] = []
        self.closed = False

    def write(self, data: bytes) -> None:
        assert not self.closed, "written after close"
        self.writes.append(bytes(data))

    def close(self) -> None:
        self.closed = True

    def is_closing(self) -> bool:
        return self.closed

    def get_extra_info(self, name: str, default=None):
        return ("127.0.0.1", 1) if name in ("peername", "sockname") else default

    def pause_reading(self) -> None:
        pass

    def resume_reading(self) -> None:
        pass


HEAD = b"HTTP/1.1 200 OK\r\ncontent-length: 5\r\n\r\n"


def test_head_and_body_leave_in_one_write() -> None:
    async def answer() -> list[bytes]:
        transport = RecordingTransport()
        out = OneWriteAnswers(transport, asyncio.get_running_loop())
        out.write(HEAD)
        out.write(b"hello")
        await asyncio.sleep(0)  # the held head's flush runs: nothing is left to write
        return transport.writes
    assert asyncio.run(answer()) == [HEAD + b"hello"]


def test_a_large_first_body_part_is_not_copied_to_join_its_head() -> None:
    async def answer() -> list[bytes]:
        transport = RecordingTransport()
        out = OneWriteAnswers(transport, asyncio.get_running_loop())
        out.write(HEAD)
        out.write(big)
        return transport.writes
    big = b"x" * (JOIN_BYTES + 1)
    assert asyncio.run(answer()) == [HEAD, big]


def test_a_head_without_a_body_yet_leaves_on_the_next_loop_turn() -> None:
    async def answer() -> tuple[list[bytes], list[bytes]]:
        transport = RecordingTransport()
        out = OneWriteAnswers(transport, asyncio.get_running_loop())
        out.write(HEAD)
        held = list(transport.writes)
        await asyncio.sleep(0)
        out.write(b"hel")
        out.write(b"lo")
        return held, transport.writes
    held, writes = asyncio.run(answer())
    assert held == []
    assert writes == [HEAD, b"hel", b"lo"]


def test_close_sends_the_held_head_first() -> None:
    async def answer() -> RecordingTransport:
        transport = RecordingTransport()
        out = OneWriteAnswers(transport, asyncio.get_running_loop())
        out.write(HEAD)
        out.close()
        await asyncio.sleep(0)
        return transport
    transport = asyncio.run(answer())
    assert transport.writes == [HEAD] and transport.closed


def test_other_transport_calls_reach_the_transport() -> None:
    transport = RecordingTransport()
    loop = asyncio.new_event_loop()
    loop.close()  # the wrapper keeps the loop only to schedule a flush; these calls do not
    out = OneWriteAnswers(transport, loop)
    assert out.get_extra_info("peername") == ("127.0.0.1", 1)
    assert out.is_closing() is False


# -- through a real uvicorn server --------------------------------------------------------

@pytest.fixture
def streaming_server():
    """uvicorn with the edge protocol, serving one answer whose body comes only once the
    test sets ``release``."""
    release = threading.Event()

    async def app(scope, receive, send):
        if scope["type"] == "lifespan":
            while (await receive())["type"] != "lifespan.shutdown":
                await send({"type": "lifespan.startup.complete"})
            await send({"type": "lifespan.shutdown.complete"})
            return
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-type", b"text/plain")]})
        await asyncio.get_running_loop().run_in_executor(None, release.wait, 30)
        await send({"type": "http.response.body", "body": b"body"})

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, loop="asyncio",
                                           http=EdgeHttpToolsProtocol, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started or None, 30.0, what="uvicorn in a thread")
    try:
        yield port, release
    finally:
        release.set()
        server.should_exit = True
        thread.join(30)


def test_a_head_sent_before_its_body_is_ready_is_not_held_back(streaming_server) -> None:
    port, release = streaming_server
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        seen = b""
        while b"\r\n\r\n" not in seen:  # the head arrives while the app holds the body
            chunk = sock.recv(65536)
            assert chunk, "closed before the head"
            seen += chunk
        assert seen.startswith(b"HTTP/1.1 200 OK\r\n") and b"body" not in seen
        release.set()
        while not seen.endswith(b"0\r\n\r\n"):
            chunk = sock.recv(65536)
            assert chunk, "closed before the answer ended"
            seen += chunk
    assert b"body" in seen


def test_the_protocol_writes_a_small_answer_once() -> None:
    async def app(scope, receive, send):
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-type", b"text/plain"), (b"content-length", b"5")]})
        await send({"type": "http.response.body", "body": b"hello"})

    async def serve_one() -> list[bytes]:
        config = uvicorn.Config(app, log_level="warning", lifespan="off")
        config.load()
        protocol = EdgeHttpToolsProtocol(config, ServerState(), {},
                                         asyncio.get_running_loop())
        transport = RecordingTransport()
        protocol.connection_made(transport)
        protocol.data_received(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        await wait_until(lambda: protocol.cycle.response_complete)
        protocol.connection_lost(None)
        return transport.writes

    writes = asyncio.run(serve_one())
    assert len(writes) == 1 and writes[0].startswith(b"HTTP/1.1 200 OK\r\n")
    assert writes[0].endswith(b"\r\n\r\nhello")


async def wait_until(done, seconds: float = 10.0) -> None:
    deadline = asyncio.get_running_loop().time() + seconds
    while not done():
        assert asyncio.get_running_loop().time() < deadline, "timed out"
        await asyncio.sleep(0.001)
