"""RQ entry point: fetch the inputs, skin them along the one path (`worker.local`), store the
result in the format the asset came in plus the weights, from which the service writes any
other format when it is first downloaded.

What travels: the job's `JobPayload` as RQ's one argument, and its `JobOutcome` in the RQ job's
meta (stage and progress while it runs). A bad asset is a finished job with an error, not an
exception, so RQ does not retry what cannot succeed.
"""

import contextlib
import json
import logging
import resource
from typing import Any

from pydantic import BaseModel, ConfigDict
from redis import Redis
from redis.exceptions import RedisError
from rq import get_current_job
from threadpoolctl import threadpool_limits

from worker import keyspace
from worker.errors import HeatskinError, LimitExceeded
from worker.limits import Limits
from worker.local import pack_weights, skin_files
from worker.params import SkinParams
from worker.report import Report
from worker.storage import BlobStore, open_store, resource_key, result_key, upload_key, weights_key

ADDRESS_SPACE_FACTOR = 1.5
"""Address space a job may reserve per MiB of its memory limit: the estimate is no exact science."""
ADDRESS_SPACE_BASE_MB = 2048
"""Address space of the interpreter with numpy and scipy loaded (0.5 GiB measured), with room."""
BLAS_THREADS_PER_JOB = 1
"""OpenBLAS threads a work horse runs: each worker runs one job at a time, a worker per core, so
OpenBLAS's default of a thread per core oversubscribes the cores. On 2 cores at load 3-4 the studio
character at 128 took 1.93 s in a forked horse with the default (1.68 s in process), 1.19 s with
one thread (1.17 s); at load 2.7 the two were within noise (1.11 and 1.15 s forked)."""
OUT_OF_MEMORY = "the job ran out of memory; ask for a lower resolution or send a smaller mesh"
log = logging.getLogger("heatskin.worker")


class JobPayload(BaseModel):
    """Everything a worker needs to run one job (the upload's bytes stay in the store)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    job_id: str
    store: str
    """Where the blobs are, as open_store takes it: ``s3://bucket/prefix`` or a local blob directory."""
    inputs: dict[str, str]
    """Upload role ("mesh", "skeleton") -> the file's name as uploaded."""
    resources: list[str] = []
    """URIs of the files a .gltf refers to, as it writes them; the n-th is stored at `resource_key(job_id, n)`."""
    params: SkinParams
    limits: Limits


class JobError(BaseModel):
    code: str
    message: str


class JobOutcome(BaseModel):
    """What a job reports in its RQ meta: progress while it runs, then the outcome."""

    model_config = ConfigDict(extra="ignore")

    stage: str | None = None
    progress: float = 0.0
    report: Report | None = None
    error: JobError | None = None
    formats: list[str] = []
    """Every format the result can be downloaded in; the first is stored, the others written on demand."""


def preload(store_url: str) -> None:
    """Import everything a job uses, in the worker before it forks a work horse: the horse
    inherits the modules and pays no imports (numpy, scipy and trimesh take about
    0.5 s to import, more than the solve of a small character). The engine itself is imported
    with this module; trimesh only when a plain mesh arrives. Opening the store once does the
    same for an S3 store's boto3 (about 1 s to import and load the S3 model). The horses inherit
    the BLAS thread limit too, and what the warm-up job set up."""
    import trimesh  # noqa: F401

    threadpool_limits(BLAS_THREADS_PER_JOB)  # as a call, not a context: it holds for the process

    open_store(store_url)
    _warm_up()


WARM_UP_OBJ = (
    "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 4))
    + "f 1 2 4\nf 1 4 3\nf 5 7 8\nf 5 8 6\nf 1 5 6\nf 1 6 2\nf 3 4 8\nf 3 8 7\nf 1 3 7\nf 1 7 5\nf 2 6 8\nf 2 8 4\n"
).encode()
"""A 1 x 1 x 4 box, as OBJ."""
WARM_UP_SKELETON = json.dumps(
    {
        "joints": [
            {"name": "lower", "head": [0.5, 0.5, 0.2]},
            {"name": "upper", "parent": "lower", "head": [0.5, 0.5, 2.0]},
            {"name": "top", "parent": "upper", "head": [0.5, 0.5, 3.8]},
        ]
    }
).encode()
WARM_UP_RESOLUTION = 48


def _warm_up() -> None:
    """Skin a small box once before any horse is forked, so that what the engine sets up on its
    first run (lazily loaded extension modules, numpy's and scipy's first-call caches, the
    allocator's arenas) is the worker's, inherited by every horse rather than redone in each:
    a forked RiggedSimple job took 12,500 page faults and 0.170 s of CPU without it, 6,600 and
    0.154 s after it."""
    skin_files(
        ("warm-up.obj", WARM_UP_OBJ),
        SkinParams(resolution=WARM_UP_RESOLUTION),
        skeleton=("warm-up.json", WARM_UP_SKELETON),
    )


def _cap_address_space(limits: Limits) -> None:
    """Make an allocation past the job's memory limit (with room for the interpreter) a MemoryError,
    which fails this job with its reason, rather than an out-of-memory kill of the whole worker.

    run_job runs in a work horse, which lifts the cap again when the job ends (`SupervisedWorker`).
    """
    cap = int((limits.max_job_memory_mb * ADDRESS_SPACE_FACTOR + ADDRESS_SPACE_BASE_MB) * 2**20)
    with contextlib.suppress(ValueError, OSError, AttributeError):  # not Linux, or a lower hard limit
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        if soft == resource.RLIM_INFINITY or soft > cap:
            resource.setrlimit(resource.RLIMIT_AS, (cap, hard))


def stored_inputs(store: BlobStore, job_id: str, inputs: dict[str, str]) -> dict[str, tuple[str, bytes]]:
    """Role -> (name as uploaded, bytes) of a job's uploads ("mesh", "skeleton"), as the service stored them."""
    return {role: (name, store.get(upload_key(job_id, role))) for role, name in inputs.items()}


def stored_resources(store: BlobStore, job_id: str, uris: list[str]) -> dict[str, bytes]:
    """URI -> bytes of the files a job's .gltf refers to, as the service stored them."""
    return {uri: store.get(resource_key(job_id, index)) for index, uri in enumerate(uris)}


def _skin(payload: JobPayload, progress: Any) -> JobOutcome:
    """Skin the job's uploads and store the result; a bad asset is an outcome with its error."""
    store = open_store(payload.store)
    try:
        _cap_address_space(payload.limits)
        progress("load", 0.0)
        inputs = stored_inputs(store, payload.job_id, payload.inputs)
        skinned = skin_files(
            inputs["mesh"],
            payload.params,
            skeleton=inputs.get("skeleton"),
            resources=stored_resources(store, payload.job_id, payload.resources),
            progress=progress,
            limits=payload.limits,
        )
        for fmt, data in skinned.files.items():  # its own format, and the debug volume when asked
            store.put(result_key(payload.job_id, fmt), data)
        store.put(weights_key(payload.job_id), pack_weights(skinned.weights))
        return JobOutcome(report=skinned.report, formats=list(skinned.formats))
    except HeatskinError as exc:
        return JobOutcome(error=JobError(**exc.as_dict()))
    except MemoryError:
        return JobOutcome(error=JobError(code=LimitExceeded.code, message=OUT_OF_MEMORY))
    except Exception as exc:  # a file that reaches a case no check foresaw fails once, with its reason
        log.exception("job %s failed unexpectedly", payload.job_id)
        message = f"Heatskin could not skin this file ({type(exc).__name__}: {exc}); please report it with the file"
        return JobOutcome(error=JobError(code="internal_error", message=message))


def announce_change(redis: Redis, job_id: str) -> None:
    """Tell whoever waits on the job (`service.queue.JobChanges`) that its stage, progress or
    status changed. A lost notice costs a waiter a second at most (it looks again that often), so
    a Redis error here never fails the job that changed."""
    with contextlib.suppress(RedisError):
        redis.publish(keyspace.job_changes(job_id), "")


def run_job(payload: dict[str, Any]) -> str:
    """Skin the uploaded files a `JobPayload` names; returns "succeeded" or "failed" (details in meta)."""
    job = get_current_job()
    job_payload = JobPayload.model_validate(payload)

    def progress(stage: str, fraction: float) -> None:
        if job is not None:
            job.meta.update(stage=stage, progress=round(fraction, 3))
            job.save_meta()
            announce_change(job.connection, job.id)

    outcome = _skin(job_payload, progress)
    if job is not None:
        # A failure keeps the stage and progress it reached: no client draws it as 100% done in the
        # moment before RQ marks the job finished.
        job.meta.update(outcome.model_dump(mode="json", exclude={"stage", "progress"}))
        if outcome.error is None:
            job.meta.update(stage="done", progress=1.0)
        job.save_meta()
        for stage, timing in (outcome.report or {}).get("stages", {}).items():
            job.connection.hincrbyfloat(keyspace.STAGE_SECONDS, stage, timing["seconds"])
            job.connection.hincrby(keyspace.STAGE_COUNT, stage, 1)
    return "failed" if outcome.error else "succeeded"
