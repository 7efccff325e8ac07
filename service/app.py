"""create_app(settings): the FastAPI application, built from its arguments."""

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from redis import Redis
from redis.exceptions import RedisError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import queue
from service.cleanup import sweep_expired
from service.errors import RateLimited, http_status
from service.limits import BodySizeLimit
from service.routes import batches, health, jobs, page
from service.settings import Settings
from worker.errors import HeatskinError, first_error
from worker.storage import StoreUnavailable, open_store

log = logging.getLogger("heatskin")


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


def heatskin_error_response(exc: HeatskinError) -> JSONResponse:
    headers = {"Retry-After": str(exc.retry_after_s)} if isinstance(exc, RateLimited) else None
    return error_response(http_status(exc), exc.code, exc.message, headers)


async def _janitor(app: FastAPI) -> None:
    """Retry or fail jobs of dead workers, and remove expired uploads and results."""
    settings: Settings = app.state.settings
    interrupted = False
    while True:
        try:
            await asyncio.to_thread(queue.sweep_dead_workers, app.state.redis, interrupted)
            interrupted = False
            await asyncio.to_thread(sweep_expired, app.state.redis, app.state.store, settings.result_ttl_s)
        except RedisError as exc:  # the sweep must outlive Redis going away and coming back
            log.warning("cleanup sweep skipped: Redis unavailable (%s)", exc)
            interrupted = True
        except StoreUnavailable as exc:  # and the object store doing the same
            log.warning("cleanup sweep skipped: %s", exc.message)
        except Exception:  # and a passing disk error
            log.exception("cleanup sweep failed")
        await asyncio.sleep(settings.cleanup_interval_s)


def create_app(settings: Settings, redis: Redis | None = None) -> FastAPI:
    """The HTTP API over `redis` (default: settings.redis_url) and the blob store settings.store_url names."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.changes = queue.JobChanges(queue.connect_async(settings))  # here: it belongs to this event loop
        task = asyncio.create_task(_janitor(app))
        yield
        task.cancel()
        await app.state.changes.aclose()

    app = FastAPI(
        title="Heatskin",
        version="0.1.0",
        lifespan=lifespan,
        description="Automatic skin weights by volumetric heat diffusion.",
        docs_url=None,  # served by routes/page.py from local Swagger UI files; ReDoc would need a CDN
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.redis = redis or queue.connect(settings)
    app.state.store = open_store(settings.store_url)
    for router in (jobs.router, batches.router, health.router, page.router):
        app.include_router(router)
    app.mount("/static", StaticFiles(directory=page.WEB_DIR), name="static")
    if settings.web_vendor_dir.is_dir():
        app.mount("/vendor/three", StaticFiles(directory=settings.web_vendor_dir), name="three")
    else:
        log.warning(
            "three.js not found at %s: the page's 3D preview will not load (run npm install)", settings.web_vendor_dir
        )
    if settings.docs_vendor_dir.is_dir():
        app.mount("/vendor/swagger-ui", StaticFiles(directory=settings.docs_vendor_dir), name="swagger-ui")
    else:
        log.warning("Swagger UI not found at %s: /docs will not render (run npm install)", settings.docs_vendor_dir)

    @app.exception_handler(HeatskinError)
    async def heatskin_error(request: Request, exc: HeatskinError) -> JSONResponse:
        return heatskin_error_response(exc)

    @app.exception_handler(StoreUnavailable)
    async def store_unavailable(request: Request, exc: StoreUnavailable) -> JSONResponse:
        log.warning("blob store unavailable: %s", exc.message)
        return error_response(
            http_status(exc),
            exc.code,
            "the file store is unavailable for a moment; retry shortly",
            {"Retry-After": str(settings.redis_retry_after_s)},
        )

    @app.exception_handler(RedisError)
    async def redis_unavailable(request: Request, exc: RedisError) -> JSONResponse:
        log.warning("Redis unavailable: %s", exc)
        return error_response(
            503,
            "redis_unavailable",
            "the job queue (Redis) is unavailable for a moment; retry shortly",
            {"Retry-After": str(settings.redis_retry_after_s)},
        )

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, "invalid_request", first_error(exc))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_response(exc.status_code, "http_error", str(exc.detail))

    app.add_middleware(
        BodySizeLimit,
        max_bytes=settings.max_upload_bytes,
        stall_timeout_s=settings.body_stall_timeout_s,
        refuse=heatskin_error_response,
    )
    return app
