"""API keys: stored only as SHA-256 digests, compared in constant time, never logged."""

import hashlib
import hmac
import secrets

from redis import Redis

KEYS_HASH = "heatskin:api_keys"
"""Redis hash: key name -> SHA-256 hex digest."""
KEY_BYTES = 24


def digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def add(redis: Redis, name: str) -> str:
    """Create a key called `name`; returns the key itself, which is not stored."""
    key = "hsk_" + secrets.token_urlsafe(KEY_BYTES)
    redis.hset(KEYS_HASH, name, digest(key))
    return key


def names(redis: Redis) -> list[str]:
    return sorted(n.decode() for n in redis.hkeys(KEYS_HASH))


def revoke(redis: Redis, name: str) -> bool:
    return bool(redis.hdel(KEYS_HASH, name))


def identify(redis: Redis, key: str, configured: list[str]) -> str | None:
    """The name of the key (or "configured") if it is valid, else None."""
    presented = digest(key)
    match = None
    for name, stored in redis.hgetall(KEYS_HASH).items():
        if hmac.compare_digest(presented, stored.decode()):
            match = name.decode()
    for stored in configured:
        if hmac.compare_digest(presented, stored):
            match = match or "configured"
    return match
