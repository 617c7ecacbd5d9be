"""uvicorn's httptools protocol with the two limits it lacks: header size and header time.

uvicorn picks httptools (llhttp) when it is installed, as ``uvicorn[standard]`` does; its
``h11_max_incomplete_event_size`` applies to h11 only, and its ``timeout_keep_alive`` runs
only between requests, so with httptools a client could send megabytes of headers, or send
them a byte a second, or open a connection and send nothing, and hold the connection for
ever. :class:`EdgeHttpToolsProtocol` adds:

- **header bytes**: a request line plus headers longer than ``CROWDPATH_MAX_HEADER_BYTES``
  is answered 431 (a problem detail) and the connection closed, counted as the bytes arrive,
  before llhttp buffers them;
- **header time**: a connection that has not sent a complete request line and headers
  ``CROWDPATH_HEADER_TIMEOUT`` seconds after it opened (or after its first byte following
  a kept-alive answer) is answered 408 and closed; one that sent nothing is just closed.

It also writes an answer's status line and headers together with its first body bytes
(:class:`OneWriteAnswers`): one write, one segment and one wake-up of the client for a
plan's answer, instead of two.

``crowdpath serve`` runs uvicorn with it (``http="service.edge_protocol:EdgeHttpToolsProtocol"``);
``python -m uvicorn --http service.edge_protocol:EdgeHttpToolsProtocol ...`` does the same.
Bodies are bounded by the app (``CROWDPATH_MAX_BODY_BYTES``), their pace by the proxy in front.
"""

from __future__ import annotations

import asyncio
from functools import cache
from typing import Any

import orjson
from uvicorn.config import Config
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol
from uvicorn.server import ServerState

from service.problems import MEDIA_TYPE, problem_body

#: Seconds a refused connection is still read (and the bytes dropped) after its answer, so
#: that closing it with unread data does not reset it before the client reads the answer.
LINGER_SECONDS = 1.0

END_OF_HEADERS = b"\r\n\r\n"

#: Largest first body part joined to its answer's head in one write (bytes).
JOIN_BYTES = 1 << 16


@cache
def edge_limits() -> tuple[int, float]:
    """(max header bytes, header timeout in seconds) from this process's settings."""
    from service.settings import Settings

    settings = Settings()
    return settings.max_header_bytes, settings.header_timeout


class EdgeHttpToolsProtocol(HttpToolsProtocol):
    """:class:`HttpToolsProtocol` that bounds each request's header bytes (431) and the time
    they take to arrive (408); see the module's docstring."""

    def __init__(self, config: Config, server_state: ServerState, app_state: dict[str, Any],
                 _loop: asyncio.AbstractEventLoop | None = None) -> None:
        super().__init__(config, server_state, app_state, _loop)
        self.max_header_bytes, self.header_timeout = edge_limits()
        self._awaiting_headers = True
        self._header_bytes = 0
        self._tail = b""  # the last bytes seen, for a header end split between reads
        self._header_deadline: asyncio.TimerHandle | None = None
        self._refused = False

    # -- the connection ----------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_deadline()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return  # answered and closing: drop what is still coming
        if self._awaiting_headers:
            if self._header_deadline is None:  # a kept-alive connection's next request
                self._arm_header_deadline()
            window = self._tail + data
            end = window.find(END_OF_HEADERS)
            seen = len(data) if end < 0 else end + len(END_OF_HEADERS) - len(self._tail)
            self._header_bytes += seen
            if self._header_bytes > self.max_header_bytes:
                self._refuse(431, "header_too_large", "Request headers too large",
                             f"the request line and headers are limited to "
                             f"{self.max_header_bytes} bytes; send fewer or shorter headers")
                return
            self._tail = window[-3:]
        super().data_received(data)

    # -- parser callbacks ----------------------------------------------------------------
    def on_headers_complete(self) -> None:
        self._awaiting_headers = False
        self._disarm_header_deadline()
        super().on_headers_complete()
        # A request that made no new cycle (an upgrade) leaves the last one, wrapped already.
        if self.cycle is not None and self.cycle.transport is self.transport:
            self.cycle.transport = OneWriteAnswers(self.transport, self.loop)

    def on_message_complete(self) -> None:
        super().on_message_complete()
        # The next bytes start the next request (bytes pipelined into the same read are
        # not counted: one read is at most a few hundred KiB).
        self._awaiting_headers, self._header_bytes, self._tail = True, 0, b""

    # -- limits --------------------------------------------------------------------------
    def _arm_header_deadline(self) -> None:
        self._disarm_header_deadline()
        self._header_deadline = self.loop.call_later(self.header_timeout,
                                                     self._header_time_expired)

    def _disarm_header_deadline(self) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None

    def _header_time_expired(self) -> None:
        self._header_deadline = None
        if self.transport.is_closing() or self._refused:
            return
        if self.cycle is not None and not self.cycle.response_complete:
            # An answer is still being written and the next request (pipelined) waits for
            # it: its headers get their time once it is answered.
            self._arm_header_deadline()
            return
        if self._header_bytes == 0:
            self.transport.close()  # an idle connection: nothing to answer
            return
        self._refuse(408, "request_timeout", "Request headers too slow",
                     f"the request line and headers must arrive within "
                     f"{self.header_timeout:g} s; send them at once")

    def _refuse(self, status: int, code: str, title: str, detail: str) -> None:
        """Answer ``status`` with a problem detail, close for writing, drop further input
        for :data:`LINGER_SECONDS`, then close."""
        self._refused = True
        self._disarm_header_deadline()
        self.logger.warning("refused a connection from %s: %s", self.client, detail)
        if self.cycle is not None and not self.cycle.response_complete:
            self.transport.close()  # mid-answer: no room for another status line
            return
        body = orjson.dumps(problem_body(status, code, title, detail))
        self.transport.write(b"".join([
            STATUS_LINE[status], b"content-type: ", MEDIA_TYPE.encode(), b"\r\n",
            b"content-length: ", str(len(body)).encode(), b"\r\n",
            b"x-content-type-options: nosniff\r\n", b"cache-control: no-store\r\n",
            b"connection: close\r\n\r\n", body]))
        if self.transport.can_write_eof():
            self.transport.write_eof()
            self.loop.call_later(LINGER_SECONDS, self.transport.close)
        else:
            self.transport.close()


class OneWriteAnswers:
    """The transport as a response cycle writes to it, its status line and headers held
    back until the first body bytes so that a whole small answer leaves in one write.

    uvicorn writes an answer's head and body with separate writes: two segments, and a
    client woken twice, the first time for headers it cannot use yet (two paired runs of
    sequential warm plans, the sides swapped: about 75 us, 2 %, less a plan). The head
    waits at most until the event loop's next turn (a streamed body may come later), and
    goes out before the connection is closed; a first body part over :data:`JOIN_BYTES`
    is many segments anyway and is not copied to join it."""

    __slots__ = ("_held", "_loop", "_transport")

    def __init__(self, transport: asyncio.Transport, loop: asyncio.AbstractEventLoop) -> None:
        self._transport, self._loop = transport, loop
        self._held: bytes | None = None

    def write(self, data: bytes) -> None:
        if self._held is None:
            if self._transport.is_closing():
                return
            self._held = data
            self._loop.call_soon(self.flush)
            return
        head, self._held = self._held, b""
        if head and len(data) <= JOIN_BYTES:
            self._transport.write(head + data)
            return
        if head:
            self._transport.write(head)
        self._transport.write(data)

    def flush(self) -> None:
        """Write what is held (nothing once the body has gone out)."""
        if self._held:
            self._transport.write(self._held)
            self._held = b""

    def close(self) -> None:
        self.flush()
        self._transport.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)
