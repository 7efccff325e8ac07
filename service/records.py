"""The records the service keeps in Redis for each job and batch, typed, under the keys of
`worker.keyspace`. What a worker reports lives in the RQ job's meta (`worker.jobs.JobOutcome`);
`service.queue.view` combines the two into what a client sees."""

from typing import Literal

from pydantic import BaseModel
from redis import Redis
from redis.client import Pipeline

from worker import keyspace
from worker.jobs import JobError
from worker.params import SkinParams
from worker.report import Report

Status = Literal["queued", "running", "succeeded", "failed", "canceled"]
TERMINAL: tuple[Status, ...] = ("succeeded", "failed", "canceled")
ACTIVE: tuple[Status, ...] = ("queued", "running")


class JobRecord(BaseModel):
    id: str
    created_at: float
    inputs: dict[str, str]
    """Upload role ("mesh", "skeleton") -> the file's name as uploaded."""
    resources: list[str] = []
    """URIs of the files a .gltf refers to (`worker.storage.resource_key` holds the n-th)."""
    params: SkinParams
    content_hash: str
    batch_id: str | None = None
    owner: str | None = None
    """The owner id of the API key that made the job; None for a job made without a key."""
    status: Status | None = None
    """Set where the record itself decides the status (canceled, or answered from the cache);
    otherwise the RQ job says."""
    finished_at: float | None = None
    report: Report | None = None
    formats: list[str] = []
    cached_from: str | None = None


class BatchEntry(BaseModel):
    input: str
    """The file's name, distinct within the batch (the result's name comes from it)."""
    path: str | None = None
    """Where the file was in the upload (its folders in a zip or a folder batch); none in batches
    recorded before paths were kept."""
    job_id: str | None
    status: Literal["skipped", "failed"] | None = None
    """Only for an entry that never became a job: "skipped" (no model) or "failed" (refused)."""
    error: JobError | None = None


class BatchRecord(BaseModel):
    id: str
    created_at: float
    owner: str | None
    entries: list[BatchEntry]


def save_job(redis: Redis | Pipeline, record: JobRecord) -> None:
    redis.set(keyspace.job_record(record.id), record.model_dump_json())


def load_job(redis: Redis, job_id: str) -> JobRecord | None:
    raw = redis.get(keyspace.job_record(job_id))
    return JobRecord.model_validate_json(raw) if raw else None


def save_batch(redis: Redis, batch: BatchRecord) -> None:
    redis.set(keyspace.batch_record(batch.id), batch.model_dump_json())


def load_batch(redis: Redis, batch_id: str) -> BatchRecord | None:
    raw = redis.get(keyspace.batch_record(batch_id))
    return BatchRecord.model_validate_json(raw) if raw else None
