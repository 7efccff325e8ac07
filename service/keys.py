"""API keys: stored only as SHA-256 digests, compared in constant time, never logged.

A key's identity (its *owner id*, which jobs, batches, rate limits and the content cache are
scoped to) is derived from its digest, not its name: two keys never share one, a key listed in
HEATSKIN_API_KEY_HASHES has its own, and a name revoked and added again is a new owner that
cannot see the old key's jobs.
"""

import hashlib
import hmac
import secrets

from redis import Redis

from worker import keyspace

KEY_BYTES = 24
OWNER_ID_HEX = 16
"""Hex digits of the digest that make an owner id (64 bits: no two keys collide in practice)."""


def digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def owner_id(key_digest: str) -> str:
    """The identity of the key with this SHA-256 hex digest, e.g. "key_3f9a0c...".

    A prefix of the digest of a random 192-bit key: stable for that key, revealing nothing.
    """
    return "key_" + key_digest[:OWNER_ID_HEX]


def add(redis: Redis, name: str) -> str:
    """Create a key called `name` (replacing any key of that name); returns the key itself, which is not stored."""
    key = "hsk_" + secrets.token_urlsafe(KEY_BYTES)
    redis.hset(keyspace.API_KEYS, name, digest(key))
    return key


def names(redis: Redis) -> list[str]:
    return sorted(n.decode() for n in redis.hkeys(keyspace.API_KEYS))


def revoke(redis: Redis, name: str) -> bool:
    return bool(redis.hdel(keyspace.API_KEYS, name))


def identify(redis: Redis, key: str, configured: list[str]) -> str | None:
    """The owner id of `key` if it is a stored or configured key, else None.

    Every stored digest is compared (in constant time each), so the answer takes as long
    whichever key matches.
    """
    presented = digest(key)
    stored = [d.decode() for d in redis.hvals(keyspace.API_KEYS)]
    matches = [hmac.compare_digest(presented, known) for known in stored + configured]
    return owner_id(presented) if any(matches) else None
