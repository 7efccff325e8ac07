"""/v1/jobs: submit, look up, follow, download, cancel."""

import asyncio
import contextlib
import time
from pathlib import PurePath
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from redis import Redis
from redis.exceptions import RedisError
from starlette.datastructures import UploadFile

from service import queue, records, uploads
from service.deps import AUTHENTICATED, ChangesDep, ClientDep, OwnerDep, RedisDep, SettingsDep, StoreDep
from service.errors import BadRequest, Conflict, Gone, NotFound, Unprocessable
from service.filenames import clean_upload_name, content_disposition
from service.limits import check_rate
from service.records import TERMINAL, JobRecord
from service.settings import Settings
from service.submit import create_job, describe, idempotent, parse_params
from worker import registry
from worker.formats import result_suffix
from worker.jobs import stored_inputs, stored_resources
from worker.local import unpack_weights, write_later
from worker.params import SkinParams
from worker.storage import Blob, BlobMissing, BlobStore, result_key, weights_key

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[AUTHENTICATED])
EVENT_POLL_S = 0.5
FIRST_EVENT_POLL_S = 0.05
EVENT_POLL_GROWTH = 1.5
"""The stream looks at the job after FIRST_EVENT_POLL_S, then EVENT_POLL_GROWTH times later each
time, up to EVENT_POLL_S: a small job's end reaches the page within a few hundredths of a second."""
MAX_WAIT_S = 30.0
"""The longest a status request may wait for the job to change (`?wait=`)."""
RESULT_GONE = "the result has expired and was removed; submit the file again"


def _record(redis: RedisDep, job_id: str, owner: str | None) -> JobRecord:
    """The job's record, if the caller may see it: a job made with a key is only that key's."""
    record = records.load_job(redis, job_id)
    if record is None or record.owner not in (None, owner):
        raise NotFound(f"no job with id {job_id!r}")  # the same answer, so ids of others' jobs stay unknown
    return record


def _accepted(record: JobRecord) -> JSONResponse:
    return JSONResponse(describe(record), status_code=202, headers={"Location": f"/v1/jobs/{record.id}"})


def _admit(redis: Redis, settings: Settings, client: str, idempotency_key: str | None) -> JobRecord | None:
    """Count the submission against the rate limit; the job already made under this key, if any."""
    check_rate(redis, client, settings.rate_limit_per_minute)
    existing = idempotent(redis, client, idempotency_key)
    return records.load_job(redis, existing) if existing else None


def _create(
    redis: Redis,
    store: BlobStore,
    settings: Settings,
    mesh_file: tuple[str, bytes],
    skeleton_file: tuple[str, bytes] | None,
    resource_files: list[tuple[str, bytes]],
    params: SkinParams,
    owner: str | None,
    client: str,
    idempotency_key: str | None,
) -> JobRecord:
    """Store and queue the job, and remember it under the idempotency key."""
    upload = uploads.gather(mesh_file, skeleton_file, resource_files, settings.max_upload_bytes)
    record = create_job(
        redis, store, settings, upload.mesh, upload.skeleton, params, owner=owner, resources=upload.resources
    )
    idempotent(redis, client, idempotency_key, record.id)
    return record


UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["mesh"],
                    "properties": {
                        "mesh": {
                            "type": "string",
                            "format": "binary",
                            "description": f"{' '.join(registry.extensions_for('mesh'))}, "
                            "or a .zip of a .gltf and its files",
                        },
                        "skeleton": {
                            "type": "string",
                            "format": "binary",
                            "description": " ".join(registry.extensions_for("skeleton")),
                        },
                        "params": {"type": "string", "description": "SkinParams as a JSON object (see /v1/params)"},
                        "resources": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "the files a .gltf refers to, each named as its URI (scene.bin)",
                        },
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


@router.post(
    "",
    status_code=202,
    summary="Skin an uploaded mesh (multipart, or a raw body with ?filename=)",
    openapi_extra=UPLOAD_BODY,
)
async def submit(
    request: Request,
    redis: RedisDep,
    store: StoreDep,
    settings: SettingsDep,
    client: ClientDep,
    owner: OwnerDep,
    idempotency_key: Annotated[str | None, Header()] = None,
    filename: Annotated[str | None, Query(description="name of a raw-body upload, e.g. knight.glb")] = None,
    params_query: Annotated[str | None, Query(alias="params", description="SkinParams as JSON (raw uploads)")] = None,
) -> JSONResponse:
    replayed = await asyncio.to_thread(_admit, redis, settings, client, idempotency_key)
    if replayed is not None:
        return _accepted(replayed)
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("multipart/form-data"):
        form = await request.form(max_part_size=settings.max_upload_bytes)
        mesh, skeleton = form.get("mesh"), form.get("skeleton")
        unknown = set(form.keys()) - {"mesh", "skeleton", "params", uploads.RESOURCE_FIELD}
        if unknown:
            raise BadRequest(
                f"unknown form fields: {', '.join(sorted(unknown))} (expected mesh, skeleton, params, resources)"
            )
        if not isinstance(mesh, UploadFile):
            raise BadRequest("the form has no 'mesh' file")
        mesh_file = (clean_upload_name(mesh.filename, "upload"), await mesh.read())
        skeleton_file = (
            (clean_upload_name(skeleton.filename, "skeleton"), await skeleton.read())
            if isinstance(skeleton, UploadFile)
            else None
        )
        resource_files = await uploads.read_parts(form)
        params = parse_params(form.get("params") if isinstance(form.get("params"), str) else None)
    else:
        if not filename:
            raise BadRequest("send multipart/form-data with a 'mesh' file, or a raw body with ?filename=NAME")
        mesh_file, skeleton_file, resource_files = (
            (clean_upload_name(filename, "upload"), await request.body()),
            None,
            [],
        )
        params = parse_params(params_query)
    record = await asyncio.to_thread(
        _create,
        redis,
        store,
        settings,
        mesh_file,
        skeleton_file,
        resource_files,
        params,
        owner,
        client,
        idempotency_key,
    )
    return _accepted(record)


def _current(redis: Redis, record: JobRecord) -> queue.JobView:
    """The job's view now: its record again too, which a cancel rewrites."""
    return queue.view(redis, records.load_job(redis, record.id) or record)


def _shown(view: queue.JobView) -> tuple:
    """What a held status request waits to see change."""
    return view.status, view.stage, view.progress, view.queue_position


@router.get("/{job_id}", response_model=queue.JobView, summary="Status, progress and report of a job")
async def get_job(
    job_id: str,
    redis: RedisDep,
    changes: ChangesDep,
    owner: OwnerDep,
    wait: Annotated[
        float,
        Query(
            ge=0,
            le=MAX_WAIT_S,
            description="Seconds to hold the request until the job ends or its status, stage, progress or "
            "queue position changes (0: answer at once). A client that polls with it hears of the end "
            "as soon as the worker is done, with no polling delay.",
        ),
    ] = 0,
) -> queue.JobView:
    if not wait:  # one hop to the thread pool, as the plain route took before `wait`
        return await asyncio.to_thread(lambda: queue.view(redis, _record(redis, job_id, owner)))
    record = await asyncio.to_thread(_record, redis, job_id, owner)
    deadline = time.monotonic() + wait
    async with changes.listen(job_id) as changed:  # listening before the first look misses nothing
        first = view = await asyncio.to_thread(_current, redis, record)
        while view.status not in TERMINAL and _shown(view) == _shown(first):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            await changed(left)
            view = await asyncio.to_thread(_current, redis, record)
    return view


@router.get("/{job_id}/events", summary="Server-Sent Events with status and progress until the job ends")
async def events(job_id: str, redis: RedisDep, changes: ChangesDep, owner: OwnerDep) -> StreamingResponse:
    record = await asyncio.to_thread(_record, redis, job_id, owner)

    async def stream():
        last, interval = None, FIRST_EVENT_POLL_S
        async with changes.listen(job_id) as changed:
            while True:
                try:
                    view = await asyncio.to_thread(_current, redis, record)
                except RedisError:  # the status goes on once Redis is back; a comment keeps the stream open
                    yield ": the job queue is unavailable for a moment\n\n"
                    await asyncio.sleep(EVENT_POLL_S)
                    continue
                payload = view.model_dump_json(include={"id", "status", "progress", "stage", "queue_position", "error"})
                if payload != last:
                    yield f"event: status\ndata: {payload}\n\n"
                    last = payload
                if view.status in TERMINAL:
                    return
                await changed(interval)
                interval = min(EVENT_POLL_S, interval * EVENT_POLL_GROWTH)

    return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})


@router.get("/{job_id}/result", summary="Download the skinned asset")
def result(
    job_id: str,
    redis: RedisDep,
    store: StoreDep,
    settings: SettingsDep,
    owner: OwnerDep,
    format: Annotated[str | None, Query(pattern=f"^({'|'.join(registry.DOWNLOAD_NAMES)})$")] = None,
) -> Response:
    record = _record(redis, job_id, owner)
    view = queue.view(redis, record)
    if view.error and view.error.code == "expired":
        raise Gone(view.error.message)
    if view.status == "failed":
        raise Conflict(f"the job failed, there is no result: {view.error.message if view.error else 'unknown error'}")
    if view.status != "succeeded":
        raise Conflict(f"the job is {view.status}; the result is ready when it has succeeded")
    fmt = format or (view.formats[0] if view.formats else "glb")
    if fmt not in view.formats:
        raise Unprocessable(f"this asset cannot be written as {fmt}; it can be: {', '.join(view.formats)}")
    finished = view.finished_at or record.created_at
    if time.time() > finished + settings.result_ttl_s:
        raise Gone(RESULT_GONE)
    stem = PurePath(record.inputs["mesh"]).stem
    suffix = result_suffix(record.inputs["mesh"], fmt)
    blob = _result_file(store, settings, record, fmt)
    return StreamingResponse(
        blob.chunks,
        media_type=registry.output_format(fmt).media_type,
        headers={
            "Content-Disposition": content_disposition(f"{stem}.skinned.{suffix}"),
            "Content-Length": str(blob.size),
        },
    )


def _result_file(store: BlobStore, settings: Settings, record: JobRecord, fmt: str) -> Blob:
    """The result in `fmt`: the stored one, streamed, or written now from the uploads and the job's
    weights (and stored, so the next download reads it)."""
    key = result_key(record.id, fmt)
    with contextlib.suppress(BlobMissing):
        return store.open_read(key)
    try:  # a sweep may have removed any of them meanwhile
        stored = stored_inputs(store, record.id, record.inputs)
        weights = unpack_weights(store.get(weights_key(record.id)))
        resources = stored_resources(store, record.id, record.resources)
    except BlobMissing as exc:
        raise Gone(RESULT_GONE) from exc
    data = write_later(
        stored["mesh"],
        record.params,
        weights,
        fmt,
        skeleton=stored.get("skeleton"),
        resources=resources,
        limits=settings.limits,
    )
    store.put(key, data)
    return Blob(len(data), iter((data,)))


@router.delete("/{job_id}", response_model=queue.JobView, summary="Cancel a queued or running job")
def delete(job_id: str, redis: RedisDep, owner: OwnerDep) -> queue.JobView:
    record = _record(redis, job_id, owner)
    if queue.view(redis, record).status in TERMINAL:
        return queue.view(redis, record)
    queue.cancel(redis, record)
    return queue.view(redis, _record(redis, job_id, owner))
