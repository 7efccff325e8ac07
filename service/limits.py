"""Abuse limits: request body size counted while streaming, and per-client rate limits."""

import math
import time

from redis import Redis
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import RateLimited, TooLarge

RATE_KEY = "heatskin:rate:{}:{}"
RATE_WINDOW_S = 60


class BodySizeLimit:
    """ASGI middleware: reads the body of POST/PUT requests, refusing it past `max_bytes`.

    Counting the bytes as they arrive, rather than trusting Content-Length, also stops a
    chunked upload that never declared its size.
    """

    def __init__(self, app: ASGIApp, max_bytes: int, on_too_large: ASGIApp) -> None:
        self.app, self.max_bytes, self.on_too_large = app, max_bytes, on_too_large

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT"):
            await self.app(scope, receive, send)
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                scope["heatskin.too_large"] = self.max_bytes
                await self.on_too_large(scope, receive, send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


def too_large_error(max_bytes: int) -> TooLarge:
    return TooLarge(f"the upload is larger than this service's limit of {max_bytes // 2**20} MiB")


def check_rate(redis: Redis, client: str, per_minute: int) -> None:
    """Fixed one-minute windows per client; raises RateLimited with the seconds to wait."""
    now = time.time()
    window = int(now // RATE_WINDOW_S)
    key = RATE_KEY.format(client, window)
    count = redis.incr(key)
    if count == 1:
        redis.expire(key, RATE_WINDOW_S * 2)
    if count > per_minute:
        retry_after = math.ceil((window + 1) * RATE_WINDOW_S - now)
        raise RateLimited(f"too many submissions: at most {per_minute} a minute; retry in {retry_after} s", retry_after)
