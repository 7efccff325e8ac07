"""The RQ queues, and the status a client sees.

A job's own fields (inputs, params, times, batch) live in its record (`service.records`); what
the worker reports (stage, progress, report, error) lives in the RQ job's meta
(`worker.jobs.JobOutcome`). RQ jobs carry a `JobPayload`: ids and file names, never mesh bytes.
"""

import asyncio
import contextlib
import os
import socket
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from datetime import timedelta
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from redis import Redis
from redis import asyncio as aioredis
from redis.backoff import ExponentialBackoff
from redis.client import Pipeline
from redis.exceptions import RedisError
from redis.retry import Retry as RedisRetry
from rq import Queue, Retry, Worker
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry
from rq.serializers import JSONSerializer
from rq.utils import now

from service import records
from service.records import JobRecord, Status
from service.settings import Settings
from worker import jobs, keyspace
from worker.jobs import JobError, JobOutcome, JobPayload
from worker.params import SkinParams
from worker.report import Report

RETRIES_AFTER_WORKER_DEATH = 1
STATUS_GRACE_S = 7 * 24 * 3600
"""RQ keeps a job's status this long after its result expired, so clients get 410, not 404."""

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"
API_REDIS_RETRIES = 1
"""Retries of one API call to Redis: enough for a pooled connection that a Redis restart closed."""
WORKER_REDIS_RETRIES = 10
"""Retries of a worker's call to Redis, about 13 s in all: a running job outlasts a Redis restart."""
CHANGE_RECHECK_S = 1.0
"""A client waiting on a job looks at it at least this often: a notice can be lost (a worker
killed outright announces nothing) and a queued job's place moves with other jobs' starts."""
MAX_LISTENERS = 512
"""Requests that listen for job changes at once (held status requests and event streams), each
on a Redis connection of its own; Redis takes 10,000 clients by default."""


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
    params: SkinParams
    error: JobError | None
    report: Report | None
    formats: list[str]
    links: dict[str, str]


def links(job_id: str) -> dict[str, str]:
    """Where a client finds a job, follows it and downloads its result."""
    base = f"/v1/jobs/{job_id}"
    return {"self": base, "events": f"{base}/events", "result": f"{base}/result"}


def connect(settings: Settings, retries: int = API_REDIS_RETRIES) -> Redis:
    """A client of settings.redis_url whose every call gives up after the configured timeouts.

    Redis being away must cost a request seconds, not the event loop or a thread forever.
    """
    return Redis.from_url(
        settings.redis_url or DEFAULT_REDIS_URL,
        socket_timeout=settings.redis_socket_timeout_s,
        socket_connect_timeout=settings.redis_connect_timeout_s,
        retry=RedisRetry(ExponentialBackoff(cap=2.0, base=0.1), retries),
    )


def connect_async(settings: Settings) -> aioredis.Redis:
    """An asyncio client of settings.redis_url, for requests that wait on a job's changes (each
    holds a connection while it listens, and no thread)."""
    return aioredis.Redis.from_url(
        settings.redis_url or DEFAULT_REDIS_URL,
        socket_timeout=settings.redis_socket_timeout_s,
        socket_connect_timeout=settings.redis_connect_timeout_s,
    )


class JobChanges:
    """Where requests hear of a job's changes (`worker.jobs.announce_change`): an asyncio Redis
    client, and a cap of MAX_LISTENERS on how many listen at once. Each listener holds a Redis
    connection; past the cap a request waits out its rechecks instead (every CHANGE_RECHECK_S),
    so held requests and event streams cannot use up Redis's connections."""

    def __init__(self, redis: aioredis.Redis, max_listeners: int | None = None) -> None:
        self.redis = redis
        self.listeners = asyncio.Semaphore(MAX_LISTENERS if max_listeners is None else max_listeners)

    @contextlib.asynccontextmanager
    async def listen(self, job_id: str) -> AsyncIterator[Callable[[float], Awaitable[None]]]:
        """Within the block, ``await changed(timeout)`` returns at the job's next notice or after
        `timeout` seconds, at most CHANGE_RECHECK_S; the caller then reads the job again, as a
        notice carries nothing. It is listening when the block starts, so no notice after the
        caller's first look is missed.

        While Redis is away, `changed` waits out its timeout and subscribes again on its next
        call: a listener never fails its request or its event stream; the caller's own reads say
        what Redis says."""
        if self.listeners.locked():

            async def recheck(timeout: float) -> None:
                await asyncio.sleep(max(0.0, min(timeout, CHANGE_RECHECK_S)))

            yield recheck
            return
        async with self.listeners:
            pubsub = self.redis.pubsub(ignore_subscribe_messages=True)
            subscribed = False

            async def changed(timeout: float) -> None:
                nonlocal subscribed
                timeout = max(0.0, min(timeout, CHANGE_RECHECK_S))
                try:
                    if not subscribed:
                        await pubsub.subscribe(keyspace.job_changes(job_id))
                        subscribed = True
                    await pubsub.get_message(timeout=timeout)
                except RedisError:
                    subscribed = False
                    await asyncio.sleep(timeout)

            try:
                await changed(0.0)
                yield changed
            finally:
                with contextlib.suppress(RedisError):
                    await pubsub.aclose()

    async def aclose(self) -> None:
        await self.redis.aclose()


def new_id() -> str:
    return uuid.uuid4().hex


def queues(redis: Redis) -> list[Queue]:
    """The queues in the order workers serve them."""
    names = (keyspace.SINGLE_QUEUE, keyspace.BATCH_QUEUE)
    return [Queue(name, connection=redis, serializer=JSONSerializer) for name in names]


def enqueue(redis: Redis, settings: Settings, record: JobRecord, pipeline: Pipeline | None = None) -> None:
    """Queue the skinning of a stored upload (as part of `pipeline`, when given, which the caller executes)."""
    payload = JobPayload(
        job_id=record.id,
        store=settings.store_url,
        inputs=record.inputs,
        resources=record.resources,
        params=record.params,
        limits=settings.limits,
    )
    queue = queues(redis)[1 if record.batch_id else 0]
    queue.enqueue(
        jobs.run_job,
        args=(payload.model_dump(mode="json"),),
        job_id=record.id,
        job_timeout=settings.timeout_for(record.params.resolution),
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


EXPIRED = "this job is too old: its status and result were removed"
WORKER_FAILED = "the job stopped unexpectedly: the worker crashed, ran out of memory or hit the time limit"


def view(redis: Redis, record: JobRecord) -> JobView:
    """Combine the record, the RQ job and its meta into the client's view."""
    job_id = record.id
    fields: dict[str, Any] = {
        "id": job_id,
        "status": record.status or "failed",
        "progress": 1.0 if record.status == "succeeded" else 0.0,
        "stage": None,
        "queue_position": None,
        "created_at": record.created_at,
        "started_at": None,
        "finished_at": record.finished_at,
        "params": record.params,
        "error": None,
        "report": record.report,
        "formats": record.formats,
        "links": links(job_id),
    }
    job = None if record.status else _fetch(redis, job_id)
    if job is None:
        if not record.status:
            fields["error"] = JobError(code="expired", message=EXPIRED)
        return JobView(**fields)
    outcome = JobOutcome.model_validate(job.get_meta(refresh=True))
    fields.update(
        progress=outcome.progress,
        stage=outcome.stage,
        started_at=job.started_at.timestamp() if job.started_at else None,
        finished_at=job.ended_at.timestamp() if job.ended_at else None,
        report=outcome.report,
        formats=outcome.formats,
        error=outcome.error,
    )
    rq_status = job.get_status(refresh=False)
    if rq_status == JobStatus.FINISHED:
        fields["status"] = "failed" if fields["error"] else "succeeded"
    elif rq_status == JobStatus.FAILED:
        fields.update(status="failed", error=JobError(code="worker_failed", message=WORKER_FAILED))
    elif rq_status in (JobStatus.CANCELED, JobStatus.STOPPED):
        fields["status"] = "canceled"
    elif rq_status == JobStatus.STARTED:
        fields["status"] = "running"
    else:
        queue = Queue(job.origin, connection=redis, serializer=JSONSerializer)
        fields.update(status="queued", progress=0.0, queue_position=queue.get_job_position(job_id))
    return JobView(**fields)


def cancel(redis: Redis, record: JobRecord) -> None:
    """Stop a queued or running job; its record says canceled from then on."""
    job = _fetch(redis, record.id)
    if job is not None:
        if job.get_status() == JobStatus.STARTED:
            with contextlib.suppress(InvalidJobOperation):
                send_stop_job_command(redis, job.id, serializer=JSONSerializer)
        else:
            with contextlib.suppress(InvalidJobOperation):
                job.cancel()
    records.save_job(redis, record.model_copy(update={"status": "canceled", "finished_at": time.time()}))
    jobs.announce_change(redis, record.id)


def sweep_dead_workers(redis: Redis, after_interrupted_sweep: bool = False) -> None:
    """Retry or fail jobs whose worker stopped heartbeating (killed, out of memory).

    RQ's sweep holds a lock that expires only after 5 minutes; a sweep cut off by a Redis error
    can leave it behind. `after_interrupted_sweep` removes it first (at worst this lets a
    concurrent sweep of another process run twice, which skips jobs already handled).
    """
    for queue in queues(redis):
        registry = StartedJobRegistry(queue=queue)
        if after_interrupted_sweep:
            redis.delete(registry.cleanup_lock_key)
        registry.cleanup()


def pid_alive(pid: int) -> bool:
    """Whether process `pid` of this machine runs (a zombie waiting to be reaped does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    with contextlib.suppress(OSError, IndexError):
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")
    return True


class WorkerRecord(Worker):
    """A worker's registration, read with the caller's Redis client left as it is.

    RQ's Worker raises the socket timeout of its client's pool to outlast a blocking dequeue
    (minutes); on the API's client that would let a stalled Redis hold a request that long.
    """

    def _set_connection(self, connection: Redis) -> Redis:
        return connection


def _alive(worker: Worker, heartbeat_ttl_s: float) -> bool:
    """Fresh heartbeat, and a running process when the worker is on this machine.

    RQ keeps the registration of a killed worker until it expires, minutes later.
    """
    fresh = worker.last_heartbeat is not None and now() - worker.last_heartbeat < timedelta(seconds=heartbeat_ttl_s)
    return fresh and (worker.hostname != socket.gethostname() or not worker.pid or pid_alive(worker.pid))


def live_workers(redis: Redis, heartbeat_ttl_s: float) -> int:
    workers = WorkerRecord.all(connection=redis, serializer=JSONSerializer)
    return sum(_alive(worker, heartbeat_ttl_s) for worker in workers)


def _abandon(redis: Redis, job_id: str) -> None:
    """Mark the executions of `job_id` as expired, so the next sweep retries or fails the job now."""
    for queue in queues(redis):
        registry = StartedJobRegistry(queue=queue)
        for member in redis.zrange(registry.key, 0, -1):
            if member.decode().startswith(f"{job_id}:"):
                redis.zadd(registry.key, {member: 0}, xx=True)


def bury_dead_local_workers(redis: Redis, pids: set[int] | None = None) -> int:
    """Unregister workers of this machine whose process is gone (only those of `pids`, when given);
    the next sweep retries or fails their jobs.

    Without this a killed worker's job waits for its heartbeat to expire (over a minute). On a
    shared Redis, workers of another container can share this hostname with pids of their own, so
    the caller names its own. Returns how many workers were buried.
    """
    buried = 0
    for worker in WorkerRecord.all(connection=redis, serializer=JSONSerializer):
        ours = pids is None or worker.pid in pids
        if ours and worker.hostname == socket.gethostname() and worker.pid and not pid_alive(worker.pid):
            job_id = worker.get_current_job_id()
            if job_id:
                _abandon(redis, job_id)
            worker.register_death()
            buried += 1
    return buried
