"""What routes need, as Annotated dependencies built from the app's state (no globals)."""

import asyncio
from typing import Annotated

from fastapi import Depends, Header, Request
from redis import Redis

from service import keys
from service.errors import Unauthorized
from service.queue import JobChanges
from service.settings import Settings
from worker.storage import BlobStore


# async without awaiting: FastAPI runs a plain `def` dependency in its thread pool, a hop per request.
async def _settings(request: Request) -> Settings:
    return request.app.state.settings


async def _redis(request: Request) -> Redis:
    return request.app.state.redis


async def _store(request: Request) -> BlobStore:
    return request.app.state.store


async def _changes(request: Request) -> JobChanges:
    return request.app.state.changes


SettingsDep = Annotated[Settings, Depends(_settings)]
RedisDep = Annotated[Redis, Depends(_redis)]
StoreDep = Annotated[BlobStore, Depends(_store)]
ChangesDep = Annotated[JobChanges, Depends(_changes)]
"""Where requests that wait on a job hear of its changes."""


async def _owner(
    redis: RedisDep, settings: SettingsDep, x_api_key: Annotated[str | None, Header()] = None
) -> str | None:
    if x_api_key is None:
        return None
    owner = await asyncio.to_thread(keys.identify, redis, x_api_key, settings.api_key_hashes)
    if owner is None:
        raise Unauthorized("the X-API-Key header holds no valid key")
    return owner


async def _client(request: Request, settings: SettingsDep, owner: Annotated[str | None, Depends(_owner)]) -> str:
    """Who is calling: "key:OWNER_ID", or "ip:ADDRESS" when no key is sent and none is required."""
    if owner is not None:
        return f"key:{owner}"
    if settings.require_api_key:
        raise Unauthorized("this service requires an X-API-Key header")
    return f"ip:{request.client.host if request.client else 'unknown'}"


async def _keyed_client(owner: Annotated[str | None, Depends(_owner)]) -> str:
    if owner is None:
        raise Unauthorized("the batch API requires an X-API-Key header")
    return f"key:{owner}"


ClientDep = Annotated[str, Depends(_client)]
OwnerDep = Annotated[str | None, Depends(_owner)]
"""The owner id of the caller's API key (see keys.owner_id), None without one: jobs made with a key belong to it."""
AUTHENTICATED = Depends(_client)
"""For routes that only need the caller checked: `dependencies=[AUTHENTICATED]`."""
KeyedClientDep = Annotated[str, Depends(_keyed_client)]
