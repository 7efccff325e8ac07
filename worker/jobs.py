"""RQ entry point: fetch the inputs, check the caps, run the pipeline, store every result format.

Progress and the outcome travel in the RQ job's meta: ``stage``, ``progress`` (0..1),
``report``, ``error`` ({code, message}) and ``formats`` (what was written). A bad asset is a
finished job with an error, not an exception, so RQ does not retry what cannot succeed.
"""

import contextlib
import logging
import resource
from pathlib import Path
from typing import Any

from rq import get_current_job

from worker import formats
from worker.errors import HeatskinError, LimitExceeded
from worker.limits import Limits
from worker.local import skin_files
from worker.params import SkinParams
from worker.storage import LocalStore, resource_key, result_key, upload_key

STAGE_SECONDS_KEY = "heatskin:metrics:stage_seconds"
"""Redis hash: stage name -> total seconds spent in it by succeeded jobs."""
STAGE_COUNT_KEY = "heatskin:metrics:stage_count"
ADDRESS_SPACE_FACTOR = 1.5
"""Address space a job may reserve per MiB of its memory limit: the estimate is no exact science."""
ADDRESS_SPACE_BASE_MB = 2048
"""Address space of the interpreter with numpy, scipy and pyamg loaded (0.5 GiB measured), with room."""
OUT_OF_MEMORY = "the job ran out of memory; ask for a lower resolution or send a smaller mesh"
log = logging.getLogger("heatskin.worker")


def preload() -> None:
    """Import everything a job uses, in the worker before RQ forks a work horse for each job: the
    horse inherits the modules and pays no imports (numpy, scipy, pyamg and trimesh take about
    0.5 s to import, more than the solve of a small character). The engine itself is imported
    with this module; trimesh only when a plain mesh arrives."""
    import trimesh  # noqa: F401


def _cap_address_space(limits: Limits) -> None:
    """Make an allocation past the job's memory limit (with room for the interpreter) a MemoryError,
    which fails this job with its reason, rather than an out-of-memory kill of the whole worker.

    run_job runs in the work horse RQ forks for each job, so the cap ends with the job.
    """
    cap = int((limits.max_job_memory_mb * ADDRESS_SPACE_FACTOR + ADDRESS_SPACE_BASE_MB) * 2**20)
    with contextlib.suppress(ValueError, OSError, AttributeError):  # not Linux, or a lower hard limit
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        if soft == resource.RLIM_INFINITY or soft > cap:
            resource.setrlimit(resource.RLIMIT_AS, (cap, hard))


def run_job(job_id: str, data_dir: str, inputs: dict[str, str], params: dict[str, Any], limits: dict[str, int]) -> str:
    """Skin the uploaded files of `job_id`; returns "succeeded" or "failed" (details in meta)."""
    job = get_current_job()
    store = LocalStore(Path(data_dir))

    def progress(stage: str, fraction: float) -> None:
        if job is not None:
            job.meta.update(stage=stage, progress=round(fraction, 3))
            job.save_meta()

    try:
        skin_params = SkinParams.model_validate(params)
        job_limits = Limits.model_validate(limits)
        _cap_address_space(job_limits)
        skeleton = (inputs["skeleton"], store.get(upload_key(job_id, "skeleton"))) if "skeleton" in inputs else None
        progress("load", 0.0)
        mesh = (inputs["mesh"], store.get(upload_key(job_id, "mesh")))
        resources = {uri: store.get(resource_key(job_id, i)) for i, uri in enumerate(inputs.get("resources", []))}
        skinned = skin_files(
            mesh, skin_params, formats.output_formats, skeleton, resources, progress=progress, limits=job_limits
        )
        for fmt, data in skinned.files.items():
            store.put(result_key(job_id, fmt), data)
        outcome: dict[str, Any] = {"report": skinned.report, "formats": list(skinned.files), "error": None}
    except HeatskinError as exc:
        outcome = {"error": exc.as_dict(), "report": None, "formats": []}
    except MemoryError:
        outcome = {"error": {"code": LimitExceeded.code, "message": OUT_OF_MEMORY}, "report": None, "formats": []}
    except Exception as exc:  # a file that reaches a case no check foresaw fails once, with its reason
        log.exception("job %s failed unexpectedly", job_id)
        message = f"Heatskin could not skin this file ({type(exc).__name__}: {exc}); please report it with the file"
        outcome = {"error": {"code": "internal_error", "message": message}, "report": None, "formats": []}
    if job is not None:
        job.meta.update(outcome, stage="done", progress=1.0)
        job.save_meta()
        for stage, timing in (outcome["report"] or {}).get("stages", {}).items():
            job.connection.hincrbyfloat(STAGE_SECONDS_KEY, stage, timing["seconds"])
            job.connection.hincrby(STAGE_COUNT_KEY, stage, 1)
    return "failed" if outcome["error"] else "succeeded"
