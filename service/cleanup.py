"""Removing expired uploads and results, never the upload of a job still waiting, running or
holding a result (other formats of a result are written from its upload when first downloaded)."""

from redis import Redis

from service import queue, records
from service.records import ACTIVE
from worker.storage import BlobStore, weights_key


def upload_in_use(redis: Redis, job_id: str) -> bool:
    """Whether a worker may still read the upload of `job_id` (queued, running, or waiting to be retried)."""
    record = records.load_job(redis, job_id)
    return record is not None and queue.view(redis, record).status in ACTIVE


def sweep_expired(redis: Redis, store: BlobStore, ttl_s: float) -> None:
    """Delete results and uploads older than `ttl_s` seconds.

    An upload is aged from when it arrived, so a job queued behind a long backlog (or on a
    service with a short TTL) can outlive it: those uploads stay until the job has ended, and
    then as long as its result.
    """
    store.remove_older_than("results", ttl_s)
    store.remove_older_than(
        "uploads", ttl_s, keep=lambda job_id: store.exists(weights_key(job_id)) or upload_in_use(redis, job_id)
    )
