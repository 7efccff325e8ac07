"""Removing expired uploads and results, never the upload of a job still waiting or running."""

from redis import Redis

from service import queue
from worker.storage import BlobStore

ACTIVE = ("queued", "running")


def upload_in_use(redis: Redis, job_id: str) -> bool:
    """Whether a worker may still read the upload of `job_id` (queued, running, or waiting to be retried)."""
    record = queue.load_record(redis, job_id)
    return record is not None and queue.view(redis, record).status in ACTIVE


def sweep_expired(redis: Redis, store: BlobStore, ttl_s: float) -> None:
    """Delete results and uploads older than `ttl_s` seconds.

    An upload is aged from when it arrived, so a job queued behind a long backlog (or on a
    service with a short TTL) can outlive it: those uploads stay until the job has ended.
    """
    store.remove_older_than("results", ttl_s)
    store.remove_older_than("uploads", ttl_s, keep=lambda job_id: upload_in_use(redis, job_id))
