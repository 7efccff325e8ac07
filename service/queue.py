"""Job records, the RQ queues, and the status a client sees.

A job's own fields (inputs, params, times, batch) live in a small JSON record in Redis; what
the worker reports (stage, progress, report, error) lives in the RQ job's meta. RQ jobs carry
ids and file names, never mesh bytes.
"""

import contextlib
import json
import time
import uuid
from typing import Any, Literal

from pydantic import BaseModel
from redis import Redis
from redis.client import Pipeline
from rq import Queue, Retry
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry
from rq.serializers import JSONSerializer

from service.settings import Settings

SINGLE_QUEUE = "heatskin"
"""Uploads from people and tools; workers drain it before the batch queue."""
BATCH_QUEUE = "heatskin-batch"
RETRIES_AFTER_WORKER_DEATH = 1
RECORD_KEY = "heatskin:job:{}"
STATUS_GRACE_S = 7 * 24 * 3600
"""RQ keeps a job's status this long after its result expired, so clients get 410, not 404."""

Status = Literal["queued", "running", "succeeded", "failed", "canceled"]


class JobError(BaseModel):
    code: str
    message: str


class JobView(BaseModel):
    """What GET /v1/jobs/{id} answers."""

    id: str
    status: Status
    progress: float
    stage: str | None
    queue_position: int | None
    created_at: float
    started_at: float | None
    finished_at: float | None
    params: dict[str, Any]
    error: JobError | None
    report: dict[str, Any] | None
    formats: list[str]
    links: dict[str, str]


def links(job_id: str) -> dict[str, str]:
    """Where a client finds a job, follows it and downloads its result."""
    base = f"/v1/jobs/{job_id}"
    return {"self": base, "events": f"{base}/events", "result": f"{base}/result"}


def new_id() -> str:
    return uuid.uuid4().hex


def queues(redis: Redis) -> list[Queue]:
    """The queues in the order workers serve them."""
    return [Queue(name, connection=redis, serializer=JSONSerializer) for name in (SINGLE_QUEUE, BATCH_QUEUE)]


def save_record(redis: Redis, record: dict[str, Any]) -> None:
    redis.set(RECORD_KEY.format(record["id"]), json.dumps(record))


def load_record(redis: Redis, job_id: str) -> dict[str, Any] | None:
    raw = redis.get(RECORD_KEY.format(job_id))
    return json.loads(raw) if raw else None


def enqueue(
    redis: Redis, settings: Settings, record: dict[str, Any], batch: bool = False, pipeline: Pipeline | None = None
) -> None:
    """Queue the skinning of a stored upload (as part of `pipeline`, when given, which the caller executes)."""
    limits = settings.limits.model_dump()
    queue = queues(redis)[1 if batch else 0]
    queue.enqueue(
        "worker.jobs.run_job",
        args=(record["id"], str(settings.data_dir / "blobs"), record["inputs"], record["params"], limits),
        job_id=record["id"],
        job_timeout=settings.timeout_for(record["params"].get("resolution", 128)),
        result_ttl=settings.result_ttl_s + STATUS_GRACE_S,
        failure_ttl=settings.result_ttl_s + STATUS_GRACE_S,
        retry=Retry(max=RETRIES_AFTER_WORKER_DEATH),
        pipeline=pipeline,
    )


def _fetch(redis: Redis, job_id: str) -> Job | None:
    try:
        return Job.fetch(job_id, connection=redis, serializer=JSONSerializer)
    except NoSuchJobError:
        return None


WORKER_FAILED = "the job stopped unexpectedly: the worker crashed, ran out of memory or hit the time limit"


def view(redis: Redis, record: dict[str, Any]) -> JobView:
    """Combine the record, the RQ job and its meta into the client's view."""
    job_id = record["id"]
    fields: dict[str, Any] = {
        "id": job_id,
        "status": record.get("status") or "failed",
        "progress": 0.0,
        "stage": None,
        "queue_position": None,
        "created_at": record["created_at"],
        "started_at": None,
        "finished_at": record.get("finished_at"),
        "params": record["params"],
        "error": record.get("error"),
        "report": record.get("report"),
        "formats": record.get("formats", []),
        "links": links(job_id),
    }
    job = None if record.get("status") else _fetch(redis, job_id)
    if job is None and not record.get("status"):
        fields["error"] = {"code": "expired", "message": "this job is too old: its status and result were removed"}
    if job is None:
        if fields["status"] == "succeeded":
            fields["progress"] = 1.0
        return JobView(**fields)
    meta = job.get_meta(refresh=True)
    fields.update(
        progress=float(meta.get("progress", 0.0)),
        stage=meta.get("stage"),
        started_at=job.started_at.timestamp() if job.started_at else None,
        finished_at=job.ended_at.timestamp() if job.ended_at else None,
        report=meta.get("report"),
        formats=meta.get("formats", []),
        error=meta.get("error"),
    )
    rq_status = job.get_status(refresh=False)
    if rq_status == JobStatus.FINISHED:
        fields["status"] = "failed" if fields["error"] else "succeeded"
    elif rq_status == JobStatus.FAILED:
        fields.update(status="failed", error={"code": "worker_failed", "message": WORKER_FAILED})
    elif rq_status in (JobStatus.CANCELED, JobStatus.STOPPED):
        fields["status"] = "canceled"
    elif rq_status == JobStatus.STARTED:
        fields["status"] = "running"
    else:
        queue = Queue(job.origin, connection=redis, serializer=JSONSerializer)
        fields.update(status="queued", progress=0.0, queue_position=queue.get_job_position(job_id))
    return JobView(**fields)


def cancel(redis: Redis, record: dict[str, Any]) -> None:
    """Stop a queued or running job; its record says canceled from then on."""
    job = _fetch(redis, record["id"])
    if job is not None:
        if job.get_status() == JobStatus.STARTED:
            with contextlib.suppress(InvalidJobOperation):
                send_stop_job_command(redis, job.id, serializer=JSONSerializer)
        else:
            with contextlib.suppress(InvalidJobOperation):
                job.cancel()
    save_record(redis, record | {"status": "canceled", "finished_at": time.time()})


def sweep_dead_workers(redis: Redis) -> None:
    """Retry or fail jobs whose worker stopped heartbeating (killed, out of memory)."""
    for queue in queues(redis):
        StartedJobRegistry(queue=queue).cleanup()


def live_workers(redis: Redis) -> int:
    from rq import Worker

    return len(Worker.all(connection=redis))
