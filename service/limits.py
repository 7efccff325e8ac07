"""Abuse limits: request size and pace while streaming, slow clients, and per-client rate limits."""

import asyncio
import math
import time
from collections.abc import Callable

import h11
from redis import Redis
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.errors import BodyStalled, RateLimited, TooLarge
from worker import keyspace
from worker.errors import HeatskinError

RATE_WINDOW_S = 60


class BodySizeLimit:
    """ASGI middleware: reads the body of POST/PUT requests, refusing it past `max_bytes`.

    A declared Content-Length over the limit is refused before any byte is read; counting the
    bytes as they arrive also stops a chunked upload that never declared its size. A body that
    sends nothing for `stall_timeout_s` is refused, so a slow client cannot hold a request open.
    `refuse` turns the error into the response (the app's one mapping of errors).
    """

    def __init__(
        self,
        app: ASGIApp,
        max_bytes: int,
        stall_timeout_s: float,
        refuse: Callable[[HeatskinError], Response],
    ) -> None:
        self.app, self.max_bytes, self.stall_timeout_s, self.refuse = app, max_bytes, stall_timeout_s, refuse

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT"):
            await self.app(scope, receive, send)
            return
        try:
            body = await self._read_body(scope, receive)
        except HeatskinError as exc:
            refusal = self.refuse(exc)
            refusal.headers["connection"] = "close"  # the rest of the body is not worth reading
            await refusal(scope, receive, send)
            return
        if body is None:
            return
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _read_body(self, scope: Scope, receive: Receive) -> bytes | None:
        """The whole body; None when the client went away. Raises TooLarge or BodyStalled."""
        if declared_length(scope) > self.max_bytes:
            raise too_large_error(self.max_bytes)
        chunks, size = [], 0
        while True:
            try:
                message = await asyncio.wait_for(receive(), self.stall_timeout_s)
            except TimeoutError:
                raise BodyStalled(f"the request body stalled: nothing arrived for {self.stall_timeout_s:g} s") from None
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                raise too_large_error(self.max_bytes)
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)


def declared_length(scope: Scope) -> int:
    """The request's Content-Length, 0 when absent (h11 has already refused a malformed one)."""
    for name, value in scope["headers"]:
        if name == b"content-length":
            return int(value)
    return 0


def too_large_error(max_bytes: int) -> TooLarge:
    return TooLarge(f"the upload is larger than this service's limit of {max_bytes // 2**20} MiB")


class HeaderTimeoutProtocol(H11Protocol):
    """uvicorn's HTTP/1.1 protocol, closing a connection whose request headers are slow to come.

    uvicorn only times out idle keep-alive connections; a client that sends one header byte
    at a time would otherwise hold a connection forever. The deadline runs from the connection
    (or the end of the previous response) until the request's headers are complete.
    """

    header_timeout_s: float = 10.0
    _header_deadline: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_deadline()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE and self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and self.conn.their_state is h11.IDLE:
            self._arm_header_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
        super().connection_lost(exc)

    def _arm_header_deadline(self) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
        self._header_deadline = self.loop.call_later(self.header_timeout_s, self._close_slow_connection)

    def _close_slow_connection(self) -> None:
        self._header_deadline = None
        if not self.transport.is_closing():
            self.transport.close()


def header_timeout_protocol(header_timeout_s: float) -> type[HeaderTimeoutProtocol]:
    """The protocol class for uvicorn's `http=` with this header deadline."""
    return type("HeaderTimeoutProtocol", (HeaderTimeoutProtocol,), {"header_timeout_s": header_timeout_s})


def check_rate(redis: Redis, client: str, per_minute: int) -> None:
    """Fixed one-minute windows per client; raises RateLimited with the seconds to wait."""
    now = time.time()
    window = int(now // RATE_WINDOW_S)
    key = keyspace.rate(client, window)
    count = redis.incr(key)
    if count == 1:
        redis.expire(key, RATE_WINDOW_S * 2)
    if count > per_minute:
        retry_after = math.ceil((window + 1) * RATE_WINDOW_S - now)
        raise RateLimited(f"too many submissions: at most {per_minute} a minute; retry in {retry_after} s", retry_after)
