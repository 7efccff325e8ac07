"""What routes need, as Annotated dependencies built from the app's state (no globals)."""

from typing import Annotated

from fastapi import Depends, Header, Request
from redis import Redis

from service import keys
from service.errors import Unauthorized
from service.settings import Settings
from service.storage import BlobStore


def _settings(request: Request) -> Settings:
    return request.app.state.settings


def _redis(request: Request) -> Redis:
    return request.app.state.redis


def _store(request: Request) -> BlobStore:
    return request.app.state.store


SettingsDep = Annotated[Settings, Depends(_settings)]
RedisDep = Annotated[Redis, Depends(_redis)]
StoreDep = Annotated[BlobStore, Depends(_store)]


def _key_name(
    request: Request, redis: RedisDep, settings: SettingsDep, x_api_key: Annotated[str | None, Header()] = None
) -> str | None:
    if x_api_key is None:
        return None
    name = keys.identify(redis, x_api_key, settings.api_key_hashes)
    if name is None:
        raise Unauthorized("the X-API-Key header holds no valid key")
    return name


def _client(request: Request, settings: SettingsDep, key_name: Annotated[str | None, Depends(_key_name)]) -> str:
    """Who is calling: "key:NAME", or "ip:ADDRESS" when no key is sent and none is required."""
    if key_name is not None:
        return f"key:{key_name}"
    if settings.require_api_key:
        raise Unauthorized("this service requires an X-API-Key header")
    return f"ip:{request.client.host if request.client else 'unknown'}"


def _keyed_client(key_name: Annotated[str | None, Depends(_key_name)]) -> str:
    if key_name is None:
        raise Unauthorized("the batch API requires an X-API-Key header")
    return f"key:{key_name}"


ClientDep = Annotated[str, Depends(_client)]
KeyNameDep = Annotated[str | None, Depends(_key_name)]
"""The name of the caller's API key, None without one: jobs made with a key belong to it."""
AUTHENTICATED = Depends(_client)
"""For routes that only need the caller checked: `dependencies=[AUTHENTICATED]`."""
KeyedClientDep = Annotated[str, Depends(_keyed_client)]
