"""/healthz and /metrics."""

from fastapi import APIRouter
from fastapi.responses import JSONResponse, PlainTextResponse
from redis.exceptions import RedisError
from rq.registry import CanceledJobRegistry, FailedJobRegistry, FinishedJobRegistry, StartedJobRegistry

from service import queue
from service.deps import RedisDep, SettingsDep
from worker import keyspace

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="API up, Redis reachable, live workers (fresh heartbeat, running process)")
def healthz(redis: RedisDep, settings: SettingsDep) -> JSONResponse:
    try:
        redis.ping()
        workers = queue.live_workers(redis, settings.worker_heartbeat_ttl_s)
    except RedisError as exc:
        return JSONResponse({"status": "degraded", "redis": False, "workers": 0, "detail": str(exc)}, status_code=503)
    return JSONResponse({"status": "ok", "redis": True, "workers": workers})


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus text format")
def metrics(redis: RedisDep, settings: SettingsDep) -> str:
    lines = ["# HELP heatskin_jobs Jobs by state, per queue.", "# TYPE heatskin_jobs gauge"]
    for q in queue.queues(redis):
        counts = {
            "queued": q.count,
            "running": StartedJobRegistry(queue=q).count,
            "finished": FinishedJobRegistry(queue=q).count,
            "failed": FailedJobRegistry(queue=q).count,
            "canceled": CanceledJobRegistry(queue=q).count,
        }
        lines += [f'heatskin_jobs{{queue="{q.name}",state="{state}"}} {n}' for state, n in counts.items()]
    lines += ["# HELP heatskin_queue_depth Jobs waiting.", "# TYPE heatskin_queue_depth gauge"]
    lines += [f'heatskin_queue_depth{{queue="{q.name}"}} {q.count}' for q in queue.queues(redis)]
    lines += ["# HELP heatskin_stage_seconds Time spent per pipeline stage.", "# TYPE heatskin_stage_seconds summary"]
    seconds, counts = redis.hgetall(keyspace.STAGE_SECONDS), redis.hgetall(keyspace.STAGE_COUNT)
    for stage in sorted(seconds):
        name = stage.decode()
        lines.append(f'heatskin_stage_seconds_sum{{stage="{name}"}} {float(seconds[stage]):.4f}')
        lines.append(f'heatskin_stage_seconds_count{{stage="{name}"}} {int(counts.get(stage, 0))}')
    lines.append(f"heatskin_workers {queue.live_workers(redis, settings.worker_heartbeat_ttl_s)}")
    return "\n".join(lines) + "\n"
