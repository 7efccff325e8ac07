"""Every Redis key and queue name Heatskin uses, service and worker alike, named here (RQ keeps
its own keys under ``rq:``). Keys that belong to one job, batch or client are built by a function
of its id, so no module formats a key of its own."""

SINGLE_QUEUE = "heatskin"
"""Uploads from people and tools; workers drain it before the batch queue."""
BATCH_QUEUE = "heatskin-batch"
API_KEYS = "heatskin:api_keys"
"""Hash: key name -> SHA-256 hex digest of the key."""
STAGE_SECONDS = "heatskin:metrics:stage_seconds"
"""Hash: stage name -> total seconds spent in it by finished jobs."""
STAGE_COUNT = "heatskin:metrics:stage_count"
"""Hash: stage name -> how many finished jobs timed it."""


def job_record(job_id: str) -> str:
    """String: the job's record (service.records.JobRecord as JSON)."""
    return f"heatskin:job:{job_id}"


def job_changes(job_id: str) -> str:
    """Pub/sub channel: a message each time the job's stage, progress or status changes (its
    content says nothing; a listener reads the job again), so a waiting client hears of it at once."""
    return f"heatskin:changes:{job_id}"


def batch_record(batch_id: str) -> str:
    """String: the batch's record (service.records.BatchRecord as JSON)."""
    return f"heatskin:batch:{batch_id}"


def content_cache(owner: str, content_hash: str) -> str:
    """String: the id of the job that skinned these bytes with these parameters for this owner."""
    return f"heatskin:cache:{owner}:{content_hash}"


def idempotency(client: str, key_digest: str) -> str:
    """String: the job made for this client under this Idempotency-Key (its SHA-256)."""
    return f"heatskin:idempotency:{client}:{key_digest}"


def rate(client: str, window: int) -> str:
    """Counter: submissions of this client in this rate-limit window."""
    return f"heatskin:rate:{client}:{window}"
