"""Accepting an upload: check it, store it, answer from the content cache, or queue it."""

import hashlib
import time
from typing import Any

from pydantic import ValidationError
from redis import Redis

from service import queue, records
from service.errors import Unprocessable
from service.records import JobRecord
from service.settings import Settings
from worker import formats, keyspace
from worker.errors import first_error
from worker.params import SkinParams
from worker.storage import BlobStore, resource_key, result_key, upload_key

ANONYMOUS_OWNER = "anonymous"
"""Cache scope of jobs made without a key (those jobs are open to whoever holds their id)."""
IDEMPOTENCY_TTL_S = 24 * 3600


def parse_params(text: str | None) -> SkinParams:
    """SkinParams from a JSON object; a 422 names the first bad field."""
    try:
        return SkinParams.model_validate_json(text or "{}")
    except ValidationError as exc:
        raise Unprocessable(first_error(exc, root="params")) from exc


def content_hash(
    mesh: tuple[str, bytes],
    skeleton: tuple[str, bytes] | None,
    params: SkinParams,
    resources: dict[str, bytes] | None = None,
) -> str:
    digest = hashlib.sha256()
    for part in (mesh, skeleton):
        if part is not None:
            digest.update(part[1])
            digest.update(b"\0")
    for uri, data in sorted((resources or {}).items()):
        digest.update(hashlib.sha256(uri.encode()).digest() + hashlib.sha256(data).digest())
    digest.update(params.model_dump_json().encode())
    return digest.hexdigest()


def create_job(
    redis: Redis,
    store: BlobStore,
    settings: Settings,
    mesh: tuple[str, bytes],
    skeleton: tuple[str, bytes] | None,
    params: SkinParams,
    batch_id: str | None = None,
    owner: str | None = None,
    resources: dict[str, bytes] | None = None,
) -> JobRecord:
    """Store and queue one skinning job (or copy a cached result); returns its record.

    `resources` (URI -> bytes) are the files a .gltf refers to, stored beside the mesh.

    A job with an `owner` (an API key's owner id) is visible to that key only, and the content
    cache answers an owner only with its own results: otherwise a hit would tell one key that
    another had already processed that exact file.
    """
    resources = resources or {}
    formats.check_upload(*mesh, role="mesh", limits=settings.limits, resources=resources)
    if skeleton is not None:
        formats.check_upload(*skeleton, role="skeleton", limits=settings.limits)
    settings.limits.check_resolution(params.resolution)
    uploads = {"mesh": mesh} | ({"skeleton": skeleton} if skeleton else {})
    record = JobRecord(
        id=queue.new_id(),
        created_at=time.time(),
        inputs={role: name for role, (name, _) in uploads.items()},
        resources=list(resources),
        params=params,
        batch_id=batch_id,
        owner=owner,
        content_hash=content_hash(mesh, skeleton, params, resources),
    )
    # Every job keeps its uploads, a cached one too: other formats are written from them on demand.
    for role, (_, data) in uploads.items():
        store.put(upload_key(record.id, role), data)
    for index, data in enumerate(resources.values()):
        store.put(resource_key(record.id, index), data)
    cache_key = keyspace.content_cache(owner or ANONYMOUS_OWNER, record.content_hash)
    cached_id = redis.get(cache_key)
    cached = records.load_job(redis, cached_id.decode()) if cached_id else None
    if cached is not None:
        view = queue.view(redis, cached)
        if view.status == "succeeded" and store.exists(result_key(cached.id, view.formats[0])):
            store.copy_prefix(f"results/{cached.id}", f"results/{record.id}")
            record = record.model_copy(
                update={
                    "status": "succeeded",
                    "finished_at": time.time(),
                    "report": view.report,
                    "formats": view.formats,
                    "cached_from": cached.id,
                }
            )
            records.save_job(redis, record)
            return record
    with redis.pipeline() as transaction:  # one round trip, and never a record without its queued job
        transaction.multi()  # explicitly, as RQ expects of a pipeline it is given
        records.save_job(transaction, record)
        queue.enqueue(redis, settings, record, pipeline=transaction)
        transaction.set(cache_key, record.id, ex=settings.result_ttl_s)
        transaction.execute()
    return record


def idempotent(redis: Redis, client: str, key: str | None, job_id: str | None = None) -> str | None:
    """With `job_id`: remember it for (client, key). Without: the job already made for them, if any."""
    if key is None:
        return None
    name = keyspace.idempotency(client, hashlib.sha256(key.encode()).hexdigest())
    if job_id is None:
        found = redis.get(name)
        return found.decode() if found else None
    redis.set(name, job_id, ex=IDEMPOTENCY_TTL_S, nx=True)
    return None


def describe(record: JobRecord) -> dict[str, Any]:
    """The 202 body for a new job."""
    return {"id": record.id, "status": record.status or "queued", "links": queue.links(record.id)}
