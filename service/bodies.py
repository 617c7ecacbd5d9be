"""Request bodies at the door: each route's byte budget, how fast a body must arrive, and
what happens to a body nobody read.

:class:`BodyGate` is a pure ASGI middleware behind the key gate (so a client without a valid
key never gets a body byte read). It holds nothing itself: it watches the body as the route
reads it, message by message, and

- refuses (413) a body over its route's budget, declared or streamed: a ``Content-Length``
  over the budget before any byte is read, a chunked body as soon as its bytes pass it;
- cuts (408) a body that pauses longer than ``CROWDPATH_BODY_IDLE_TIMEOUT`` seconds, or
  falls behind ``CROWDPATH_MIN_BODY_RATE`` bytes a second (after that many seconds of
  grace), so that no client holds a connection and its buffered bytes by trickling;
- and :class:`UnreadBodyCloser`, outermost, closes the connection after any answer given
  before its request's body was all received (a refusal, a 401, a 404 that never read the
  body), so that its sender cannot go on pushing bytes that would only be read and dropped.

Each route declares its budget with :func:`body_limit`; a route without one takes no
body (its budget is 0 bytes). Requests that match no route are answered by the router
without reading their body.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import MATCHED_KEY, MatchedRoute
from service.problems import limit_exceeded, problem_body, problem_response
from service.settings import Settings

#: The attribute of an endpoint function that holds its body budget (see :func:`body_limit`).
BUDGET_ATTRIBUTE = "crowdpath_body_budget"

#: What a route's budget is computed from.
Budget = Callable[[Settings], int]

DISCONNECT: Message = {"type": "http.disconnect"}


def body_limit(budget: Budget) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Declare the largest body (bytes) a route's endpoint accepts, as a function of the
    settings; put it under the route's decorator. :class:`BodyGate` enforces it whether the
    body is declared (``Content-Length``) or streamed (chunked)."""
    def declare(endpoint: Callable[..., Any]) -> Callable[..., Any]:
        setattr(endpoint, BUDGET_ATTRIBUTE, budget)
        return endpoint
    return declare


def route_budget(route: Any, settings: Settings) -> int:
    """The body budget (bytes) of a route (0 if it declares none: it takes no body)."""
    budget = getattr(getattr(route, "endpoint", None), BUDGET_ATTRIBUTE, None)
    return 0 if budget is None else min(int(budget(settings)), settings.max_body_bytes)


class BodyGate:
    """Hold every request body to its route's budget and to a floor pace (see the module's
    docstring); the route reads the body as it would without the gate."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app, self.settings = app, settings
        self.idle = settings.body_idle_timeout
        self.rate = float(settings.min_body_rate)
        self._budgets: dict[int, int] = {}  # by id(route): routes live as long as the app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared, chunked = _framing(scope)
        if not chunked and not declared:
            return await self.app(scope, receive, send)  # no body: nothing to watch
        matched: MatchedRoute | None = scope.get(MATCHED_KEY)
        budget = None if matched is None else self._budget(matched.route)
        if budget is not None and declared is not None and declared > budget:
            return await self._refuse(scope, send, _too_large(budget, declared))
        body = _BodyWatch(budget, time.monotonic(), self.idle, self.rate)
        answered_send = _SendUnlessAnswered(send, body)

        async def watched_receive() -> Message:
            if body.answered:
                return DISCONNECT
            if body.complete:
                return await receive()  # e.g. waiting for http.disconnect
            try:
                message = await asyncio.wait_for(receive(), body.time_left())
            except TimeoutError:
                await self._refuse(scope, send, _too_slow(self.idle, self.rate))
                body.answered = True
                return DISCONNECT
            if message["type"] != "http.request":
                return message
            body.received += len(message.get("body", b""))
            if body.budget is not None and body.received > body.budget:
                await self._refuse(scope, send, _too_large(body.budget, body.received))
                body.answered = True
                return DISCONNECT
            body.complete = not message.get("more_body", False)
            return message

        await self.app(scope, watched_receive, answered_send)

    def _budget(self, route: Any) -> int:
        known = self._budgets.get(id(route))
        if known is None:
            known = self._budgets[id(route)] = route_budget(route, self.settings)
        return known

    async def _refuse(self, scope: Scope, send: Send, problem: tuple[int, dict[str, Any]]
                      ) -> None:
        status, body = problem
        body["instance"] = scope.get("path")
        response = problem_response(status, body, {"Connection": "close"})

        async def nothing() -> Message:
            return DISCONNECT

        await response(scope, nothing, send)


class UnreadBodyCloser:
    """Close the connection after any answer given before its request's body was all
    received (a refusal at the door, a 401, a 404 that never read the body): its sender
    could otherwise go on pushing bytes that the server reads only to drop. Outside every
    gate that may answer early, so that it sees their answers too."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared, chunked = _framing(scope)
        if not chunked and not declared:
            return await self.app(scope, receive, send)
        complete = False

        async def watched_receive() -> Message:
            nonlocal complete
            message = await receive()
            if message["type"] != "http.request" or not message.get("more_body", False):
                complete = True
            return message

        async def closing_send(message: Message) -> None:
            if message["type"] == "http.response.start" and not complete:
                headers = message.get("headers", [])
                if all(name.lower() != b"connection" for name, _ in headers):
                    message = {**message, "headers": [*headers, (b"connection", b"close")]}
            await send(message)

        await self.app(scope, watched_receive, closing_send)


class _SendUnlessAnswered:
    """The route's ``send``, dropping what it sends once the gate has answered itself."""

    __slots__ = ("_body", "_send")

    def __init__(self, send: Send, body: _BodyWatch) -> None:
        self._send, self._body = send, body

    async def __call__(self, message: Message) -> None:
        if not self._body.answered:
            await self._send(message)


class _BodyWatch:
    """One request body as the gate has seen it so far."""

    __slots__ = ("answered", "budget", "complete", "idle", "rate", "received", "started")

    def __init__(self, budget: int | None, started: float, idle: float, rate: float) -> None:
        self.budget, self.started, self.idle, self.rate = budget, started, idle, rate
        self.received = 0
        self.complete = False
        self.answered = False

    def time_left(self) -> float:
        """Seconds the next body bytes may take: at most the idle timeout, and no later
        than the pace allows (a grace of the idle timeout, then ``rate`` bytes a second)."""
        behind = self.started + self.idle + self.received / self.rate - time.monotonic()
        return max(min(self.idle, behind), 0.0)


def _framing(scope: Scope) -> tuple[int | None, bool]:
    """(declared Content-Length or None, whether the body is chunked)."""
    declared, chunked = None, False
    for name, value in scope.get("headers", ()):
        if name == b"content-length" and value.isdigit():
            declared = int(value)
        elif name == b"transfer-encoding":
            chunked = True
    return declared, chunked


def _too_large(budget: int, size: int) -> tuple[int, dict[str, Any]]:
    if budget == 0:
        return 413, problem_body(413, "limit_exceeded", "Request exceeds a limit",
                                 "this route takes no request body; send none", None,
                                 limit="request body bytes", maximum=0, actual=size)
    err = limit_exceeded("request body bytes", budget, size)
    return 413, problem_body(413, err.code, err.title, err.detail, None, **err.extra)


def _too_slow(idle: float, rate: float) -> tuple[int, dict[str, Any]]:
    return 408, problem_body(
        408, "request_timeout", "Request body too slow",
        f"the request body paused for more than {idle:g} s or arrived slower than "
        f"{rate / 1024:g} KiB/s; send it at once (the operator sets "
        "CROWDPATH_BODY_IDLE_TIMEOUT and CROWDPATH_MIN_BODY_RATE)")
